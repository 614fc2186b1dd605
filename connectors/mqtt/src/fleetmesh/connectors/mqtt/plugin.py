"""fleetmesh-connector-mqtt plugin registration: the ``mqtt`` connector and the ``mqtt`` egress.

The classes are imported when the hooks are called, not with this module: loading every
plugin's entry point (what any ``fleetmesh`` command does first) stays cheap.
"""

from __future__ import annotations

from typing import Any

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``mqtt`` connector."""
    from fleetmesh.connectors.mqtt.connector import MQTTConnector

    return [MQTTConnector]


@hookimpl
def fleetmesh_egresses() -> list[type[Any]]:
    """The ``mqtt`` egress."""
    from fleetmesh.connectors.mqtt.egress import MQTTEgress

    return [MQTTEgress]
