"""Presence: from rmw_zenoh liveliness (a robot whose node vanishes is offline at once) or from message age
(the bridge). The vanishing robots run in their own process with their own Zenoh sessions."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

from fleetmesh.connectors.ros2 import link
from fleetmesh.connectors.ros2.connector import Ros2Connector
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.contracts.connector import RobotHandle
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, MoveTo, OperationalState, Pose, Presence

from .conftest import ROBOT_SCRIPT

pytestmark = pytest.mark.timeout(120)


async def test_killed_robot_goes_offline_at_once_and_others_stay(
    robot_process: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    doomed = robot_process("--namespace", "robot1")
    robot_process("--namespace", "robot2")
    yaml = gateway_yaml(
        "      - {id: robot1, namespace: /robot1}\n      - {id: robot2, namespace: /robot2}",
        "    profile: nav2\n    stale_after: 60",
    )
    seen: list[Presence] = []
    async with running_gateway(yaml) as gw, consumer_bus(gw) as bus:
        bus.subscribe(keys.presence("amr", "robot1"), lambda m: seen.append(m.model(Presence)))
        client = FleetClient(bus)
        await wait_until(
            lambda: (
                gw.stats.robot("nav2", "amr", "robot1").normalized
                and gw.stats.robot("nav2", "amr", "robot2").normalized
            ),
            timeout=60,
        )
        handle = gw.contexts["nav2"].robots[("amr", "robot1")]
        assert handle.online
        doomed.kill()
        await wait_until(lambda: not handle.online, message="robot1 offline")
        off = await wait_until(lambda: [p for p in seen if p.status.value == "offline"])
        assert "gone from /robot1" in off[-1].reason  # its node's token went: not the 60 s message age
        st = {s.robot_id: s for s in (await client.states()).values()}
        assert st["robot1"].operational_state is OperationalState.OFFLINE
        assert st["robot2"].operational_state is not OperationalState.OFFLINE
        reply = await client.send("amr", "robot1", MoveTo(pose=Pose(x=1.0, y=0.0)))
        assert reply.status is CommandStatus.UNREACHABLE


async def test_robot_back_after_its_nodes_return(robots: Callable[..., Any], gateway_yaml: Callable[..., str]) -> None:
    first = robots("robot1")
    yaml = gateway_yaml("      - {id: robot1, namespace: /robot1, presence_nodes: [bt_navigator]}", "    profile: nav2")
    async with running_gateway(yaml) as gw:
        ctx = next(iter(gw.contexts.values()))
        await wait_until(lambda: any(h.online for h in ctx.robots.values()))
        handle = next(iter(ctx.robots.values()))
        first.close()  # a clean shutdown: the tokens are withdrawn
        await wait_until(lambda: not handle.online, message="offline on shutdown")
        robots("robot1")
        await wait_until(lambda: handle.online, message="online again")


async def test_bridge_robot_goes_offline_when_messages_stop(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    robot = robots("robot1", transport="bridge")
    yaml = gateway_yaml(
        "      - {id: robot1, namespace: /robot1, transport: bridge, stale_after: 1.0}", "    profile: nav2"
    )
    async with running_gateway(yaml) as gw:
        ctx = next(iter(gw.contexts.values()))
        await wait_until(lambda: any(h.online for h in ctx.robots.values()))
        handle = next(iter(ctx.robots.values()))
        robot.close()
        await wait_until(lambda: not handle.online, message="offline after stale_after")
        assert gw.stats.robot("nav2", "amr", "robot1").normalized > 0


async def test_a_token_that_is_not_rmw_zenohs_is_a_counted_rejection(
    robots: Callable[..., Any], router: str, ros2: Any, gateway_yaml: Callable[..., str]
) -> None:
    import zenoh

    robots("robot1")
    other = zenoh.open(ros2.zenoh_conf([], [router], "client"))
    token = other.liveliness().declare_token("@ros2_lv/0/not/an/rmw/token")
    try:
        yaml = gateway_yaml("      - {id: robot1, namespace: /robot1}", "    profile: nav2")
        async with running_gateway(yaml) as gw:
            await wait_until(
                lambda: gw.stats.connector("nav2").rejected.get("liveliness"),
                timeout=60,
                message="the odd token counted",
            )
            ctx = gw.contexts["nav2"]
            await wait_until(lambda: ctx.robots[("amr", "robot1")].online)  # the rest still works
    finally:
        token.undeclare()
        other.close()


async def test_robots_router_restart(robots: Callable[..., Any], ros2: Any) -> None:
    """The robots' router goes away: every robot offline at once; it comes back: so do they (both Zenoh
    clients reconnect by themselves)."""
    import zenoh

    from fleetmesh.gateway.testing import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(ros2.zenoh_conf([endpoint], [], "router"))
    robot = ros2.Robot("robot1", connect=[endpoint])
    yaml = f"""
gateway: {{id: gw-ros2}}
connectors:
  - type: ros2
    name: nav2
    fleet: amr
    profile: nav2
    zenoh: {{mode: client, connect: [{endpoint}], listen: []}}
    robots:
      - {{id: robot1, namespace: /robot1}}
"""
    try:
        async with running_gateway(yaml) as gw:
            ctx = gw.contexts["nav2"]
            await wait_until(
                lambda: ctx.robots.get(("amr", "robot1")) and ctx.robots[("amr", "robot1")].online, timeout=60
            )
            handle = ctx.robots[("amr", "robot1")]
            router.close()
            await wait_until(lambda: not handle.online, message="offline with the router gone")
            router = zenoh.open(ros2.zenoh_conf([endpoint], [], "router"))
            await wait_until(lambda: handle.online, timeout=60, message="online with the router back")
    finally:
        robot.close()
        router.close()


FLOOD = """
import sys, time
sys.path.insert(0, sys.argv[1])
import ros2_robot as R
robot = R.Robot("robot2", connect=[sys.argv[2]], rate=1.0)
pub, gid = robot.publishers["odom"]
payload = robot.types.encode(robot.odometry(), "nav_msgs/msg/Odometry")
print("ready", flush=True)
end, n = time.monotonic() + float(sys.argv[3]), 0
while time.monotonic() < end:
    for _ in range(1000):
        n += 1
        pub.put(payload, attachment=R.attachment(n, gid))
print("sent", n, flush=True)
robot.close()
"""


async def test_a_flooding_robot_neither_stops_the_others_nor_queues_without_end(
    robots: Callable[..., Any], router: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """robot2 puts odometry as fast as a process can, straight to the connector's session, for 15 s: robot1's
    states go on meanwhile, and what the gateway cannot take is dropped and counted (overflow). Before,
    one drain handed over every sample queued for a subscription, new ones included, without a break:
    the event loop stayed in it until the flood and its backlog (hundreds of thousands) were through."""
    # a short queue: whether a flood outruns 10,000 waiting samples depends on how busy the machine is
    monkeypatch.setattr(link, "_QUEUE", 200)
    robots("robot1")
    port = free_port()
    yaml = f"""
gateway: {{id: gw-ros2}}
connectors:
  - type: ros2
    name: nav2
    fleet: amr
    zenoh: {{mode: peer, connect: [{router}], listen: [tcp/127.0.0.1:{port}]}}
    robots:
      - {{id: robot1, namespace: /robot1, profile: nav2}}
      - {{id: robot2, namespace: /robot2, profile: nav2}}
"""
    async with running_gateway(yaml) as gw:
        r1, r2 = (gw.stats.robot("nav2", "amr", r) for r in ("robot1", "robot2"))
        await wait_until(lambda: r1.normalized, timeout=60, message="robot1's first state")
        flood = subprocess.Popen(
            [sys.executable, "-c", FLOOD, str(ROBOT_SCRIPT.parent), f"tcp/127.0.0.1:{port}", "15"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert flood.stdout is not None and flood.stdout.readline().startswith("ready")
            await wait_until(lambda: r2.received > 1000, timeout=60, message="the flood arriving")
            before = r1.received
            await wait_until(
                lambda: r1.received >= before + 10 and flood.poll() is None,
                timeout=60,
                message="robot1's states handled while robot2 floods",
            )
            await wait_until(lambda: r2.rejected["overflow"] > 0, timeout=60, message="robot2's surplus counted")
        finally:
            flood.kill()
            flood.wait(10)


@contextlib.asynccontextmanager
async def robot1_followed(
    ros2: Any, router: str, gateway_yaml: Callable[..., str]
) -> AsyncIterator[tuple[Gateway, RobotHandle, Any]]:
    """A gateway following robot1 (Nav2), once robot1 is online, and another raw Zenoh session on the router."""
    import zenoh

    other = zenoh.open(ros2.zenoh_conf([], [router], "client"))
    try:
        yaml = gateway_yaml("      - {id: robot1, namespace: /robot1}", "    profile: nav2")
        async with running_gateway(yaml) as gw:
            ctx = gw.contexts["nav2"]
            await wait_until(
                lambda: ("amr", "robot1") in ctx.robots and ctx.robots[("amr", "robot1")].online,
                message="robot1 online",
            )
            yield gw, ctx.robots[("amr", "robot1")], other
    finally:
        other.close()


async def test_tokens_coming_and_going_leave_nothing_behind(
    robots: Callable[..., Any], router: str, ros2: Any, gateway_yaml: Callable[..., str]
) -> None:
    """A session declaring and withdrawing tokens of ever new namespaces and topics: the graph kept an
    empty entry for each namespace and endpoint it ever saw (memory growing with every token that
    ever came). Now only what is alive is kept."""
    robots("robot1")
    hash_ = "RIHS01_" + "ab" * 32
    async with robot1_followed(ros2, router, gateway_yaml) as (gw, handle, other):
        connector = gw.connectors[0]
        assert isinstance(connector, Ros2Connector) and connector.graph is not None
        graph = connector.graph
        nodes, endpoints = len(graph.nodes), len(graph.hashes)
        zid = str(other.info.zid())
        for i in range(300):
            ns = f"%ghost{i}"
            for key in (
                f"@ros2_lv/0/{zid}/{i}/{i}/NN/%/{ns}/node",
                f"@ros2_lv/0/{zid}/{i}/9{i}/MP/%/{ns}/node/{ns}%t/std_msgs::msg::dds_::String_/{hash_}/::,10:,:,:,,",
            ):
                other.liveliness().declare_token(key).undeclare()
        marker = other.liveliness().declare_token(f"@ros2_lv/0/{zid}/m/m/NN/%/%marker/node")
        await wait_until(lambda: "/marker" in graph.nodes, message="the marker token seen")
        marker.undeclare()
        await wait_until(lambda: not graph.nodes.get("/marker"), message="the marker token gone")
        assert (len(graph.nodes), len(graph.hashes)) == (nodes, endpoints)
        assert handle.online


async def test_a_flood_of_tokens_loses_no_robots_departure(
    robots: Callable[..., Any],
    router: str,
    ros2: Any,
    gateway_yaml: Callable[..., str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Token events went through the samples' bounded queue: those past it (a session declaring tokens faster
    than the loop took them) were dropped without a word, a robot's departure among them: it stayed online
    for good. Now no token event is dropped (those waiting are folded per token), so the robot goes
    offline and every other token is in the graph."""
    import time

    monkeypatch.setattr(link, "_QUEUE", 200)  # the samples' queue: the token events no longer depend on it
    robot = robots("robot1")
    async with robot1_followed(ros2, router, gateway_yaml) as (gw, handle, other):
        zid = str(other.info.zid())
        # the loop is held (as by a burst of other work) while the tokens come, then robot1 leaves
        tokens = [other.liveliness().declare_token(f"@ros2_lv/0/{zid}/{i}/{i}/NN/%/%ghost{i}/node") for i in range(600)]
        robot.close()
        time.sleep(1.0)
        await wait_until(lambda: not handle.online, timeout=30, message="robot1 offline after the flood")
        connector = gw.connectors[0]
        assert isinstance(connector, Ros2Connector) and connector.graph is not None
        graph = connector.graph
        await wait_until(
            lambda: len(graph.nodes) == 600, message=lambda: f"the ghosts' nodes ({len(graph.nodes)} namespaces)"
        )
        for t in tokens:
            t.undeclare()
        await wait_until(lambda: not graph.nodes, message="the ghosts gone")
