"""fleetmesh-connector-rest plugin registration."""
