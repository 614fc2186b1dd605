"""fleetmesh connector for Modbus TCP devices, on pymodbus's async client.

Devices are polled through *profiles* (one per robot model): a register map
decodes the raw fields (:mod:`.codec`), neighbouring fields are read in one
request (:mod:`.blocks`), the shared mapping turns them into RobotState and
Telemetry, and commands become encoded register and coil writes
(:mod:`.commands`).

Exceptions (all under :class:`ModbusConnectorError`)::

    ModbusConnectorError
    ├── ModbusRequestError          a request did not get a usable answer
    │   ├── ModbusUnreachable       no answer at all (counts toward offline_after)
    │   │   ├── ModbusConnectError  connection refused, unreachable or lost
    │   │   └── ModbusTimeout       no response within ``timeout``
    │   └── ModbusExceptionResponse a Modbus exception response (illegal address, ...)
    └── EncodeError                 a command value does not fit its register
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.sdk import lazy_exports

if TYPE_CHECKING:
    from fleetmesh.connectors.modbus.codec import FieldCodec, Table
    from fleetmesh.connectors.modbus.config import DeviceConfig, ModbusConfig
    from fleetmesh.connectors.modbus.connector import ModbusConnector
    from fleetmesh.connectors.modbus.errors import (
        EncodeError,
        ModbusConnectError,
        ModbusConnectorError,
        ModbusExceptionResponse,
        ModbusRequestError,
        ModbusTimeout,
        ModbusUnreachable,
    )
    from fleetmesh.connectors.modbus.profile import Profile, RegisterSpec

__all__ = [
    "DeviceConfig",
    "EncodeError",
    "FieldCodec",
    "ModbusConfig",
    "ModbusConnectError",
    "ModbusConnector",
    "ModbusConnectorError",
    "ModbusExceptionResponse",
    "ModbusRequestError",
    "ModbusTimeout",
    "ModbusUnreachable",
    "Profile",
    "RegisterSpec",
    "Table",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
