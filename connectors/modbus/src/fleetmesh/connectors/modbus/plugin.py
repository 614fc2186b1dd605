"""fleetmesh-connector-modbus plugin registration: the ``modbus`` connector."""

from __future__ import annotations

from fleetmesh.gateway.sdk import hookimpl


@hookimpl
def fleetmesh_connectors() -> list[type]:
    """The ``modbus`` connector."""
    from fleetmesh.connectors.modbus.connector import ModbusConnector

    return [ModbusConnector]
