"""Binary framing against little struct-sending servers: length-prefixed and fixed-size frames."""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import OperationalState, RobotState, Telemetry

pytestmark = pytest.mark.timeout(60)

BODY = struct.Struct("<iihBB2x8s")  # x mm, y mm, heading centidegrees, charge %, mode, padding, task


def frame(x: int, y: int, heading: int, soc: int, mode: int, task: bytes) -> bytes:
    body = BODY.pack(x, y, heading, soc, mode, task)
    return struct.pack("!H", len(body)) + body


@asynccontextmanager
async def serving(
    handler: Callable[[asyncio.StreamReader, asyncio.StreamWriter], Awaitable[None]],
) -> AsyncIterator[int]:
    server = await asyncio.start_server(handler, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        server.close()


def block(port: int, **fields: Any) -> dict[str, Any]:
    return {
        "type": "tcp",
        "name": "packed",
        "fleet": "packed",
        "offline_after": 2,
        "backoff": {"initial": 0.1, "maximum": 0.5},
        "robots": [{"id": "agv-1", "host": "127.0.0.1", "port": port}],
        **fields,
    }


async def state_where(client: FleetClient, predicate: Callable[[RobotState], bool], what: str) -> RobotState:
    key = keys.state("packed", "agv-1")

    async def check() -> RobotState | None:
        s = (await client.states(key)).get(key)
        return s if s is not None and predicate(s) else None

    return await wait_until(check, interval=0.1, message=what)


async def test_length_prefixed_frames(config_text: Any) -> None:
    connections = 0
    desync = asyncio.Event()

    async def robot(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        if connections == 1:
            writer.write(frame(1500, -250, 9000, 80, 1, b"job-7"))
            writer.write(struct.pack("!H", 3) + b"abc")  # a body of the wrong size: skipped, counted
            writer.write(frame(2500, 750, -4500, 79, 9, b"job-7"))
            await desync.wait()
            writer.write(struct.pack("!H", 0xFFFF))  # beyond max_length: no way to resynchronise
        else:
            writer.write(frame(100, 200, 18000, 100, 2, b""))
        await writer.drain()
        await reader.read()  # until the gateway hangs up
        writer.close()

    framing = {
        "type": "binary",
        "header": "!H",
        "max_length": 256,
        "byte_order": "<",
        "fields": [
            {"name": "x", "format": "i"},
            {"name": "y", "format": "i"},
            {"name": "heading", "format": "h"},
            {"name": "soc", "format": "B"},
            {"name": "mode", "format": "B"},
            {"format": "2x"},
            {"name": "task", "format": "8s"},
        ],
    }
    frames = {
        "state": {
            "pose.x": {"path": "x", "unit": "mm"},
            "pose.y": {"path": "y", "unit": "mm"},
            "pose.theta": {"path": "heading", "unit": "centideg"},
            "battery.percent": {"path": "soc", "unit": "percent"},
            "operational_state": {"path": "mode", "map": {0: "idle", 1: "moving", 2: "charging", 9: "emergency_stop"}},
            "task_id": {"path": "task", "optional": True},
        },
        "telemetry": {"frame": {"length": {"path": "length"}}},
    }
    async with serving(robot) as port:
        text = config_text(block(port, framing=framing, frames=frames))
        async with running_gateway(text) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            s = await state_where(
                client, lambda s: s.operational_state is OperationalState.EMERGENCY_STOP, "the second frame"
            )
            assert s.pose is not None and s.battery is not None
            assert (s.pose.x, s.pose.y) == (pytest.approx(2.5), pytest.approx(0.75))
            assert s.pose.theta == pytest.approx(-math.pi / 4)
            assert s.battery.percent == 79
            assert s.task_id == "job-7"
            tele = (await bus.get(keys.telemetry("packed", "agv-1", "frame")))[0].model(Telemetry)
            assert tele.readings[0].value == BODY.size
            robot_counters = gw.stats.robots["packed/agv-1"]
            assert robot_counters.rejected["frame_size"] == 1

            desync.set()
            s = await state_where(
                client, lambda s: s.operational_state is OperationalState.CHARGING, "the frame after reconnecting"
            )
            assert s.task_id == ""
            assert connections == 2
            assert "outside 0..256" in (robot_counters.last_error or "")


async def test_fixed_size_frames_polled(config_text: Any) -> None:
    layout = struct.Struct(">iiHB")
    requests = 0

    async def robot(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal requests
        while (await reader.read(1)) == b"?":
            requests += 1
            writer.write(layout.pack(requests * 10, -requests, 90, 55))
            await writer.drain()
        writer.close()

    framing = {"type": "binary", "format": ">iiHB", "names": ["x", "y", "heading", "_"]}
    frames = {
        "state": {
            "pose.x": {"path": "x", "unit": "mm"},
            "pose.y": {"path": "y", "unit": "mm"},
            "pose.theta": {"path": "heading", "unit": "deg"},
        }
    }
    poll = [{"send": "?", "period": 0.1, "count": 1, "timeout": 2}]
    async with (
        serving(robot) as port,
        running_gateway(config_text(block(port, framing=framing, frames=frames, poll=poll))) as gw,
        consumer_bus(gw) as bus,
    ):
        s = await state_where(
            FleetClient(bus), lambda s: s.pose is not None and s.pose.x >= 0.03, "three polled frames"
        )
        assert s.pose is not None
        assert s.pose.y == pytest.approx(-s.pose.x / 10)
        assert s.pose.theta == pytest.approx(math.pi / 2)
        assert s.battery is None  # '_' skipped that value
        assert requests >= 3
        assert gw.stats.robots["packed/agv-1"].rejected == {}
