"""The example robot as a subprocess: killed, the robot goes offline; restarted, it comes back by itself."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, MoveToGoal, OperationalState, PresenceStatus

pytestmark = pytest.mark.timeout(60)

ROBOT = Path(__file__).resolve().parents[3] / "examples" / "robots" / "arcl_robot.py"


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def start_robot(password: str) -> Iterator[Any]:
    procs: list[subprocess.Popen[bytes]] = []

    async def start(port: int) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen([sys.executable, str(ROBOT), "--port", str(port), "--password", password,
                                 "--speed", "8000"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(proc)
        await wait_until(lambda: _listening(port), timeout=15, message="the robot process listening")
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


async def test_robot_restarted(start_robot: Any, connector_block: Any, config_text: Any) -> None:
    port = free_port()
    proc = await start_robot(port)
    async with running_gateway(config_text(connector_block(port))) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        presence_key = keys.presence("arcl", "ld-1")

        async def status() -> PresenceStatus | None:
            p = (await client.presence()).get(presence_key)
            return p.status if p else None

        await wait_until(lambda: _is(status, PresenceStatus.ONLINE), timeout=15, message="online")
        proc.terminate()
        await asyncio.to_thread(proc.wait, 10)
        await wait_until(lambda: _is(status, PresenceStatus.OFFLINE), timeout=15, message="offline")
        states = await client.states(keys.state("arcl", "ld-1"))
        assert next(iter(states.values())).operational_state is OperationalState.OFFLINE
        r = await client.send("arcl", "ld-1", MoveToGoal(goal="goal_1"))
        assert r.status is CommandStatus.UNREACHABLE

        await start_robot(port)
        await wait_until(lambda: _is(status, PresenceStatus.ONLINE), timeout=15, message="online again")
        r = await client.send("arcl", "ld-1", MoveToGoal(goal="goal_1"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_1")
        assert gw.stats.robots["arcl/ld-1"].reconnects >= 1


async def _is(status: Any, wanted: PresenceStatus) -> bool:
    return await status() is wanted
