"""The gateway's own plugin: the built-in ``sim`` connector."""

from __future__ import annotations

from fleetmesh.gateway.contracts.hookspecs import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``sim`` connector."""
    from fleetmesh.gateway.engine.sim import SimConnector

    return [SimConnector]
