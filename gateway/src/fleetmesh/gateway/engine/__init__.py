"""The runtime: the Gateway that starts, supervises and reloads it all; health and metrics.

Internal: plugins use :mod:`fleetmesh.gateway.sdk`."""
