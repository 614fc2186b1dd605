"""Infrastructure every connector leans on: the bus, caches, buffers, permissions, HTTP, site frames.

Internal: plugins use :mod:`fleetmesh.gateway.sdk`."""
