"""fleetmesh-mapmerge plugin registration."""
