"""The mapping language: how vendor documents become schema objects (and maps).

Internal: plugins use :mod:`fleetmesh.gateway.sdk`."""
