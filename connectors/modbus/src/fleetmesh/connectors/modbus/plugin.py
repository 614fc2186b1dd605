"""fleetmesh-connector-modbus plugin registration."""
