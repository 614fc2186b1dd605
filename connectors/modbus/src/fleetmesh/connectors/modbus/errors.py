"""The exceptions of the Modbus connector; :class:`ModbusConnectorError` is the root.

::

    ModbusConnectorError
    ├── ModbusRequestError          a request did not get a usable answer
    │   ├── ModbusUnreachable       no answer at all: the device counts one failure (offline_after)
    │   │   ├── ModbusConnectError  the TCP connection could not be opened or was lost
    │   │   └── ModbusTimeout       no response within ``timeout``
    │   ├── ModbusExceptionResponse the device answered with a Modbus exception (illegal address, ...)
    │   └── ModbusBadResponse       the device answered another request (function, count, write echo)
    └── EncodeError                 a command value does not fit its register (type, range, length)
"""

from __future__ import annotations

from fleetmesh.gateway.sdk import ConnectorError

__all__ = [
    "EXCEPTION_NAMES",
    "EncodeError",
    "ModbusBadResponse",
    "ModbusConnectError",
    "ModbusConnectorError",
    "ModbusExceptionResponse",
    "ModbusRequestError",
    "ModbusTimeout",
    "ModbusUnreachable",
]

EXCEPTION_NAMES: dict[int, str] = {
    1: "illegal_function",
    2: "illegal_address",
    3: "illegal_value",
    4: "device_failure",
    5: "acknowledge",
    6: "device_busy",
    8: "memory_parity_error",
    10: "gateway_path_unavailable",
    11: "gateway_no_response",
}
"""Modbus exception codes by their short name (also the ``rejected`` counter category)."""

_DEVICE_DOWN_CODES = frozenset({4, 6, 10, 11})


class ModbusConnectorError(ConnectorError):
    """Root of every error this package raises."""

    category = "modbus"


class ModbusRequestError(ModbusConnectorError):
    """A Modbus request did not get a usable answer; ``what`` names the request."""

    def __init__(self, what: str, detail: str):
        self.what = what
        self.detail = detail
        super().__init__(f"{what}: {detail}")


class ModbusUnreachable(ModbusRequestError):
    """No answer at all; one failure toward ``offline_after``. ``category`` keys the rate-limited log."""

    category = "unreachable"


class ModbusConnectError(ModbusUnreachable):
    """The TCP connection to the device could not be opened, or it was lost."""

    category = "connect"


class ModbusTimeout(ModbusUnreachable):
    """No response within the configured ``timeout``."""

    category = "timeout"


class ModbusExceptionResponse(ModbusRequestError):
    """The device answered with a Modbus exception response.

    ``code`` is the exception code, ``name`` its short name (``illegal_address``).
    Codes 4, 6, 10 and 11 (device failure, busy, gateway path unavailable, gateway
    target did not respond) mean the device cannot serve right now: :attr:`device_down`.
    """

    def __init__(self, what: str, code: int):
        self.code = code
        self.name = EXCEPTION_NAMES.get(code, f"exception_{code}")
        super().__init__(what, f"Modbus exception {code} ({self.name.replace('_', ' ')})")

    @property
    def category(self) -> str:  # type: ignore[override]
        return self.name

    @property
    def device_down(self) -> bool:
        """Whether the exception says the device (not the request) is the problem."""
        return self.code in _DEVICE_DOWN_CODES


class ModbusBadResponse(ModbusRequestError):
    """The device answered, but not the request: another function code, another number of values, or a
    write echo that differs from what was written (so the write cannot be trusted to have happened)."""

    category = "bad_response"


class EncodeError(ModbusConnectorError, ValueError):
    """A value cannot be encoded into its register field."""
