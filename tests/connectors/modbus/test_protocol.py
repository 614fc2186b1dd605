"""A device that answers, but not what was asked: another function code, another number of registers, a
write echo that differs from the request. A raw Modbus TCP server on a real socket (pymodbus's server
always answers right)."""

from __future__ import annotations

import asyncio
import struct
from pathlib import Path

import pytest

from fleetmesh.connectors.modbus.connector import ModbusConnector
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus
from fleetmesh.schemas.models import Custom

pytestmark = pytest.mark.timeout(60)

STATE = "fleetmesh/robot/plc/plc-1/state"
PROFILE = """
registers:
  level: {table: holding_registers, address: 0, type: uint16}
  pair:  {table: holding_registers, address: 2, type: uint32}
state:
  extra.level: {path: level}
commands:
  set_level: [{register: level, value: "${level}"}]
  set_pair:  [{register: pair, value: "${pair}"}]
  set_checked: {write: [{register: level, value: "${level}"}], readback: true}
"""


class RawDevice:
    """Modbus TCP over a plain socket: holding registers 0..7, reads (3) and writes (6, 16), every answer
    open to a twist: ``wrong_function`` (a read answered as function 4, from other data), ``extra``
    registers on reads, ``echo_off`` (a write echoed with another value or count, the write ignored),
    ``ignore_writes`` (a write echoed right, but ignored)."""

    def __init__(self) -> None:
        self.holding = [7, 0, 0, 0, 0, 0, 0, 0]
        self.wrong_function = False
        self.extra = 0
        self.echo_off = False
        self.ignore_writes = False
        self.server: asyncio.Server | None = None
        self.port = 0

    async def __aenter__(self) -> RawDevice:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self.server is not None
        self.server.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                tid, _proto, length, unit = struct.unpack(">HHHB", await reader.readexactly(7))
                pdu = await reader.readexactly(length - 1)
                body = self._answer(pdu)
                writer.write(struct.pack(">HHHB", tid, 0, len(body) + 1, unit) + body)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()

    def _answer(self, pdu: bytes) -> bytes:
        fc, address, arg = pdu[0], *struct.unpack(">HH", pdu[1:5])
        if fc == 3:
            words = self.holding[address : address + arg] + [0xEEEE] * self.extra
            if self.wrong_function:
                fc, words = 4, [999] * arg
            return bytes([fc, 2 * len(words)]) + b"".join(struct.pack(">H", w) for w in words)
        if fc == 6:
            if not (self.echo_off or self.ignore_writes):
                self.holding[address] = arg
            return struct.pack(">BHH", 6, address, arg ^ 1 if self.echo_off else arg)
        if fc == 16:
            values = struct.unpack(f">{arg}H", pdu[6 : 6 + 2 * arg])
            if not (self.echo_off or self.ignore_writes):
                self.holding[address : address + arg] = values
            return struct.pack(">BHH", 16, address, arg + 1 if self.echo_off else arg)
        return bytes([fc | 0x80, 1])


def _yaml(port: int, profile: Path) -> str:
    return f"""
gateway: {{id: gw-raw}}
connectors:
  - type: modbus
    name: modbus
    fleet: plc
    period: 0.05
    timeout: 1
    profiles: {{raw: {profile}}}
    devices: [{{id: plc-1, port: {port}, profile: raw}}]
"""


async def _level(client: FleetClient) -> object:
    state = (await client.states()).get(STATE)
    return state.extra.get("level") if state is not None and state.extra else None


async def test_a_write_echo_that_differs_fails_the_command(tmp_path: Path) -> None:
    """A device echoing another value (function 6) or count (function 16) than was written did not write
    what was asked, but the command said succeeded. Now it fails, saying what the echo said."""
    profile = tmp_path / "raw.yaml"
    profile.write_text(PROFILE)
    async with RawDevice() as device, running_gateway(_yaml(device.port, profile)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _level(client), message="the first state")
        ok = await client.send("plc", "plc-1", Custom(name="set_level", params={"level": 42}), timeout=10)
        assert ok.status == CommandStatus.SUCCEEDED, ok.message
        assert device.holding[0] == 42
        device.echo_off = True
        one = await client.send("plc", "plc-1", Custom(name="set_level", params={"level": 40}), timeout=10)
        assert one.status == CommandStatus.FAILED, one.message
        assert "echo" in one.message and "41" in one.message, one.message
        two = await client.send("plc", "plc-1", Custom(name="set_pair", params={"pair": 70000}), timeout=10)
        assert two.status == CommandStatus.FAILED, two.message
        assert "echo" in two.message and "count is 3, sent 2" in two.message, two.message
        assert device.holding[:4] == [42, 0, 0, 0]
        device.echo_off, device.ignore_writes = False, True  # a right echo: only the read-back tells
        checked = await client.send("plc", "plc-1", Custom(name="set_checked", params={"level": 5}), timeout=10)
        assert checked.status == CommandStatus.FAILED, checked.message
        assert "read-back of level" in checked.message and "is 42, wrote 5" in checked.message


@pytest.mark.parametrize("twist", ["wrong_function", "extra"])
async def test_a_read_answered_with_another_function_or_length_is_rejected(tmp_path: Path, twist: str) -> None:
    """A read of holding registers answered as function 4 (input registers: other data) was decoded as if
    it were the holding registers, and one answered with more registers than asked was taken too. Now the
    block is a ``bad_response`` rejection and nothing of it reaches the state; the device stays online."""
    profile = tmp_path / "raw.yaml"
    profile.write_text(PROFILE)
    async with RawDevice() as device, running_gateway(_yaml(device.port, profile)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _level(client), message="the first state")
        counters = gw.stats.robot("modbus", "plc", "plc-1")
        if twist == "wrong_function":
            device.wrong_function = True
        else:
            device.extra = 3
        await wait_until(
            lambda: counters.rejected.get("bad_response", 0) >= 3, timeout=20, message="the odd answers rejected"
        )
        assert await _level(client) == 7  # never the other function's 999
        handle = gw.contexts["modbus"].robots[("plc", "plc-1")]
        assert handle.online
        connector = gw.contexts["modbus"].connector
        assert isinstance(connector, ModbusConnector)
        assert connector.devices[("plc", "plc-1")].link.stats.connects == 1
