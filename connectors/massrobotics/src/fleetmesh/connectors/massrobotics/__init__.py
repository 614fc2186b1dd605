"""fleetmesh-egress-massrobotics: robots as MassRobotics AMR Interoperability Standard reports over WebSocket."""
