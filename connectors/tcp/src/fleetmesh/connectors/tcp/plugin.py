"""fleetmesh-connector-tcp plugin registration: the ``tcp`` connector."""

from __future__ import annotations

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``tcp`` connector."""
    from fleetmesh.connectors.tcp.connector import TcpConnector

    return [TcpConnector]
