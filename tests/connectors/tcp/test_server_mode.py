"""Server mode: robots dial in (ARCL's outgoing mode), identified by a handshake line or their address."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

import pytest

from fleetmesh.connectors.tcp.connector import TcpConnector
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, MoveToGoal, OperationalState, PresenceStatus

pytestmark = pytest.mark.timeout(60)


def server_block(connector_block: Any, port: int, **overrides: Any) -> dict[str, Any]:
    block = connector_block(None, mode="server", listen={"host": "127.0.0.1", "port": port}, **overrides)
    del block["robots"]
    block.update(overrides)
    return block


@contextlib.asynccontextmanager
async def dialing(robot: Any, host: str, port: int, **options: Any) -> AsyncIterator[None]:
    """``robot`` dialing the gateway (again whenever it is dropped) until the block ends; then it is closed."""
    dial = asyncio.create_task(robot.dial(host, port, **options))
    try:
        yield
    finally:
        dial.cancel()
        await robot.close()
        with contextlib.suppress(asyncio.CancelledError):
            await dial


async def presence_of(client: FleetClient, rid: str) -> PresenceStatus | None:
    p = (await client.presence()).get(keys.presence("arcl", rid))
    return p.status if p else None


async def test_robots_dial_in_by_handshake_line(
    arcl: Any, password: str, connector_block: Any, config_text: Any
) -> None:
    port = free_port()
    block = server_block(
        connector_block,
        port,
        identify={"line": r"^Name: (?P<robot_id>[\w.-]+)$", "timeout": 0.5},
        robots=[{"id": "ld-7", "host": "127.0.0.1"}, {"id": "ld-8", "host": "127.0.0.1"}],
    )
    robots = [
        arcl.ArclRobot(password=password, name=name, speed=8000.0, start=(x, 0.0, 0.0))
        for name, x in (("ld-7", 7000.0), ("ld-8", 8000.0))
    ]
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        dials = [asyncio.create_task(r.dial("127.0.0.1", port, retry=0.1)) for r in robots]
        try:
            for rid, x in (("ld-7", 7.0), ("ld-8", 8.0)):

                async def at_x(rid: str = rid, x: float = x) -> bool:
                    s = (await client.states(keys.state("arcl", rid))).get(keys.state("arcl", rid))
                    return s is not None and s.pose is not None and s.pose.x == pytest.approx(x)

                await wait_until(at_x, message=f"{rid} dialed in and polled")
            r = await client.send("arcl", "ld-8", MoveToGoal(goal="goal_2"))
            assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_2")
            assert robots[0].received.count("goto goal_2") == 0

            # a stranger that never says who it is is dropped, counted
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"hello\r\n")
            async with asyncio.timeout(10):
                result = await reader.read()
            assert result == b""  # closed by the gateway
            writer.close()
            assert gw.stats.connectors["arcl"].rejected["identify"] == 1

            # ld-7 hangs up: offline at once (it is up to the robot to dial again)
            dials[0].cancel()
            await robots[0].close()
            await wait_until(
                lambda: _eq(presence_of(client, "ld-7"), PresenceStatus.OFFLINE), timeout=60, message="ld-7 offline"
            )
            states = await client.states(keys.state("arcl", "ld-7"))
            assert states[keys.state("arcl", "ld-7")].operational_state is OperationalState.OFFLINE
            assert await presence_of(client, "ld-8") is PresenceStatus.ONLINE
        finally:
            for d in dials:
                d.cancel()
            for r in robots:
                await r.close()
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.gather(*dials)


async def test_robot_identified_by_peer_address(
    arcl: Any, password: str, connector_block: Any, config_text: Any
) -> None:
    port = free_port()
    block = server_block(connector_block, port, identify={"peers": {"127.0.0.1": "ld-p"}}, robots=[{"id": "ld-p"}])
    robot = arcl.ArclRobot(password=password, name="whatever", speed=8000.0)
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        # listed robots are offline until they dial in
        await wait_until(lambda: _eq(presence_of(client, "ld-p"), PresenceStatus.OFFLINE), message="offline first")
        async with dialing(robot, "127.0.0.1", port, retry=0.1):
            await wait_until(
                lambda: _eq(presence_of(client, "ld-p"), PresenceStatus.ONLINE), timeout=60, message="ld-p online"
            )
            r = await client.send("arcl", "ld-p", MoveToGoal(goal="goal_1"))
            assert r.status is CommandStatus.SUCCEEDED
            # the robot dials again (a new connection): it replaces the old one, and stays online
            for c in list(robot.clients):
                c.writer.transport.abort()
            await wait_until(lambda: robot.logins >= 2, message="a second login")
            await wait_until(
                lambda: _eq(presence_of(client, "ld-p"), PresenceStatus.ONLINE), timeout=60, message="ld-p online again"
            )
            r = await client.send("arcl", "ld-p", MoveToGoal(goal="goal_3"))
            assert r.status is CommandStatus.SUCCEEDED
            assert gw.stats.robots["arcl/ld-p"].rejected == {}


async def test_connections_that_never_say_who_they_are_cannot_crowd_out_a_robot(
    arcl: Any, password: str, connector_block: Any, config_text: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """80 connections that send nothing, past identify.max_pending (64 by default): the gateway closes the 16
    that waited longest (counted under identify), keeps the 64 newest, and a robot that dials in next gets
    its session. Before, every such connection stayed open for the whole identify.timeout (a file
    descriptor each: a storm of them used the gateway's up, and no robot could dial in)."""
    port = free_port()
    block = server_block(
        connector_block,
        port,
        identify={"line": r"^Name: (?P<robot_id>[\w.-]+)$", "timeout": 120},
        robots=[{"id": "ld-9", "host": "127.0.0.1"}],
    )
    robot = arcl.ArclRobot(password=password, name="ld-9", speed=8000.0)
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        connector = gw.connectors[0]
        assert isinstance(connector, TcpConnector)
        await wait_until(lambda: connector.port, message="listening")
        idle = []
        for _ in range(80):
            idle.append(await asyncio.open_connection("127.0.0.1", port))
            await asyncio.sleep(0)  # taken in, in this order
        closed = [asyncio.ensure_future(reader.read()) for reader, _ in idle]
        try:
            await wait_until(lambda: sum(c.done() for c in closed) >= 16, timeout=30, message="16 closed")
            assert all(c.result() == b"" for c in closed if c.done())
            await wait_until(
                lambda: gw.stats.connectors["arcl"].rejected["identify"] == 16, message="16 counted under identify"
            )
            async with dialing(robot, "127.0.0.1", port, retry=0.1):
                await wait_until(
                    lambda: _eq(presence_of(client, "ld-9"), PresenceStatus.ONLINE), timeout=30, message="ld-9 online"
                )
            assert sum(c.done() for c in closed) == 17  # the robot's connection took the place of one more
            assert not any(c.done() for c in closed[17:])  # the newest still wait
            # each closed one is a counted, rate-limited line; not a traceback per connection from asyncio
            # (a cancelled connection handler: "Exception in callback StreamReaderProtocol...")
            assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text[-2000:]
        finally:
            for c in closed:
                c.cancel()
            for _, writer in idle:
                writer.close()


LINE: dict[str, Any] = {"line": r"^Name: (?P<robot_id>[\w.-]+)$", "timeout": 5}


async def claim(port: int, robot_id: str, source: str) -> bytes:
    """Dial in from the local address ``source``, say ``Name: <robot_id>`` and prompt for the password as the
    robot would: everything the gateway sends until it closes the connection."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port, local_addr=(source, 0))
    try:
        writer.write(f"Name: {robot_id}\r\nEnter password:".encode())
        async with asyncio.timeout(30):
            return await reader.read()
    finally:
        writer.close()


@pytest.mark.parametrize(
    "config",
    [
        {"robots": [{"id": "ld-7", "host": "127.0.0.0/8"}]},  # ld-7 may dial in from any of these addresses
        {"identify": {**LINE, "insecure": True}},  # any id, from anywhere
    ],
    ids=["robot-network", "insecure"],
)
async def test_a_claim_of_a_connected_robot_from_another_address_is_refused_and_gets_no_secret(
    arcl: Any,
    password: str,
    connector_block: Any,
    config_text: Any,
    config: dict[str, Any],
    caplog: pytest.LogCaptureFixture,
) -> None:
    """ld-7 is connected from 127.0.0.1; a peer at 127.0.0.2 says 'Name: ld-7'. It is closed before any login
    step (it is sent nothing, the password least of all), counted under takeover and logged; ld-7 keeps its
    one connection and its commands. Before, that line alone closed ld-7's connection and the login script
    sent ld-7's password to the new peer."""
    port = free_port()
    block = server_block(connector_block, port, **{"identify": LINE, **config})
    robot = arcl.ArclRobot(password=password, name="ld-7", speed=8000.0)
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        async with dialing(robot, "127.0.0.1", port, retry=0.1, source="127.0.0.1"):
            await wait_until(lambda: _eq(presence_of(client, "ld-7"), PresenceStatus.ONLINE), message="ld-7 online")
            assert await claim(port, "ld-7", "127.0.0.2") == b""
            rejected = gw.stats.connectors["arcl"].rejected
            assert rejected["takeover"] == 1 and "identify" not in rejected
            assert robot.connections == 1 and len(robot.clients) == 1
            r = await client.send("arcl", "ld-7", MoveToGoal(goal="goal_1"))
            assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "Arrived at goal_1")
            assert robot.connections == 1 and await presence_of(client, "ld-7") is PresenceStatus.ONLINE
            why = gw.stats.connectors["arcl"].last_error or ""
            assert "takeover" in why and "127.0.0.2" in why and "ld-7" in why and "127.0.0.1" in why, why
            assert [r for r in caplog.records if getattr(r, "category", None) == "takeover"]


@pytest.mark.parametrize(
    "config",
    [
        {"robots": [{"id": "ld-7", "host": "127.0.0.1"}]},
        {"robots": [{"id": "ld-7"}], "identify": LINE | {"peers": {"127.0.0.1": "ld-7"}}},
    ],
    ids=["robots-host", "peers"],
)
async def test_a_line_claim_from_outside_the_robots_address_is_refused_before_any_secret(
    arcl: Any, password: str, connector_block: Any, config_text: Any, config: dict[str, Any]
) -> None:
    """ld-7 dials in from 127.0.0.1 (its robots[].host, or its identify.peers entry). A peer at 127.0.0.2
    that says 'Name: ld-7' while ld-7 is away is closed before the login (counted under identify, the
    password never sent), and ld-7 still gets in from its address. Before, any address could claim ld-7
    and was sent its password."""
    port = free_port()
    block = server_block(connector_block, port, **{"identify": LINE, **config})
    robot = arcl.ArclRobot(password=password, name="ld-7", speed=8000.0)
    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        connector = gw.connectors[0]
        assert isinstance(connector, TcpConnector)
        await wait_until(lambda: connector.port, message="listening")
        assert await claim(port, "ld-7", "127.0.0.2") == b""
        assert gw.stats.connectors["arcl"].rejected["identify"] == 1
        assert await presence_of(client, "ld-7") is PresenceStatus.OFFLINE
        async with dialing(robot, "127.0.0.1", port, retry=0.1, source="127.0.0.1"):
            await wait_until(lambda: _eq(presence_of(client, "ld-7"), PresenceStatus.ONLINE), message="ld-7 online")
            r = await client.send("arcl", "ld-7", MoveToGoal(goal="goal_2"))
            assert r.status is CommandStatus.SUCCEEDED
            assert gw.stats.connectors["arcl"].rejected == {"identify": 1}


async def test_a_robot_back_from_a_network_failure_gets_in_from_its_address_or_once_its_old_session_ended(
    arcl: Any, password: str, connector_block: Any, config_text: Any
) -> None:
    """ld-7 restarts while its old connection still looks alive to the gateway (half-open): dialing again from
    the same address replaces it at once. Later it comes back from another address of its network: refused
    while its session is live, let in once that session has ended."""
    port = free_port()
    block = server_block(connector_block, port, identify=LINE, robots=[{"id": "ld-7", "host": "127.0.0.0/8"}])
    before, after, moved = (
        arcl.ArclRobot(password=password, name="ld-7", speed=8000.0, start=(x, 0.0, 0.0))
        for x in (1000.0, 2000.0, 3000.0)
    )
    dials: list[asyncio.Task[None]] = []

    def dial(robot: Any, source: str) -> None:
        # no redial: the old robot's connection closed by the gateway stays closed
        dials.append(asyncio.create_task(robot.dial("127.0.0.1", port, retry=3600, source=source)))

    async with running_gateway(config_text(block)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def at_x(x: float) -> bool:
            s = (await client.states(keys.state("arcl", "ld-7"))).get(keys.state("arcl", "ld-7"))
            return s is not None and s.pose is not None and s.pose.x == pytest.approx(x)

        connector = gw.connectors[0]
        assert isinstance(connector, TcpConnector)
        await wait_until(lambda: connector.port, message="listening")  # dialed once each: no redial
        try:
            dial(before, "127.0.0.1")
            await wait_until(lambda: at_x(1.0), message="ld-7 in, polled")
            dial(after, "127.0.0.1")  # the old connection is still open
            await wait_until(lambda: at_x(2.0), message="ld-7 back in from its address")
            await wait_until(lambda: not before.clients, message="the old connection closed")
            r = await client.send("arcl", "ld-7", MoveToGoal(goal="goal_1"))
            assert r.status is CommandStatus.SUCCEEDED
            assert "goto goal_1" in after.received and "goto goal_1" not in before.received

            dial(moved, "127.0.0.2")  # while the session from 127.0.0.1 is live
            await wait_until(
                lambda: gw.stats.connectors["arcl"].rejected["takeover"] == 1,
                timeout=20,
                message="refused, counted as a takeover",
            )
            assert moved.logins == 0
            await after.close()  # the session from 127.0.0.1 ends ...
            await wait_until(lambda: _eq(presence_of(client, "ld-7"), PresenceStatus.OFFLINE), message="offline")
            dials[-1].cancel()
            dial(moved, "127.0.0.2")  # ... and then the robot gets in from its new address
            await wait_until(lambda: at_x(3.0), message="ld-7 in from 127.0.0.2")
            assert moved.logins == 1 and await presence_of(client, "ld-7") is PresenceStatus.ONLINE
        finally:
            for d in dials:
                d.cancel()
            for r in (before, after, moved):
                await r.close()
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.gather(*dials)


async def _eq(value: Any, wanted: Any) -> bool:
    return await value is wanted


async def test_a_robot_dialing_in_hundreds_of_times_a_second_is_counted_and_logged_once_per_interval(
    arcl: Any, password: str, connector_block: Any, config_text: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """300 connections from ld-p's address, each left open: each replaces the one before (counted as a
    reconnect of ld-p), the replacement is logged once per log interval, not 299 times, and the robot
    that dials in after the flood gets its session."""
    caplog.set_level(logging.INFO, logger="fleetmesh.connector.arcl")
    port = free_port()
    block = server_block(connector_block, port, identify={"peers": {"127.0.0.1": "ld-p"}}, robots=[{"id": "ld-p"}])
    robot = arcl.ArclRobot(password=password, name="whatever", speed=8000.0)
    text = config_text(block).replace("log_interval: 0.5", "log_interval: 600")
    assert "log_interval: 600" in text
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        connector = gw.contexts["arcl"].connector
        assert isinstance(connector, TcpConnector)
        await wait_until(lambda: connector.port, message="listening")
        flood = [await asyncio.open_connection("127.0.0.1", port) for _ in range(300)]
        counters = gw.stats.robots["arcl/ld-p"]
        await wait_until(lambda: counters.reconnects >= 299, message=lambda: f"{counters.reconnects} reconnects")
        logged = [r for r in caplog.records if "dialed in again" in r.getMessage()]
        assert len(logged) == 1, len(logged)  # the first; the others within the interval are suppressed
        for _, writer in flood:
            writer.close()
        async with dialing(robot, "127.0.0.1", port, retry=0.1):
            await wait_until(
                lambda: _eq(presence_of(client, "ld-p"), PresenceStatus.ONLINE), timeout=60, message="ld-p online"
            )
            r = await client.send("arcl", "ld-p", MoveToGoal(goal="goal_1"))
            assert r.status is CommandStatus.SUCCEEDED
