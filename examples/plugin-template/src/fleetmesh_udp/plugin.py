"""Registers the connector with fleetmesh through the ``fleetmesh`` entry-point group."""

from __future__ import annotations

from fleetmesh.gateway.sdk import hookimpl
from fleetmesh_udp.connector import UdpJsonConnector


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``udpjson`` connector."""
    return [UdpJsonConnector]
