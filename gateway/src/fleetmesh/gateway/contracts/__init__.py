"""The contracts between the runtime and plugins: base classes, contexts, hook specifications.

Internal: plugins use :mod:`fleetmesh.gateway.sdk`."""
