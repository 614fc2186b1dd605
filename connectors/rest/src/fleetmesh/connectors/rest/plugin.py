"""fleetmesh-connector-rest plugin registration."""

from __future__ import annotations

from fleetmesh.connectors.rest.connector import RestConnector
from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``rest`` connector."""
    return [RestConnector]
