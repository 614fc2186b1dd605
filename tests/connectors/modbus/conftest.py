"""Fixtures for the Modbus connector's tests: real pymodbus servers on loopback.

``agv`` is the example robot (examples/robots/modbus_agv.py) loaded as a module
and run in-process, so the tests can count the requests it serves;
``RegisterServer`` is a plain pymodbus server holding words the test chose.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from fleetmesh.gateway.testing import free_port, import_script

REPO = Path(__file__).resolve().parents[3]
SIMULATOR = REPO / "examples" / "robots" / "modbus_agv.py"
PROFILE = REPO / "examples" / "configs" / "profiles" / "agv-x.yaml"
EXAMPLE = REPO / "examples" / "configs" / "modbus_agv.yaml"


def _load_simulator() -> ModuleType:
    return import_script(SIMULATOR, "fleetmesh_example_modbus_agv")


@pytest.fixture(scope="session")
def agv_sim() -> ModuleType:
    """The example AGV simulator module."""
    return _load_simulator()


@pytest.fixture
def port() -> int:
    """A free loopback port."""
    return free_port()


def _pad16(bits: Sequence[bool]) -> list[bool]:
    """pymodbus stores bits 16 to a register: at least one register's worth, whole registers."""
    out = list(bits) or [False]
    return out + [False] * (-len(out) % 16)


class RegisterServer:
    """A pymodbus TCP server on 127.0.0.1 with holding registers, coils and discrete inputs chosen by the test.

    ``holding`` starts at address 0; ``requests`` counts the requests served by function code;
    ``clamp`` maps a holding address to the largest value a write may leave there (a device that clamps).
    """

    def __init__(
        self,
        port: int,
        holding: Sequence[int],
        coils: Sequence[bool] = (),
        inputs: Sequence[bool] = (),
        unit: int = 1,
        clamp: dict[int, int] | None = None,
    ):
        self.port = port
        self.unit = unit
        self.requests: Counter[int] = Counter()
        self.clamp = clamp or {}
        self._holding = list(holding)
        self._coils = _pad16(coils)
        self._inputs = _pad16(inputs)
        self.server: ModbusTcpServer | None = None

    async def _action(
        self, fc: int, start: int, address: int, count: int, registers: list[int], values: list[Any] | None
    ) -> None:
        if fc == 22 and values is None:
            return None  # pymodbus calls back twice for a mask write: its read, then its write
        self.requests[fc] += 1
        if values is not None and fc in (6, 16):
            for i in range(len(values)):
                limit = self.clamp.get(address + i)
                if limit is not None and values[i] > limit:
                    values[i] = limit
        return None

    async def start(self) -> RegisterServer:
        device = SimDevice(
            self.unit,
            simdata=(
                [SimData(0, values=self._coils, datatype=DataType.BITS)],
                [SimData(0, values=self._inputs, datatype=DataType.BITS)],
                [SimData(0, values=self._holding, datatype=DataType.REGISTERS)],
                [SimData(0, values=[0] * 8, datatype=DataType.REGISTERS)],
            ),
            action=self._action,
        )
        self.server = ModbusTcpServer([device], address=("127.0.0.1", self.port))
        await self.server.serve_forever(background=True)
        return self

    def holding(self, address: int, count: int = 1) -> list[int]:
        """The server's holding registers, as stored."""
        assert self.server is not None
        _start, _n, registers, _flags = self.server.context.devices[self.unit].block["h"]  # type: ignore[union-attr]
        return list(registers[address : address + count])

    def reads(self) -> int:
        """Read requests served (functions 1-4)."""
        return sum(self.requests[fc] for fc in (1, 2, 3, 4))

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.shutdown()
            self.server = None

    async def __aenter__(self) -> RegisterServer:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()
