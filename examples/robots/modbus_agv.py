"""A simulated AGV behind a Modbus TCP server (pymodbus), for the modbus connector's examples, tests and bench.

Register map (the AGV-X profile, ``examples/configs/profiles/agv-x.yaml``)::

    input registers (read only)
      0-1   x             int32   mm
      2-3   y             int32   mm
      4     heading       int16   centidegrees (-18000..18000)
      5     battery       uint16  permille
      6     state         uint16  0 idle, 1 moving, 2 paused, 3 charging, 4 error, 5 docking
      7     error_code    uint16  0 none, 17 battery low
      8     speed         int16   mm/s
      9     flags         uint16  bit 0 charging, bit 1 e-stop, bit 2 arrived, bits 8-11 drive mode
      10-11 voltage       float32 V, word order little
      12-13 odometer      uint32  mm, word order little
      16-23 model         string  16 bytes
      24-27 uptime        float64 s
    holding registers
      100-101 target_x    int32   mm
      102-103 target_y    int32   mm
      104     target_theta int16  centidegrees
      105     command     uint16  1 pause, 2 resume, 3 cancel, 4 dock (kept as written)
      106     max_speed   uint16  mm/s
    coils
      0     go            write 1: drive to the target
    discrete inputs
      0     estop_button

Run ``python examples/robots/modbus_agv.py --port 5020 --units 3`` (unit ids 1..3 on
one port) or ``--ports 4`` (ports 5020..5023); it binds 127.0.0.1 unless told otherwise.
``--latency 2`` answers every request after 2 ms, like a PLC's scan cycle.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import struct
import sys
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

IDLE, MOVING, PAUSED, CHARGING, ERROR, DOCKING = range(6)
CMD_PAUSE, CMD_RESUME, CMD_CANCEL, CMD_DOCK = 1, 2, 3, 4
INPUT_SIZE, HOLDING_START, HOLDING_SIZE = 32, 100, 16
DOCK = (0.0, 0.0)


def _words(fmt: str, value: Any, little_words: bool = False) -> list[int]:
    data = struct.pack(f">{fmt}", value)
    words = [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]
    return words[::-1] if little_words else words


def _value(fmt: str, words: Sequence[int]) -> Any:
    return struct.unpack(f">{fmt}", b"".join(w.to_bytes(2, "big") for w in words))[0]


class Agv:
    """One AGV's kinematics and its Modbus memory (the server's own register lists)."""

    def __init__(self, unit: int, x: float = 0.0, y: float = 0.0, latency: float = 0.0):
        self.unit = unit
        self.latency = latency
        """Seconds each request waits before it is answered (a PLC's scan cycle)."""
        self.x, self.y, self.heading = x, y, 0.0
        self.target: tuple[float, float, float] | None = None
        self.battery = 0.9
        self.state = IDLE
        self.speed = 0.0
        self.odometer = 0.0
        self.arrived = False
        self.resume_state = IDLE
        self.started = time.monotonic()
        self.requests: Counter[int] = Counter()
        """Requests served, by function code."""
        self._input: list[int] | None = None
        self._holding: list[int] | None = None

    def device(self) -> SimDevice:
        """The pymodbus device of this AGV (separate tables; bit addressing for coils)."""
        holding = [0] * HOLDING_SIZE
        holding[6] = 1000
        return SimDevice(
            self.unit,
            simdata=(
                [SimData(0, count=16, values=False, datatype=DataType.BITS)],
                [SimData(0, count=16, values=False, datatype=DataType.BITS)],
                [SimData(HOLDING_START, values=holding, datatype=DataType.REGISTERS)],
                [SimData(0, values=[0] * INPUT_SIZE, datatype=DataType.REGISTERS)],
            ),
            action=self._action,
        )

    def attach(self, server: ModbusTcpServer) -> None:
        """Find this AGV's register lists in the running server."""
        runtime = server.context.devices[self.unit]  # type: ignore[union-attr]
        self._input = runtime.block["i"][2]
        self._holding = runtime.block["h"][2]
        self.publish()

    # ------------------------------------------------------------------ requests

    async def _action(
        self, fc: int, start: int, address: int, count: int, registers: list[int], values: list[int] | list[bool] | None
    ) -> None:
        self.requests[fc] += 1
        if self.latency:
            await asyncio.sleep(self.latency)
        if values is None:
            return None
        if fc in (5, 15) and address == 0 and values[0]:
            asyncio.get_running_loop().call_soon(self.go)
        elif fc in (6, 16) and address <= HOLDING_START + 5 < address + len(values):
            self.command(int(values[HOLDING_START + 5 - address]))
        return None

    def holding(self, address: int, count: int) -> list[int]:
        """Holding registers as the clients wrote them."""
        assert self._holding is not None
        off = address - HOLDING_START
        return self._holding[off : off + count]

    def go(self) -> None:
        """Start driving to the target registers."""
        tx = _value("i", self.holding(100, 2))
        ty = _value("i", self.holding(102, 2))
        tt = _value("h", self.holding(104, 1))
        self.target = (float(tx), float(ty), math.radians(tt / 100.0))
        self.arrived = False
        if self.state != PAUSED:
            self.state = MOVING

    def command(self, code: int) -> None:
        """Apply a command register write."""
        if code == CMD_PAUSE and self.state in (IDLE, MOVING, DOCKING):
            self.resume_state = self.state
            self.state = PAUSED
        elif code == CMD_RESUME and self.state == PAUSED:
            self.state = self.resume_state
        elif code == CMD_CANCEL:
            self.target = None
            self.state = IDLE
        elif code == CMD_DOCK:
            self.target = (DOCK[0], DOCK[1], 0.0)
            self.state = DOCKING

    # ------------------------------------------------------------------ kinematics

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds and publish the registers."""
        self.speed = 0.0
        if self.state in (MOVING, DOCKING) and self.target is not None:
            max_speed = float(self.holding(106, 1)[0] or 1000)
            tx, ty, tt = self.target
            dx, dy = tx - self.x, ty - self.y
            dist = math.hypot(dx, dy)
            stepd = max_speed * dt
            if dist <= stepd:
                self.x, self.y, self.heading = tx, ty, tt
                self.odometer += dist
                self.target = None
                self.arrived = True
                self.state = CHARGING if self.state == DOCKING else IDLE
            else:
                self.heading = math.atan2(dy, dx)
                self.x += dx / dist * stepd
                self.y += dy / dist * stepd
                self.odometer += stepd
                self.speed = max_speed
            self.battery = max(0.0, self.battery - 0.00002 * stepd)
        elif self.state == CHARGING:
            self.battery = min(1.0, self.battery + 0.01 * dt)
        self.publish()

    def publish(self) -> None:
        """Write the state into the input registers."""
        if self._input is None:
            return
        heading = math.degrees(math.atan2(math.sin(self.heading), math.cos(self.heading)))
        flags = (self.state == CHARGING) | (self.arrived << 2) | (1 << 8)
        words = (
            _words("i", round(self.x))
            + _words("i", round(self.y))
            + _words("h", round(heading * 100))
            + [
                round(self.battery * 1000),
                self.state,
                17 if self.battery < 0.1 else 0,
                *_words("h", round(self.speed)),
                flags,
            ]
            + _words("f", 46.0 + 6.0 * self.battery, little_words=True)
            + _words("I", round(self.odometer) & 0xFFFFFFFF, little_words=True)
            + [0, 0]
            + _words("16s", b"AGV-X")
            + _words("d", time.monotonic() - self.started)
        )
        self._input[: len(words)] = words


class AgvServer:
    """One Modbus TCP server on ``host:port`` serving AGVs with unit ids ``units``."""

    def __init__(
        self, port: int, units: Sequence[int] = (1,), host: str = "127.0.0.1", rate: float = 20.0, latency: float = 0.0
    ):
        self.host, self.port, self.rate = host, port, rate
        self.agvs = {u: Agv(u, x=1000.0 * (u - 1), latency=latency) for u in units}
        self.server: ModbusTcpServer | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> AgvServer:
        """Listen and start the simulation."""
        self.server = ModbusTcpServer([a.device() for a in self.agvs.values()], address=(self.host, self.port))
        await self.server.serve_forever(background=True)
        for agv in self.agvs.values():
            agv.attach(self.server)
        self._task = asyncio.create_task(self._tick())
        return self

    async def _tick(self) -> None:
        dt = 1.0 / self.rate
        while True:
            await asyncio.sleep(dt)
            for agv in self.agvs.values():
                agv.step(dt)

    async def stop(self) -> None:
        """Stop the simulation and close the server and its connections."""
        if self._task is not None:
            self._task.cancel()
            self._task = None
        if self.server is not None:
            await self.server.shutdown()
            self.server = None

    def requests(self) -> int:
        """Requests served so far, every unit and function."""
        return sum(sum(a.requests.values()) for a in self.agvs.values())

    async def __aenter__(self) -> AgvServer:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


async def serve(host: str, port: int, ports: int, units: int, rate: float, latency: float = 0.0) -> None:
    """Run ``ports`` servers with ``units`` AGVs each until cancelled."""
    servers = [await AgvServer(port + i, range(1, units + 1), host, rate, latency).start() for i in range(ports)]
    last = f"..{port + ports - 1}" if ports > 1 else ""
    print(f"modbus AGV sim on {host}:{port}{last}, units 1..{units}", flush=True)
    try:
        await asyncio.Event().wait()
    finally:
        for s in servers:
            await s.stop()


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5020, help="first TCP port (default 5020)")
    p.add_argument("--ports", type=int, default=1, help="how many consecutive ports (default 1)")
    p.add_argument("--units", type=int, default=1, help="AGVs per port, unit ids 1..N (default 1)")
    p.add_argument("--rate", type=float, default=20.0, help="simulation steps per second (default 20)")
    p.add_argument("--latency", type=float, default=0.0, help="milliseconds before each answer (default 0)")
    args = p.parse_args(argv)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve(args.host, args.port, args.ports, args.units, args.rate, args.latency / 1000.0))
    return 0


if __name__ == "__main__":
    sys.exit(main())
