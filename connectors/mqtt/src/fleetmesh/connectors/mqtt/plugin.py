"""fleetmesh-connector-mqtt plugin registration."""

from __future__ import annotations

from fleetmesh.connectors.mqtt.connector import MQTTConnector
from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``mqtt`` connector."""
    return [MQTTConnector]
