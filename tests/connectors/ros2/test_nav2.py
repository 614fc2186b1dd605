"""Nav2 robots end to end: stand-in robots on a real Zenoh router, the connector in a real gateway,
a consumer on the bus. rmw_zenoh and the bridge, several namespaced robots."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Callable, Iterator
from typing import Any, NamedTuple

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import (
    Cancel,
    CommandStatus,
    Custom,
    MoveTo,
    OccupancyGrid,
    OperationalState,
    Pose,
    Teleop,
)
from fleetmesh.schemas import Telemetry as TelemetryMsg

pytestmark = pytest.mark.timeout(120)

TRIGGER = '"std_srvs/srv/Trigger": "---\\nbool success\\nstring message\\n"'
NAV2 = f"""
    profile: nav2
    messages: {{{TRIGGER}}}
    commands:
      dock: {{service: dock, type: std_srvs/srv/Trigger, success: success, message: message}}
      halt: {{topic: cmd_vel, type: geometry_msgs/msg/Twist, request: {{angular: {{z: "${{spin|float}}"}}}}}}
      turn: {{topic: cmd_vel, type: geometry_msgs/msg/Twist, request: {{angular: {{z: "${{spin}}"}}}}}}
      goto:
        action: navigate_to_pose
        type: nav2_msgs/action/NavigateToPose
        request: {{pose: {{header: {{frame_id: map}}, pose: {{position: {{x: "${{x|float}}"}}}}}}}}
      nowhere: {{service: no_such_service, type: std_srvs/srv/Trigger}}
"""


@contextlib.contextmanager
def trigger_server(ros2: Any, router: str, service: str, answer: Callable[[Any], None]) -> Iterator[None]:
    """A std_srvs/srv/Trigger server of robot1's (a raw Zenoh session on the router): ``answer(query)``
    replies to each call."""
    import zenoh

    server = zenoh.open(ros2.zenoh_conf([], [router], "client"))

    def on_query(query: zenoh.Query) -> None:
        answer(query)
        query.drop()

    queryable = server.declare_queryable(f"0/robot1/{service}/std_srvs::srv::dds_::Trigger_/*", on_query, complete=True)
    try:
        yield
    finally:
        queryable.undeclare()
        server.close()


def robots_yaml(*entries: str) -> str:
    return "\n".join(f"      - {e}" for e in entries)


class Served(NamedTuple):
    gw: Gateway
    bus: Bus
    client: FleetClient


@contextlib.asynccontextmanager
async def serving(yaml: str) -> AsyncIterator[Served]:
    """A gateway from ``yaml`` and a consumer on its bus, once robot1's first state is through."""
    async with running_gateway(yaml) as gw, consumer_bus(gw) as bus:
        await wait_until(
            lambda: gw.stats.robot("nav2", "amr", "robot1").normalized, timeout=60, message="robot1's first state"
        )
        yield Served(gw, bus, FleetClient(bus))


async def states(client: FleetClient) -> dict[str, Any]:
    return {s.robot_id: s for s in (await client.states()).values()}


async def test_several_namespaced_robots_on_both_transports(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    r1 = robots("robot1", x=1.0)
    r2 = robots("robot2", x=2.0)
    r3 = robots("robot3", transport="bridge", x=3.0, bridge_prefix="site-a")
    r3.battery = 0.1  # low: its diagnostics say WARN
    yaml = gateway_yaml(
        robots_yaml(
            "{id: robot1, namespace: /robot1}",
            "{id: robot2, namespace: robot2}",
            "{id: robot3, namespace: /robot3, transport: bridge, bridge_prefix: site-a}",
        ),
        NAV2,
    )
    async with running_gateway(yaml) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def all_three() -> dict[str, Any] | None:
            s = await states(client)
            return (
                s
                if {"robot1", "robot2", "robot3"} <= set(s)
                and all(st.battery is not None and st.errors for st in s.values())
                else None
            )

        s = await wait_until(all_three, message="three robots with pose, battery and diagnostics")
        for rid, robot in (("robot1", r1), ("robot2", r2), ("robot3", r3)):
            st = s[rid]
            assert st.pose.x == pytest.approx(robot.x) and st.pose.frame_id == "map"  # from amcl_pose
            assert st.velocity is not None and st.velocity.linear == 0.0
            assert st.battery.percent == pytest.approx(robot.battery * 100, abs=0.5)
            assert st.battery.voltage == pytest.approx(24.1) and st.battery.charging is False
            assert st.operational_state is OperationalState.IDLE
        assert [(e.code, e.severity.value, e.message) for e in s["robot3"].errors] == [("battery", "warning", "low")]
        assert s["robot1"].errors[0].severity.value == "info"
        pres = {p.robot_id: p for p in (await client.presence()).values()}
        # online by its node's liveliness token or by its first message, whichever came first (a race
        # under load: the reason is then "connected"); liveliness itself is test_presence.py's
        assert pres["robot1"].status.value == "online" and pres["robot1"].protocol == "ros2"
        assert pres["robot3"].status.value == "online" and pres["robot3"].protocol == "ros2"
        counters = gw.stats.robot("nav2", "amr", "robot1")
        assert counters.normalized > 0 and not counters.rejected


async def test_map_is_queried_on_start_and_patched_by_updates(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    robot = robots("robot1", map_size=40)  # publishes its map before the gateway exists
    await asyncio.sleep(0.5)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    maps: list[OccupancyGrid] = []
    async with running_gateway(yaml) as gw, consumer_bus(gw) as bus:
        # with history: the connector may have the map on the bus before this subscriber exists
        bus.subscribe_advanced(keys.map_("amr", "robot1"), lambda m: maps.append(m.model(OccupancyGrid)))
        await wait_until(lambda: maps, message="the transient local map")
        grid = maps[-1]
        assert (grid.width, grid.height, grid.resolution) == (40, 20, pytest.approx(0.05))
        assert grid.map_id == "amr-robot1" and grid.origin.x == pytest.approx(-1.0)
        assert grid.cells() == robot.map_cells().tobytes()
        cells = bytearray(robot.map_cells().tobytes())
        for row in (3, 4):
            cells[row * 40 + 5 : row * 40 + 9] = bytes([77]) * 4
        # the same patch again while waiting (idempotent): a first one may beat the subscription's routing
        await wait_until(
            lambda: robot.publish_map_update(5, 3, 4, 2, 77) or maps[-1].cells() == bytes(cells),
            timeout=60,
            interval=0.2,
            message="the patched map",
        )
        # past the right edge: rejected, the map stays
        await wait_until(
            lambda: (
                robot.publish_map_update(38, 0, 4, 1, 0) or gw.stats.robot("nav2", "amr", "robot1").rejected.get("map")
            ),
            timeout=60,
            interval=0.2,
            message="the out-of-bounds update rejected",
        )
        assert maps[-1].cells() == bytes(cells)


@pytest.mark.parametrize("transport", ["rmw_zenoh", "bridge"])
async def test_move_to_accepted_fed_back_and_finished(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str], transport: str
) -> None:
    robot = robots("robot1", transport=transport, speed=2.0)
    yaml = gateway_yaml(robots_yaml(f"{{id: robot1, namespace: /robot1, transport: {transport}}}"), NAV2)
    feedback: list[TelemetryMsg] = []
    async with serving(yaml) as s:
        s.bus.subscribe(keys.telemetry("amr", "robot1", "navigation"), lambda m: feedback.append(m.model(TelemetryMsg)))
        moving: list[Any] = []

        def on_state(m: Message) -> None:
            from fleetmesh.schemas import RobotState

            st = m.model(RobotState)
            if st.operational_state is OperationalState.MOVING:
                moving.append(st)

        s.bus.subscribe(keys.state("amr", "robot1"), on_state)
        result = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=3.0, y=1.0, theta=0.5)), command_id="goal-1")
        assert result.status is CommandStatus.SUCCEEDED, result.message
        assert (robot.x, robot.y, robot.theta) == (pytest.approx(3.0), pytest.approx(1.0), pytest.approx(0.5))
        goal = robot.goals_received[-1]
        assert goal["pose"]["header"]["frame_id"] == "map"
        assert math.atan2(
            goal["pose"]["pose"]["orientation"]["z"], goal["pose"]["pose"]["orientation"]["w"]
        ) * 2 == pytest.approx(0.5)
        assert feedback, "feedback published as progress"
        distances = [
            float(next(r.value for r in t.readings if r.name == "distance_remaining") or 0.0) for t in feedback
        ]
        assert distances[0] > distances[-1] > 0
        assert moving and moving[0].task_id == "goal-1"
        now = await states(s.client)
        assert now["robot1"].operational_state is OperationalState.IDLE and now["robot1"].task_id is None


async def test_cancel_rejected_and_aborted_goals(robots: Callable[..., Any], gateway_yaml: Callable[..., str]) -> None:
    robot = robots("robot1", speed=0.5)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    async with serving(yaml) as s:
        move = asyncio.ensure_future(s.client.send("amr", "robot1", MoveTo(pose=Pose(x=20.0, y=0.0))))
        await wait_until(lambda: robot.goal is not None, message="the goal running")
        canceled = await s.client.send("amr", "robot1", Cancel())
        assert canceled.status is CommandStatus.SUCCEEDED and "1 goal" in canceled.message
        result = await move
        assert result.status is CommandStatus.FAILED and "canceled" in result.message
        assert robot.goal is None and robot.x < 20.0

        rejected = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=1.0, y=0.0, frame_id="odom")))
        assert rejected.status is CommandStatus.REJECTED and "rejected" in rejected.message
        aborted = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=500.0, y=0.0)))
        assert aborted.status is CommandStatus.FAILED and "aborted" in aborted.message and "9999" in aborted.message


async def test_teleop_drives_cmd_vel_then_zero(robots: Callable[..., Any], gateway_yaml: Callable[..., str]) -> None:
    robot = robots("robot1")
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    async with serving(yaml) as s:
        result = await s.client.send("amr", "robot1", Teleop(linear=0.4, angular=0.2, duration=0.6))
        assert result.status is CommandStatus.SUCCEEDED, result.message
        await wait_until(lambda: robot.received_cmd_vel and robot.received_cmd_vel[-1] == (0.0, 0.0))
        driving = [c for c in robot.received_cmd_vel if c != (0.0, 0.0)]
        assert len(driving) >= 4 and all(c == (pytest.approx(0.4), pytest.approx(0.2)) for c in driving)
        assert robot.x > 0.05  # it moved


@pytest.mark.parametrize("transport", ["rmw_zenoh", "bridge"])
async def test_custom_service_command(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str], transport: str
) -> None:
    robot = robots("robot1", speed=0.2, transport=transport)
    yaml = gateway_yaml(robots_yaml(f"{{id: robot1, namespace: /robot1, transport: {transport}}}"), NAV2)
    async with serving(yaml) as s:
        ok = await s.client.send("amr", "robot1", Custom(name="dock"))
        assert ok.status is CommandStatus.SUCCEEDED and ok.message == "docking"
        move = asyncio.ensure_future(s.client.send("amr", "robot1", MoveTo(pose=Pose(x=5.0, y=0.0))))
        await wait_until(lambda: robot.goal is not None)
        busy = await s.client.send("amr", "robot1", Custom(name="dock"))
        assert busy.status is CommandStatus.FAILED and busy.message == "busy navigating"
        unknown = await s.client.send("amr", "robot1", Custom(name="fly"))
        assert unknown.status is CommandStatus.REJECTED and "dock" in unknown.message
        await s.client.send("amr", "robot1", Cancel())
        assert (await move).status is CommandStatus.FAILED
        nothing = await s.client.send("amr", "robot1", Custom(name="nowhere"))
        assert nothing.status is CommandStatus.FAILED and "no server answers" in nothing.message


async def test_custom_topic_and_action_commands(robots: Callable[..., Any], gateway_yaml: Callable[..., str]) -> None:
    robot = robots("robot1", speed=3.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    async with serving(yaml) as s:
        sent = await s.client.send("amr", "robot1", Custom(name="halt", params={"spin": 0.25}))
        assert sent.status is CommandStatus.ACCEPTED and "/robot1/cmd_vel" in sent.message
        await wait_until(lambda: (0.0, 0.25) in robot.received_cmd_vel)
        done = await s.client.send("amr", "robot1", Custom(name="goto", params={"x": 2}))
        assert done.status is CommandStatus.SUCCEEDED, done.message
        assert robot.x == pytest.approx(2.0)


async def test_a_text_param_that_reads_as_nan_or_infinity_is_never_published(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    """A template field passed a free-form param as it is (``${spin}``, no filter): the text "nan" or "inf" was
    turned into a float64 by the encoder and published, a Twist spinning at NaN or infinity rad/s. Now the
    command is rejected (the schema refuses such a text in params) and nothing is published; a finite text still
    is."""
    robot = robots("robot1", speed=3.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    async with serving(yaml) as s:
        for text in ("nan", "inf", "-Infinity", "1e999"):
            unchecked = Custom.model_construct(name="turn", params={"spin": text})  # the schema refuses it
            r = await s.client.send("amr", "robot1", unchecked)
            assert r.status is CommandStatus.REJECTED, (text, r)
            assert "spin: the text" in r.message and "not a finite number" in r.message, (text, r.message)
        sent = await s.client.send("amr", "robot1", Custom(name="turn", params={"spin": "0.5"}))
        assert sent.status is CommandStatus.ACCEPTED, sent.message
        await wait_until(lambda: (0.0, 0.5) in robot.received_cmd_vel)
        assert all(math.isfinite(v) for twist in robot.received_cmd_vel for v in twist)


async def test_humble_robots_use_keys_without_type_hash(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    robot = robots("robot1", distro="humble", speed=3.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + "    distro: humble\n")
    async with serving(yaml) as s:
        assert robot.key("odom", "nav_msgs/msg/Odometry").endswith("/TypeHashNotSupported")
        result = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=1.0, y=1.0)))
        assert result.status is CommandStatus.SUCCEEDED, result.message


async def test_the_hash_a_robot_advertises_wins(
    robots: Callable[..., Any], ros2: Any, gateway_yaml: Callable[..., str]
) -> None:
    """A robot built from another NavigateToPose revision (same wire layout, other field name, so another
    RIHS01 hash) is still reached: the connector takes the hash from the robot's liveliness tokens."""
    from fleetmesh.connectors.ros2.types import TypeRegistry

    other = TypeRegistry(
        "jazzy",
        {
            **ros2.INTERFACES,
            "nav2_msgs/action/NavigateToPose": (
                "geometry_msgs/PoseStamped pose\nstring behavior_tree\n---\nuint16 error_code\nstring error_message\n---\n"
                "geometry_msgs/PoseStamped current_pose\nbuiltin_interfaces/Duration navigation_time\n"
                "builtin_interfaces/Duration estimated_time_remaining\nint16 number_of_recoveries\n"
                "float32 distance_remaining\n"
            ),
        },
    )
    mine = TypeRegistry("jazzy")
    get_result = "nav2_msgs/action/NavigateToPose_GetResult"  # its result is in the description
    assert other.type_hash(get_result) != mine.type_hash(get_result)
    robot = robots("robot1", types=other, speed=3.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    async with serving(yaml) as s:
        result = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=1.0, y=0.5)))
        assert result.status is CommandStatus.SUCCEEDED, result.message
        assert robot.x == pytest.approx(1.0)


async def test_any_topic_to_telemetry(robots: Callable[..., Any], gateway_yaml: Callable[..., str]) -> None:
    robots("robot1")
    topics = (
        "[{topic: battery_state, type: sensor_msgs/msg/BatteryState, telemetry: {power: "
        "{voltage: {path: voltage, symbol: V}, charge: {path: percentage, unit: fraction}, "
        "first_cell: {path: 'cell_voltage[0]', optional: true}}}}]"
    )
    yaml = gateway_yaml(robots_yaml(f"{{id: robot1, namespace: /robot1, topics: {topics}}}"))
    got: list[TelemetryMsg] = []
    async with running_gateway(yaml) as gw, consumer_bus(gw) as bus:
        bus.subscribe(keys.telemetry("amr", "robot1", "power"), lambda m: got.append(m.model(TelemetryMsg)))
        await wait_until(lambda: got, message="the power telemetry")
        readings = {r.name: (r.value, r.unit) for r in got[-1].readings}
        assert readings["voltage"] == (pytest.approx(24.1), "V")
        assert readings["charge"][1] == "%" and 0 < float(readings["charge"][0] or 0) <= 100
        assert "first_cell" not in readings  # the stand-in reports no cells: an optional reading is left out


async def test_move_to_replies_at_acceptance_when_asked(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    robot = robots("robot1", speed=4.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1, nav2: {wait_for_completion: false}}"), NAV2)
    async with serving(yaml) as s:
        reply = await s.client.send("amr", "robot1", MoveTo(pose=Pose(x=2.0, y=0.0)), command_id="quick")
        assert reply.status is CommandStatus.ACCEPTED and "accepted goal" in reply.message
        handle = s.gw.contexts["nav2"].robots[("amr", "robot1")]
        await wait_until(
            lambda: handle.vars["operational_state"] == "idle" and robot.x == pytest.approx(2.0),
            timeout=60,
            message="the goal ended",
        )
        assert handle.last_state is not None and handle.last_state.task_id is None


@pytest.mark.parametrize("transport", ["rmw_zenoh", "bridge"])
async def test_a_route_through_several_poses(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str], transport: str
) -> None:
    robot = robots("robot1", speed=4.0, transport=transport)
    yaml = gateway_yaml(robots_yaml(f"{{id: robot1, namespace: /robot1, transport: {transport}}}"), NAV2)
    async with serving(yaml) as s:
        poses = [{"x": 1.0, "y": 0.0}, {"x": 1.0, "y": 1.0}, {"x": 0.0, "y": 1.0, "theta": 3.0}]
        done = await s.client.send("amr", "robot1", Custom(name="navigate_through_poses", params={"poses": poses}))
        assert done.status is CommandStatus.SUCCEEDED and "navigate_through_poses" in done.message
        assert (robot.x, robot.y, robot.theta) == (pytest.approx(0.0), pytest.approx(1.0), pytest.approx(3.0))
        sent = robot.goals_received[-1]["poses"]
        assert [(p["pose"]["position"]["x"], p["pose"]["position"]["y"]) for p in sent] == [(1, 0), (1, 1), (0, 1)]
        bad = await s.client.send("amr", "robot1", Custom(name="navigate_through_poses", params={"poses": []}))
        assert bad.status is CommandStatus.REJECTED
        long = asyncio.ensure_future(
            s.client.send(
                "amr",
                "robot1",
                Custom(name="navigate_through_poses", params={"poses": [{"x": 50.0, "y": 0.0}, {"x": 0.0, "y": 0.0}]}),
            )
        )
        await wait_until(lambda: robot.goal is not None)
        assert (await s.client.send("amr", "robot1", Cancel())).status is CommandStatus.SUCCEEDED
        assert (await long).status is CommandStatus.FAILED


async def test_a_map_or_map_update_past_max_payload_is_rejected_before_decoding(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    """max_payload bounds every sample, the map topics included (they were decoded whatever their size):
    a 100x50 map (5,000 cells) and a patch as large, past a 4 KiB max_payload, are rejected too_large and
    never reach the bus, while the robot's other topics go on."""
    robot = robots("robot1", map_size=100)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + "    max_payload: 4096\n")
    async with serving(yaml) as s:
        counters = s.gw.stats.robot("nav2", "amr", "robot1")
        await wait_until(lambda: counters.rejected.get("too_large"), message="the map rejected")
        before = counters.rejected["too_large"]
        await wait_until(
            lambda: robot.publish_map_update(0, 0, 100, 50, 77) or counters.rejected["too_large"] > before,
            timeout=60,
            interval=0.2,
            message="the large patch rejected",
        )
        normalized = counters.normalized
        await wait_until(lambda: counters.normalized > normalized + 5, message="odometry still mapped")
        assert not await s.bus.get(keys.map_("amr", "robot1"), timeout=1)
        assert set(counters.rejected) == {"too_large"}
        assert "max_payload 4096" in (counters.last_error or "")


async def test_updates_of_a_large_map_are_folded_into_grids_encoded_off_the_loop(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    """A 4000x2000 map, then 40 one-cell patches sent at once: every patch is in the map on the bus, which
    the gateway published fewer times than it got patches (the ones that came while a grid was encoded
    are folded into the next). Before, each patch re-encoded the whole map (zlib over 8 M cells) on the
    event loop and published it: 40 grids, the loop held for each."""
    robot = robots("robot1", map_size=4000)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    maps: list[OccupancyGrid] = []
    async with serving(yaml) as s:
        s.bus.subscribe_advanced(keys.map_("amr", "robot1"), lambda m: maps.append(m.model(OccupancyGrid)))
        await wait_until(lambda: maps, message="the map")
        counters = s.gw.stats.robot("nav2", "amr", "robot1")
        # a first patch until it is through: the updates subscription may not route yet
        await wait_until(
            lambda: robot.publish_map_update(0, 1, 1, 1, 77) or maps[-1].cells()[4000] == 77,
            timeout=60,
            interval=0.5,
            message="a first patch",
        )
        before, published = counters.normalized, len(maps)
        patches = [(1 + 97 * i, 2 + 47 * i) for i in range(40)]
        for x, y in patches:
            robot.publish_map_update(x, y, 1, 1, 55)
        await wait_until(
            lambda: (
                counters.normalized >= before + len(patches) and not s.gw.stats.robot("nav2", "amr", "robot1").rejected
            ),
            timeout=60,
            message="every patch taken",
        )
        want = bytearray(robot.map_cells().tobytes())
        want[4000] = 77
        for x, y in patches:
            want[y * 4000 + x] = 55
        await wait_until(lambda: maps[-1].cells() == want, timeout=60, message="every patch in the map on the bus")
        assert len(maps) - published < len(patches)


async def test_nan_feedback_is_a_counted_rejection_and_the_goal_goes_on(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    """A feedback message whose distance_remaining is NaN failed the Reading's validation inside the sample
    handler: a traceback per message in the log, nothing counted. Now it is a ``non_finite`` rejection and
    the goal's other feedback and its end still come through."""
    robot = robots("robot1", speed=2.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2)
    feedback: list[TelemetryMsg] = []
    async with serving(yaml) as s:
        s.bus.subscribe(keys.telemetry("amr", "robot1", "navigation"), lambda m: feedback.append(m.model(TelemetryMsg)))
        move = asyncio.ensure_future(s.client.send("amr", "robot1", MoveTo(pose=Pose(x=6.0, y=0.0))))
        await wait_until(lambda: robot.goal is not None, message="the goal running")
        assert robot.goal is not None
        goal_id = list(robot.goal.goal_id)
        typename = "nav2_msgs/action/NavigateToPose_FeedbackMessage"
        for bad in (math.nan, math.inf):
            robot.publish(
                "navigate_to_pose/_action/feedback",
                typename,
                {"goal_id": {"uuid": goal_id}, "feedback": {"distance_remaining": bad}},
            )
        counters = s.gw.stats.robot("nav2", "amr", "robot1")
        await wait_until(
            lambda: counters.rejected.get("non_finite", 0) >= 2, timeout=20, message="the NaN feedback rejected"
        )
        result = await move
        assert result.status is CommandStatus.SUCCEEDED, result.message
        assert feedback and all(
            math.isfinite(float(r.value)) for t in feedback for r in t.readings if isinstance(r.value, float)
        )


async def test_a_service_response_past_max_payload_fails_the_command(
    robots: Callable[..., Any], router: str, ros2: Any, jazzy: Any, gateway_yaml: Callable[..., str]
) -> None:
    """max_payload bounded samples but not service responses: a robot answering with a 200 kB message had it
    decoded and put whole into the command's reply. Now such a response fails the command, saying its size;
    one within the limit still succeeds."""
    robots("robot1")
    size = [200_000]

    def answer(query: Any) -> None:
        payload = jazzy.encode({"success": True, "message": "x" * size[0]}, "std_srvs/srv/Trigger_Response")
        query.reply(str(query.key_expr), payload)

    with trigger_server(ros2, router, "big", answer):
        commands = "\n      big: {service: big, type: std_srvs/srv/Trigger, success: success, message: message}\n"
        yaml = gateway_yaml(
            robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + commands + "    max_payload: 65536\n"
        )
        async with serving(yaml) as s:
            huge = await s.client.send("amr", "robot1", Custom(name="big"))
            assert huge.status is CommandStatus.FAILED and "max_payload 65536" in huge.message, huge.message[:200]
            assert len(huge.message) < 1000
            size[0] = 10
            small = await s.client.send("amr", "robot1", Custom(name="big"))
            assert small.status is CommandStatus.SUCCEEDED and small.message == "x" * 10, small.message[:200]


async def test_a_service_error_that_is_huge_or_not_utf8_is_told_short(
    robots: Callable[..., Any], router: str, ros2: Any, gateway_yaml: Callable[..., str]
) -> None:
    """A server's error reply was read as UTF-8 text on Zenoh's thread: bytes that are not UTF-8 raised there,
    the error was lost and the command said nothing serves the service; a huge one went whole into the
    reply. Now the error is told, undecodable bytes replaced, cut to a few hundred characters."""
    robots("robot1")
    error = [b"\xff\xfe not utf-8"]
    with trigger_server(ros2, router, "bad", lambda query: query.reply_err(error[0])):
        commands = "\n      bad: {service: bad, type: std_srvs/srv/Trigger}\n"
        yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + commands)
        async with serving(yaml) as s:
            odd = await s.client.send("amr", "robot1", Custom(name="bad"))
            assert odd.status is CommandStatus.FAILED and "not utf-8" in odd.message, odd.message
            error[0] = b"E" * 1_000_000
            huge = await s.client.send("amr", "robot1", Custom(name="bad"))
            assert huge.status is CommandStatus.FAILED and huge.message.startswith("EEE"), huge.message[:100]
            assert len(huge.message) < 1000


async def test_feedback_past_max_payload_is_rejected_before_decoding(
    robots: Callable[..., Any], gateway_yaml: Callable[..., str]
) -> None:
    """An action's feedback was decoded whatever its size (max_payload bounded the topics only): now a
    feedback past it is a too_large rejection, and the goal's own feedback and end still come through."""
    robot = robots("robot1", speed=2.0)
    yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + "    max_payload: 65536\n")
    async with serving(yaml) as s:
        move = asyncio.ensure_future(s.client.send("amr", "robot1", MoveTo(pose=Pose(x=4.0, y=0.0))))
        await wait_until(lambda: robot.goal is not None, message="the goal running")
        assert robot.goal is not None
        big = {"current_pose": {"header": {"frame_id": "f" * 100_000}}, "distance_remaining": 1.0}
        robot.publish(
            "navigate_to_pose/_action/feedback",
            "nav2_msgs/action/NavigateToPose_FeedbackMessage",
            {"goal_id": {"uuid": list(robot.goal.goal_id)}, "feedback": big},
        )
        counters = s.gw.stats.robot("nav2", "amr", "robot1")
        await wait_until(lambda: counters.rejected.get("too_large"), timeout=20, message="the large feedback rejected")
        result = await move
        assert result.status is CommandStatus.SUCCEEDED, result.message


async def test_a_robots_long_message_is_cut_in_the_reply(
    robots: Callable[..., Any], router: str, ros2: Any, jazzy: Any, gateway_yaml: Callable[..., str]
) -> None:
    """A service's message field (within max_payload: 64 MiB by default) went whole into the command's reply
    on the bus; now the robot's text is cut to 500 characters, saying so."""
    robots("robot1")

    def answer(query: Any) -> None:
        payload = jazzy.encode({"success": False, "message": "m" * 100_000}, "std_srvs/srv/Trigger_Response")
        query.reply(str(query.key_expr), payload)

    with trigger_server(ros2, router, "talk", answer):
        commands = "\n      talk: {service: talk, type: std_srvs/srv/Trigger, success: success, message: message}\n"
        yaml = gateway_yaml(robots_yaml("{id: robot1, namespace: /robot1}"), NAV2 + commands)
        async with serving(yaml) as s:
            talk = await s.client.send("amr", "robot1", Custom(name="talk"))
            assert talk.status is CommandStatus.FAILED and talk.message.startswith("m" * 500), talk.message[:100]
            assert len(talk.message) < 600 and talk.message.endswith("(cut)"), talk.message[-100:]
