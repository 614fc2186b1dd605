"""fleetmesh-connector-ros2 plugin registration."""
