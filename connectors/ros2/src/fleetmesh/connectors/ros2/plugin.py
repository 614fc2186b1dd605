"""fleetmesh-connector-ros2 plugin registration (the connector class is imported when the hook is called)."""

from __future__ import annotations

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``ros2`` connector."""
    from fleetmesh.connectors.ros2.connector import Ros2Connector

    return [Ros2Connector]
