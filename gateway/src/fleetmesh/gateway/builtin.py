"""The gateway's own plugin: the built-in ``sim`` connector."""

from __future__ import annotations

from fleetmesh.gateway.hookspecs import hookimpl
from fleetmesh.gateway.sim import SimConnector


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``sim`` connector."""
    return [SimConnector]
