"""The fault matrix for the tcp connector: the example robot as a real process behind a relay, killed
(SIGKILL, then restarted), frozen (SIGSTOP, then SIGCONT), slow (every chunk delayed 0.3 s) or sending
garbage (bytes that are no text, an overlong line). Each case shows its figures: whether the robot went
offline (and came back by itself), what was counted, and that a command succeeds once the fault clears."""

from __future__ import annotations

import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import (
    FAULTS,
    PeerProcess,
    Relay,
    consumer_bus,
    fault,
    free_port,
    running_gateway,
    wait_until,
)
from fleetmesh.schemas import CommandStatus, MoveToGoal, OperationalState, PresenceStatus

pytestmark = pytest.mark.timeout(90)

ROBOT = Path(__file__).resolve().parents[3] / "examples" / "robots" / "arcl_robot.py"
GARBAGE = b"\xff\xfe\x00 not text\r\n" + b"L" * 10_000 + b"\r\n"


@pytest.fixture
async def robot(password: str) -> AsyncIterator[PeerProcess]:
    port = free_port()
    peer = PeerProcess(
        [sys.executable, str(ROBOT), "--port", str(port), "--password", password, "--speed", "8000"], port
    )
    await peer.start()
    try:
        yield peer
    finally:
        peer.close()


@pytest.mark.parametrize("kind", FAULTS)
async def test_fault_matrix(kind: str, robot: PeerProcess, connector_block: Any, config_text: Any) -> None:
    relay = await Relay(robot.port).start()
    block = connector_block(relay.port)
    block["session"]["keepalive"] = {"send": "echo", "period": 0.5, "idle_timeout": 1.5}
    try:
        async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            counters = gw.stats.robot("arcl", "arcl", "ld-1")

            async def status() -> PresenceStatus | None:
                p = (await client.presence()).get(keys.presence("arcl", "ld-1"))
                return p.status if p else None

            async def is_(wanted: PresenceStatus) -> bool:
                return await status() is wanted

            await wait_until(lambda: is_(PresenceStatus.ONLINE), message="online")
            failures = sum(counters.failures.values())
            async with fault(kind, robot, relay, garbage=GARBAGE):
                if kind in ("killed", "frozen"):
                    await wait_until(lambda: is_(PresenceStatus.OFFLINE), message="offline")
                    states = await client.states(keys.state("arcl", "ld-1"))
                    assert next(iter(states.values())).operational_state is OperationalState.OFFLINE
                    r = await client.send("arcl", "ld-1", MoveToGoal(goal="goal_1"))
                    assert r.status is CommandStatus.UNREACHABLE
                else:  # a slow robot, or one that sent garbage, answers its polls still: it stays online
                    polls = counters.normalized
                    await wait_until(lambda: counters.normalized > polls + 3, message="states still coming")
            await wait_until(lambda: is_(PresenceStatus.ONLINE), message="online after the fault")
            r = await client.send("arcl", "ld-1", MoveToGoal(goal="goal_1"))
            assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_1")
            if kind in ("killed", "frozen"):
                assert sum(counters.failures.values()) > failures and counters.reconnects >= 1
                assert relay.connections >= 2  # the gateway dialed again by itself
            else:
                assert sum(counters.failures.values()) == failures and relay.connections == 1
            if kind == "garbage":
                assert counters.rejected["encoding"] == 1 and counters.rejected["line_too_long"] == 1
            assert gw.stats.connector("arcl").restarts == 0
    finally:
        await relay.close()
