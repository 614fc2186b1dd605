"""fleetmesh-connector-tcp plugin registration."""
