"""fleetmesh-connector-mqtt plugin registration."""
