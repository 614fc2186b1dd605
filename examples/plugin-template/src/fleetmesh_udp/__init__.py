"""A third-party fleetmesh connector: JSON state datagrams over UDP."""
