"""One TCP connection to a Modbus endpoint (``host:port``), shared by every unit id behind it.

A Modbus TCP gateway in front of a serial line serves many devices (unit ids)
over one connection and often accepts only a few connections, so devices on the
same endpoint share one :class:`Link`. It connects lazily, reconnects with the
shared :class:`~fleetmesh.gateway.backoff.Backoff` (one attempt per delay, not
one per device), and turns pymodbus outcomes into this package's exceptions.
An answer that is not to the request (another function code, another number of
values, a write echo that differs) is a :class:`ModbusBadResponse`.
After a timeout the connection is dropped and reopened, so a late answer can
never be taken for the next request's.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from fleetmesh.connectors.modbus.codec import Table
from fleetmesh.connectors.modbus.errors import (
    ModbusBadResponse,
    ModbusConnectError,
    ModbusExceptionResponse,
    ModbusTimeout,
    ModbusUnreachable,
)
from fleetmesh.gateway.sdk import Backoff, BackoffConfig

__all__ = ["Link", "LinkStats"]

_READERS = {
    Table.COILS: "read_coils",
    Table.DISCRETE_INPUTS: "read_discrete_inputs",
    Table.INPUT_REGISTERS: "read_input_registers",
    Table.HOLDING_REGISTERS: "read_holding_registers",
}
_READ_FUNCTIONS = {Table.COILS: 1, Table.DISCRETE_INPUTS: 2, Table.HOLDING_REGISTERS: 3, Table.INPUT_REGISTERS: 4}


@dataclass
class LinkStats:
    """What one endpoint's connection did."""

    requests: int = 0
    responses: int = 0
    timeouts: int = 0
    connects: int = 0
    connect_failures: int = 0
    exceptions: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready view."""
        return {
            "requests": self.requests,
            "responses": self.responses,
            "timeouts": self.timeouts,
            "connects": self.connects,
            "connect_failures": self.connect_failures,
            "exceptions": dict(self.exceptions),
        }


class Link:
    """The connection to one ``host:port``; every request method raises a ``ModbusRequestError``."""

    def __init__(self, host: str, port: int, *, timeout: float, retries: int, backoff: BackoffConfig):
        self.host = host
        self.port = port
        self.timeout = timeout
        self.retries = retries
        self.stats = LinkStats()
        self._backoff = Backoff(backoff)
        self._client: AsyncModbusTcpClient | None = None
        self._lock = asyncio.Lock()
        self._retry_at = 0.0
        self._last_error = ""

    def __repr__(self) -> str:
        return f"Link({self.host}:{self.port})"

    @property
    def connected(self) -> bool:
        """Whether the TCP connection is up right now."""
        return self._client is not None and self._client.connected

    async def _connect(self) -> AsyncModbusTcpClient:
        async with self._lock:
            if self._client is not None and self._client.connected:
                return self._client
            if time.monotonic() < self._retry_at:
                raise ModbusConnectError(f"{self.host}:{self.port}", self._last_error)
            self._drop()
            client = AsyncModbusTcpClient(
                self.host, port=self.port, timeout=self.timeout, retries=self.retries, reconnect_delay=0
            )
            try:
                ok = await client.connect()
            except (OSError, ModbusException) as exc:
                ok, reason = False, str(exc)
            else:
                reason = f"cannot connect within {self.timeout:g} s (refused or unreachable)"
            if not ok:
                client.close()
                self.stats.connect_failures += 1
                self._last_error = reason
                self._retry_at = time.monotonic() + self._backoff.next_delay()
                raise ModbusConnectError(f"{self.host}:{self.port}", reason)
            self._backoff.reset()
            self._retry_at = 0.0
            self.stats.connects += 1
            self._client = client
            return client

    def _drop(self, client: AsyncModbusTcpClient | None = None) -> None:
        """Close the connection; given ``client``, only if it is still the current one (a late failure
        of a replaced connection must not close its successor)."""
        if self._client is not None and (client is None or client is self._client):
            self._client.close()
            self._client = None

    def _failed(
        self, client: AsyncModbusTcpClient, exc: BaseException, where: tuple[str, Table, int, int, int]
    ) -> ModbusUnreachable:
        """The error for a request that got no answer; the connection is dropped (and reopened on demand)."""
        self._drop(client)
        if isinstance(exc, ModbusIOException):
            self.stats.timeouts += 1
            return ModbusTimeout(_what(*where), f"no response within {self.timeout:g} s")
        if isinstance(exc, ConnectionException | OSError):
            return ModbusConnectError(_what(*where), f"connection lost ({exc})")
        return ModbusConnectError(_what(*where), f"protocol error ({exc})")

    def _refused(self, response: Any, where: tuple[str, Table, int, int, int]) -> ModbusExceptionResponse:
        error = ModbusExceptionResponse(_what(*where), int(getattr(response, "exception_code", 0)))
        self.stats.exceptions[error.name] = self.stats.exceptions.get(error.name, 0) + 1
        return error

    async def _execute(
        self,
        where: tuple[str, Table, int, int, int],
        echo: Mapping[str, Any],
        method: str,
        *args: Any,
        **kwargs: Any,
    ) -> Any:
        """Call ``client.<method>(*args, **kwargs)``; ``where`` describes the request in errors (built lazily),
        ``echo`` what the response's attributes must be (a write's echo of the request)."""
        client = self._client
        if client is None or not client.connected:
            client = await self._connect()
        self.stats.requests += 1
        try:
            response = await getattr(client, method)(*args, **kwargs)
        except (ModbusException, OSError) as exc:
            raise self._failed(client, exc, where) from None
        self.stats.responses += 1
        if response.isError():
            raise self._refused(response, where)
        for name, expected in echo.items():
            got = getattr(response, name, None)
            if got != expected:
                raise ModbusBadResponse(_what(*where), f"the echo's {name} is {got!r}, sent {expected!r}")
        return response

    async def read(self, table: Table, address: int, count: int, unit: int) -> list[Any]:
        """Read ``count`` registers (or bits) of ``table`` from ``address`` on unit ``unit``."""
        # _execute inlined: this is the poll loop's hot path
        client = self._client
        if client is None or not client.connected:
            client = await self._connect()
        self.stats.requests += 1
        try:
            response = await getattr(client, _READERS[table])(address, count=count, device_id=unit)
        except (ModbusException, OSError) as exc:
            raise self._failed(client, exc, ("", table, address, count, unit)) from None
        self.stats.responses += 1
        if response.isError():
            raise self._refused(response, ("", table, address, count, unit))
        expected = _READ_FUNCTIONS[table]
        if response.function_code != expected:
            raise ModbusBadResponse(
                _what("", table, address, count, unit), f"answered function {response.function_code}, not {expected}"
            )
        values = response.bits if table.bits else response.registers
        size = -(-count // 8) * 8 if table.bits else count  # bits come in whole bytes
        if len(values) != size:
            what = "bits" if table.bits else "registers"
            raise ModbusBadResponse(_what("", table, address, count, unit), f"{len(values)} {what}, asked {count}")
        return list(values[:count]) if table.bits else values  # type: ignore[no-any-return]

    async def write_registers(self, address: int, words: Sequence[int], unit: int) -> None:
        """Write holding registers: function 6 for one, 16 for several."""
        where = ("write ", Table.HOLDING_REGISTERS, address, len(words), unit)
        if len(words) == 1:
            echo = {"function_code": 6, "address": address, "registers": [words[0]]}
            await self._execute(where, echo, "write_register", address, words[0], device_id=unit)
        else:
            echo = {"function_code": 16, "address": address, "count": len(words)}
            await self._execute(where, echo, "write_registers", address, list(words), device_id=unit)

    async def write_coils(self, address: int, bits: Sequence[bool], unit: int) -> None:
        """Write coils: function 5 for one, 15 for several."""
        where = ("write ", Table.COILS, address, len(bits), unit)
        if len(bits) == 1:
            echo = {"function_code": 5, "address": address, "bits": [bool(bits[0])]}
            await self._execute(where, echo, "write_coil", address, bits[0], device_id=unit)
        else:
            echo = {"function_code": 15, "address": address, "count": len(bits)}
            await self._execute(where, echo, "write_coils", address, list(bits), device_id=unit)

    async def mask_write(self, address: int, and_mask: int, or_mask: int, unit: int) -> None:
        """Change some bits of one holding register (function 22): ``(current & and) | (or & ~and)``."""
        await self._execute(
            ("mask write ", Table.HOLDING_REGISTERS, address, 1, unit),
            {"function_code": 22, "address": address, "and_mask": and_mask, "or_mask": or_mask},
            "mask_write_register",
            address=address,
            and_mask=and_mask,
            or_mask=or_mask,
            device_id=unit,
        )

    async def close(self) -> None:
        """Close the connection (it reopens on the next request)."""
        async with self._lock:
            self._drop()


def _what(action: str, table: Table, address: int, count: int, unit: int) -> str:
    span = f"{address}" if count == 1 else f"{address}..{address + count - 1}"
    return f"{action}unit {unit} {table.value} {span}"
