"""The tcp connector against the ARCL-like example robot, over real sockets and a real Zenoh bus."""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import (
    Cancel,
    CommandStatus,
    Dock,
    MoveTo,
    MoveToGoal,
    OperationalState,
    Pose,
    PresenceStatus,
    RobotState,
    Telemetry,
    Teleop,
)

pytestmark = pytest.mark.timeout(60)

FLEET, RID = "arcl", "ld-1"


async def latest(client: FleetClient) -> RobotState | None:
    states = await client.states(keys.state(FLEET, RID), timeout=2.0)
    return next(iter(states.values()), None)


async def state_where(client: FleetClient, predicate: Any, what: str, timeout: float = 60.0) -> RobotState:
    async def check() -> RobotState | None:
        s = await latest(client)
        return s if s is not None and predicate(s) else None

    return await wait_until(check, timeout=timeout, interval=0.1, message=what)


async def test_login_and_parsing(
    robot: Any, connector_block: Any, config_text: Any, password: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    async with running_gateway(config_text(connector_block(robot.port))) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        state = await state_where(
            client,
            lambda s: s.pose is not None and s.battery is not None and s.extra.get("localization_score") is not None,
            "a full state",
        )
        assert robot.logins == 1
        assert state.pose is not None and state.battery is not None
        assert state.pose.x == pytest.approx(1.0)  # 1000 mm
        assert state.pose.y == pytest.approx(-2.0)  # -2000 mm
        assert state.pose.theta == pytest.approx(math.pi / 2)  # 90 deg
        assert state.battery.percent == pytest.approx(87.5)
        assert state.battery.charging is False
        assert state.operational_state is OperationalState.IDLE
        assert state.extra == {"status": "Idle", "localization_score": pytest.approx(0.953)}
        assert (state.vendor, state.model) == ("Omron", "LD")

        tele = await wait_until(
            lambda: bus.get(keys.telemetry(FLEET, RID, "health"), timeout=2.0), message="health telemetry"
        )
        reading = tele[0].model(Telemetry).readings[0]
        assert (reading.name, reading.unit) == ("temperature", "degC")
        assert 31 <= float(reading.value) <= 33  # type: ignore[arg-type]

        presence = await client.presence()
        assert presence[keys.presence(FLEET, RID)].status is PresenceStatus.ONLINE
        assert gw.stats.robots[f"{FLEET}/{RID}"].rejected == {}
    assert password not in caplog.text


async def test_bad_password_backs_off(
    robot: Any,
    connector_block: Any,
    config_text: Any,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("ARCL_PASSWORD", "wrong-password-123")
    block = connector_block(robot.port, backoff={"initial": 0.1, "factor": 2.0, "maximum": 1.0, "jitter": 0.0})
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: robot.connections >= 4, message="four login attempts")
        seen = robot.connections
        await asyncio.sleep(1.0)
        # a tight reconnect loop would make hundreds of attempts; the backoff allows about one more here
        assert robot.connections <= seen + 2
        t = robot.connection_times
        gaps = [b - a for a, b in itertools.pairwise(t)]
        assert gaps[2] > 1.5 * gaps[0], gaps  # 0.1 s, 0.2 s, 0.4 s...
        assert robot.logins == 0

        counters = gw.stats.robots[f"{FLEET}/{RID}"]
        assert "refused the login" in (counters.last_error or "")
        assert "Invalid password" in (counters.last_error or "")
        presence = await FleetClient(bus).presence()
        assert presence[keys.presence(FLEET, RID)].status is PresenceStatus.OFFLINE
    assert "wrong-password-123" not in caplog.text
    assert "refused the login" in caplog.text


async def test_commands_through_the_bus(robot: Any, connector_block: Any, config_text: Any) -> None:
    async with running_gateway(config_text(connector_block(robot.port))) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await state_where(client, lambda s: s.pose is not None, "the robot online")

        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_1"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_1")
        await state_where(
            client,
            lambda s: s.pose is not None and s.pose.x == pytest.approx(2.0) and s.pose.y == pytest.approx(0.0),
            "the pose at goal_1",
        )

        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_blocked"))
        assert (r.status, r.message) == (CommandStatus.FAILED, "Failed going to goal goal_blocked")

        r = await client.send(FLEET, RID, MoveToGoal(goal="nowhere"))
        assert (r.status, r.message) == (CommandStatus.REJECTED, "CommandError: goto nowhere")

        r = await client.send(FLEET, RID, MoveTo(pose=Pose(x=1.5, y=-0.5, theta=math.pi / 2)))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at point 1500 -500 90")
        assert "gotoPoint 1500 -500 90" in robot.received

        r = await client.send(FLEET, RID, Teleop(linear=0.5))
        assert r.status is CommandStatus.REJECTED
        assert "does not support 'velocity'" in r.message

        r = await client.send(FLEET, RID, Dock())
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at dock")
        await state_where(
            client,
            lambda s: (
                s.battery is not None
                and s.battery.charging is True
                and s.operational_state is OperationalState.CHARGING
            ),
            "docked and charging",
        )

        # one outstanding command per robot: a cancel takes over from a goto still driving
        robot.speed = 400.0
        goto = asyncio.create_task(client.send(FLEET, RID, MoveToGoal(goal="goal_3")))
        await wait_until(lambda: robot.status == "Going to goal_3", message="the robot driving")
        r = await client.send(FLEET, RID, Cancel())
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Stopped")
        r = await goto
        assert r.status is CommandStatus.FAILED
        assert r.message.startswith("superseded by command")
        commands = gw.stats.robots[f"{FLEET}/{RID}"].commands
        assert commands["succeeded"] == 4 and commands["failed"] == 2 and commands["rejected"] == 2


async def test_accepted_when_no_outcome_in_time(robot: Any, connector_block: Any, config_text: Any) -> None:
    block = connector_block(robot.port)
    block["commands"]["move_to_goal"]["timeout"] = 0.5
    robot.speed = 300.0
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await state_where(client, lambda s: s.pose is not None, "the robot online")
        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_2"))
        assert r.status is CommandStatus.ACCEPTED
        assert r.message.startswith("Going to goal_2")


@pytest.mark.parametrize("coalesce", [True, False])
async def test_unsolicited_estop(robot: Any, connector_block: Any, config_text: Any, coalesce: bool) -> None:
    block = connector_block(robot.port, coalesce=coalesce)
    block["poll"][0]["period"] = 30.0  # the state below can only come from the unsolicited lines
    block["session"]["keepalive"] = {"send": "echo", "period": 0.1}
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await state_where(client, lambda s: s.operational_state is OperationalState.IDLE, "the robot idle")

        robot.press_estop()
        await state_where(
            client, lambda s: s.operational_state is OperationalState.EMERGENCY_STOP, "emergency_stop on the bus"
        )
        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_1"))
        assert r.status is CommandStatus.FAILED
        assert "emergency stop" in r.message

        robot.relieve_estop()
        await state_where(client, lambda s: s.operational_state is OperationalState.IDLE, "idle after relief")
        await wait_until(lambda: robot.received.count("echo") >= 2, message="keepalive lines")


@pytest.mark.parametrize("keepalive", ["ping", "status"])
async def test_a_keepalive_error_is_not_the_reply_of_the_outstanding_command(
    robot: Any, connector_block: Any, config_text: Any, keepalive: str
) -> None:
    """A reply belongs to the request that caused it: the keepalive's ``CommandError: ping`` (its line
    matches ``command_errors``) does not reject the goto driving meanwhile, nor do a poll's lines."""
    block = connector_block(robot.port)
    block["session"]["keepalive"] = {"send": keepalive, "period": 0.05}
    if keepalive == "status":  # a poll that errors, next to the normal one
        block["poll"].append({"send": "ping", "period": 0.05, "timeout": 0.5, "quiet": 0.05})
        block["session"]["keepalive"] = {"send": "echo", "period": 0.05}
    robot.speed = 2000.0  # goal_1 is 2 m away: a second of keepalives and polls while it drives
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await state_where(client, lambda s: s.pose is not None, "the robot online")
        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_1"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_1")
        assert robot.received.count("ping") >= 5
        # a real error of the command is still its reply, keepalives and polls in flight or not
        for _ in range(5):
            r = await client.send(FLEET, RID, MoveToGoal(goal="nowhere"))
            assert (r.status, r.message) == (CommandStatus.REJECTED, "CommandError: goto nowhere")
        r = await client.send(FLEET, RID, MoveToGoal(goal="goal_2"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_2")


async def test_garbage_and_overlong_lines(connector_block: Any, config_text: Any, password: str) -> None:
    """A peer that sends undecodable bytes, a value out of range, and a 10 MB line without a newline."""
    done = asyncio.Event()
    connections = 0

    async def peer(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        writer.write(b"Enter password:")
        await reader.readline()
        writer.write(b"Welcome to the server.\r\nEnd of commands\r\n")
        writer.write(b"\xff\xfe\x00 not text\r\n")  # not utf-8
        writer.write(b"StateOfCharge: 150.0\r\n")  # beyond 100 %: the state does not validate
        chunk = b"x" * (1 << 20)
        for _ in range(10):
            writer.write(chunk)
            await writer.drain()
        writer.write(b"\r\nStateOfCharge: 42.0\r\nLocation: 1000 2000 0\r\n")
        await writer.drain()
        await done.wait()
        writer.close()

    server = await asyncio.start_server(peer, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    block = connector_block(port, poll=[])
    try:
        async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            state = await state_where(
                client, lambda s: s.battery is not None and s.pose is not None, "the lines after the garbage"
            )
            assert state.battery is not None and state.battery.percent == pytest.approx(42.0)
            assert state.pose is not None and state.pose.y == pytest.approx(2.0)
            rejected = gw.stats.robots[f"{FLEET}/{RID}"].rejected
            assert rejected["line_too_long"] == 1
            assert rejected["encoding"] == 1
            assert rejected["mapping"] == 1
            session = gw.connectors[0].sessions[RID]  # type: ignore[attr-defined]
            assert session.reader.high_water <= 4096 + 65536 + 2  # max_length + one read chunk
            assert connections == 1  # survived without reconnecting
            done.set()
    finally:
        done.set()
        server.close()


async def test_poll_reply_ends_on_quiet(robot: Any, connector_block: Any, config_text: Any) -> None:
    """Without 'until', a reply ends after a quiet gap, long before the poll's timeout."""
    block = connector_block(robot.port, poll=[{"send": "status", "period": 0.05, "quiet": 0.1, "timeout": 30}])
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: robot.received.count("status") >= 3, message="three polls")
        state = await state_where(FleetClient(bus), lambda s: s.battery is not None, "a polled state")
        assert state.battery is not None and state.battery.percent == pytest.approx(87.5, abs=0.5)
        assert gw.stats.robots[f"{FLEET}/{RID}"].rejected == {}


async def test_a_robot_that_answers_every_other_poll_keeps_its_session(
    connector_block: Any, config_text: Any, password: str
) -> None:
    """Each unanswered poll is a failure, but an answer starts the count again: with ``offline_after: 2``
    a robot that skips every other poll is never two in a row, so its one connection stays up."""
    connections = polls = 0

    async def flaky(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections, polls
        connections += 1
        writer.write(b"Enter password:")
        await reader.readline()
        writer.write(b"End of commands\r\n")
        while line := await reader.readline():
            if line.strip() == b"status":
                polls += 1
                if polls % 2:
                    writer.write(b"StateOfCharge: 55.0\r\nTemperature: 30\r\n")
        writer.close()

    server = await asyncio.start_server(flaky, "127.0.0.1", 0)
    block = connector_block(server.sockets[0].getsockname()[1], offline_after=2)
    block["poll"] = [{"send": "status", "period": 0.05, "until": "^Temperature:", "timeout": 0.2}]
    try:
        async with running_gateway(config_text(block)) as gw:
            await wait_until(lambda: polls >= 8, timeout=15, message="eight polls")
            counters = gw.stats.robots[f"{FLEET}/{RID}"]
            assert connections == 1
            assert counters.failures.get("poll", 0) >= 3 and "unresponsive" not in counters.failures
            assert "no reply to 'status' within 0.2 s" in (counters.last_error or "")
    finally:
        server.close()


@pytest.mark.parametrize(
    ("polled", "reason"), [(True, "polls in a row went unanswered"), (False, "nothing received for")]
)
async def test_silent_robot_is_dropped_and_redialed(
    connector_block: Any, config_text: Any, password: str, polled: bool, reason: str
) -> None:
    """A robot that logs in, then says nothing more: unresponsive, and dialed again (with backoff)."""
    connections = 0

    async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        writer.write(b"Enter password:")
        await reader.readline()
        writer.write(b"End of commands\r\n")
        while await reader.read(4096):
            pass
        writer.close()

    server = await asyncio.start_server(silent, "127.0.0.1", 0)
    block = connector_block(server.sockets[0].getsockname()[1])
    if polled:
        block["poll"] = [{"send": "status", "period": 0.1, "until": "^Temperature:", "timeout": 0.2}]
    else:
        block["poll"] = []
        block["session"]["keepalive"] = {"idle_timeout": 0.3}
    try:
        async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            counters = gw.stats.robots[f"{FLEET}/{RID}"]
            await wait_until(lambda: connections >= 3, message="dialed again, twice")
            assert reason in (counters.last_error or "")
            presence = (await client.presence()).get(keys.presence(FLEET, RID))
            if polled:  # never answered a poll: never online
                assert presence is not None and presence.status is PresenceStatus.OFFLINE
                assert counters.normalized == 0
    finally:
        server.close()
