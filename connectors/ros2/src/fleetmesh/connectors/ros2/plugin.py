"""fleetmesh-connector-ros2 plugin registration."""

from __future__ import annotations

from fleetmesh.connectors.ros2.connector import Ros2Connector
from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``ros2`` connector."""
    return [Ros2Connector]
