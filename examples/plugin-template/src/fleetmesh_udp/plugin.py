"""Registers the connector with fleetmesh through the ``fleetmesh`` entry-point group.

The connector class is imported when the hook is called, not with this module: every
``fleetmesh`` command loads every plugin's entry point first, and a command that does not
run connectors (``fleetmesh map merge``, ``--help``) should not pay for importing them.
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``udpjson`` connector."""
    from fleetmesh_udp.connector import UdpJsonConnector

    return [UdpJsonConnector]
