"""The gateway's site frames: the transform math, site poses on states, site move_to into the robot's frame,
and hostile registrations on a real bus."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.infra.site import SiteFrames, apply, compose, invert, wrap
from fleetmesh.gateway.testing import consumer_bus, registry_with, running_gateway, wait_until
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    MoveTo,
    Pause,
    Pose,
    RegistrationSource,
    RegistrationStatus,
    RobotState,
    SiteRegistration,
    Transform2D,
)
from fleetmesh.schemas.models import FollowRoute, InitPosition, Waypoint

finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
angles = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)
transforms = st.builds(Transform2D, x=finite, y=finite, theta=angles)


def registered(
    site: str = "plant", fleet: str = "f", robot: str = "r1", t: Transform2D | None = None, map_id: str | None = "m1"
) -> SiteRegistration:
    return SiteRegistration(
        site=site,
        fleet=fleet,
        robot_id=robot,
        map_id=map_id,
        status=RegistrationStatus.REGISTERED,
        transform=t or Transform2D(x=10.0, y=-2.0, theta=math.pi / 2),
        score=0.99,
        source=RegistrationSource.MERGED,
    )


def unregistered(
    site: str = "plant", fleet: str = "f", robot: str = "r1", reason: str = "not linked"
) -> SiteRegistration:
    return SiteRegistration(
        site=site, fleet=fleet, robot_id=robot, status=RegistrationStatus.UNREGISTERED, reason=reason
    )


# ---------------------------------------------------------------------------------------------- math


@given(transforms, finite, finite, angles)
def test_invert_undoes_apply_and_theta_is_wrapped(t, x, y, theta):
    px, py, pt = apply(t, x, y, theta)
    assert -math.pi < pt <= math.pi
    bx, by, bt = apply(invert(t), px, py, pt)
    assert math.isclose(bx, x, abs_tol=1e-6) and math.isclose(by, y, abs_tol=1e-6)
    assert abs(wrap(bt - theta)) < 1e-9


@given(transforms, transforms, finite, finite)
def test_compose_is_apply_after_apply(a, b, x, y):
    cx, cy, _ = apply(compose(a, b), x, y)
    bx, by, _ = apply(b, x, y)
    ax, ay, _ = apply(a, bx, by)
    assert math.isclose(cx, ax, abs_tol=1e-5) and math.isclose(cy, ay, abs_tol=1e-5)


def test_wrap_keeps_angles_in_the_half_open_interval():
    assert wrap(math.pi) == math.pi
    assert wrap(-math.pi) == math.pi
    assert math.isclose(wrap(3 * math.pi / 2), -math.pi / 2)
    assert math.isclose(wrap(-7.0), -7.0 + 2 * math.pi)


# ---------------------------------------------------------------------------------------------- states


def test_a_registered_robot_gets_its_site_pose_and_others_do_not():
    frames = SiteFrames()
    frames.update(registered())
    state = RobotState(robot_id="r1", fleet="f", pose=Pose(x=1.0, y=0.0, theta=math.pi * 0.75))
    placed = frames.place(state)
    assert placed.site_pose is not None and placed.site_pose.frame_id == "plant"
    assert math.isclose(placed.site_pose.x, 10.0, abs_tol=1e-9) and math.isclose(placed.site_pose.y, -1.0)
    assert math.isclose(placed.site_pose.theta, -math.pi * 0.75)  # 0.75 pi + 0.5 pi, wrapped
    assert placed.pose == state.pose
    assert frames.place(RobotState(robot_id="r2", fleet="f", pose=Pose())).site_pose is None
    assert frames.place(RobotState(robot_id="r1", fleet="f")).site_pose is None  # no pose: nothing to place
    # the robot says it is on another map than the one registered: not placed
    assert frames.place(RobotState(robot_id="r1", fleet="f", pose=Pose(frame_id="m2"))).site_pose is None
    assert frames.place(RobotState(robot_id="r1", fleet="f", pose=Pose(frame_id="m1"))).site_pose is not None


def test_unregistering_removes_the_site_pose_and_older_samples_do_not_win():
    frames = SiteFrames()
    old = registered()
    frames.update(old)
    frames.update(unregistered(reason="its map changed from m1 to m2"))
    state = RobotState(robot_id="r1", fleet="f", pose=Pose(x=1.0))
    assert frames.place(state).site_pose is None
    frames.update(old)  # a late copy of the old registration must not come back
    assert frames.place(state).site_pose is None


# ---------------------------------------------------------------------------------------------- commands


def move(x: float, y: float, theta: float = 0.0, frame: str | None = "plant", robot: str = "r1") -> Command:
    return Command(id="c1", robot_id=robot, fleet="f", action=MoveTo(pose=Pose(x=x, y=y, theta=theta, frame_id=frame)))


def test_a_site_move_to_is_turned_into_the_robots_frame():
    frames = SiteFrames()
    t = Transform2D(x=10.0, y=-2.0, theta=math.pi / 2)
    frames.update(registered(t=t))
    local, why = frames.localize(move(10.0, -1.0, math.pi))
    assert why is None
    assert isinstance(local.action, MoveTo)
    p = local.action.pose
    assert math.isclose(p.x, 1.0, abs_tol=1e-9) and math.isclose(p.y, 0.0, abs_tol=1e-9)
    assert math.isclose(p.theta, math.pi / 2) and p.frame_id == "m1"
    assert local.id == "c1"
    # back through the transform: the site target again
    x, y, theta = apply(t, p.x, p.y, p.theta)
    assert math.isclose(x, 10.0) and math.isclose(y, -1.0) and math.isclose(abs(theta), math.pi)


def test_a_site_move_to_for_an_unregistered_robot_is_refused_with_the_reason():
    frames = SiteFrames(sites=["plant"])
    _cmd, why = frames.localize(move(1.0, 1.0))
    assert why is not None and "not registered in site 'plant' (no registration yet)" in why
    frames.update(unregistered(reason="ambiguous: against f/r2: ambiguous twin alignment"))
    _, why = frames.localize(move(1.0, 1.0))
    assert why is not None and "ambiguous: against f/r2" in why


def test_commands_not_in_a_site_frame_pass_untouched():
    frames = SiteFrames(sites=["plant"])
    frames.update(registered())
    for cmd in (
        move(1.0, 2.0, frame=None),
        move(1.0, 2.0, frame="m1"),
        Command(id="c2", robot_id="r1", fleet="f", action=Pause()),
    ):
        assert frames.localize(cmd) == (cmd, None)


def test_every_site_pose_of_a_route_or_an_init_position_is_turned_into_the_robots_frame():
    """Only a move_to was localized: a follow_route or an init_position in site coordinates reached the robot
    as they were, site coordinates taken for its own (a VDA 5050 order with the site as its mapId)."""
    frames = SiteFrames(sites=["plant"])
    frames.update(registered())  # site = R(pi/2) p + (10, -2)
    route = Command(
        id="c3",
        robot_id="r1",
        fleet="f",
        action=FollowRoute(
            waypoints=[
                Waypoint(node_id="n1"),
                Waypoint(pose=Pose(x=10.0, y=-1.0, frame_id="plant")),
                Waypoint(pose=Pose(x=5.0, y=6.0, frame_id="m1")),  # in the robot's frame already: as it is
            ]
        ),
    )
    local, why = frames.localize(route)
    assert why is None and isinstance(local.action, FollowRoute)
    first, second, third = local.action.waypoints
    assert first == route.action.waypoints[0] and third == route.action.waypoints[2]  # type: ignore[union-attr]
    assert second.pose is not None and second.pose.frame_id == "m1"
    assert math.isclose(second.pose.x, 1.0, abs_tol=1e-9) and math.isclose(second.pose.y, 0.0, abs_tol=1e-9)
    init = Command(id="c4", robot_id="r1", fleet="f", action=InitPosition(pose=Pose(x=10.0, y=-1.0, frame_id="plant")))
    local, why = frames.localize(init)
    assert why is None and isinstance(local.action, InitPosition)
    assert local.action.pose.frame_id == "m1" and math.isclose(local.action.pose.x, 1.0, abs_tol=1e-9)
    # the robot not registered: refused, saying which stop
    other = route.model_copy(update={"robot_id": "r2"})
    _, why = frames.localize(other)
    assert why is not None and why.startswith("waypoint 1: f/r2 is not registered in site 'plant'")
    _, why = frames.localize(init.model_copy(update={"robot_id": "r2"}))
    assert why is not None and "a site init_position needs a verified transform" in why


def test_a_site_pose_beyond_any_finite_robot_pose_is_refused_not_raised():
    """Finite site coordinates near the largest double overflowed through the transform: the gateway raised a
    ValidationError (the get got an error, uncounted). Now the command is refused; a state is left unplaced."""
    frames = SiteFrames(sites=["plant"])
    frames.update(registered(t=Transform2D(x=1e308, y=0.0, theta=math.pi / 4)))
    for x, y in ((1.7e308, -1.7e308), (-1.7e308, -1.7e308), (1.7e308, 1.7e308)):
        _, why = frames.localize(move(x, y))
        assert why is not None and "beyond any finite pose of the robot's map" in why, (x, y)
    state = RobotState(robot_id="r1", fleet="f", pose=Pose(x=1.7e308, y=1.7e308))
    assert frames.place(state).site_pose is None


# ---------------------------------------------------------------------------------------------- hostile input


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_registrations_are_counted_and_ignored(payload):
    frames = SiteFrames()
    frames.on_message(Message(keys.registration("plant", "f", "r1"), payload, "application/json"))
    assert frames.registration("plant", "f", "r1") is None or payload.strip().startswith(b"{")


def test_nan_transforms_and_wrong_keys_are_rejected():
    frames = SiteFrames()
    nan = registered().model_dump_json().replace('"x":10.0', '"x":NaN').encode()
    frames.on_message(Message(keys.registration("plant", "f", "r1"), nan, "application/json"))
    wrong_key = registered(robot="r2").model_dump_json().encode()
    frames.on_message(Message(keys.registration("plant", "f", "r1"), wrong_key, "application/json"))
    deep = b"[" * 100_000 + b"]" * 100_000
    frames.on_message(Message(keys.registration("plant", "f", "r1"), deep, "application/json"))
    assert frames.rejected == 3
    assert frames.registration("plant", "f", "r1") is None and frames.registration("plant", "f", "r2") is None


def test_a_registration_from_the_future_cannot_pin_its_transform() -> None:
    """Newer wins, by timestamp: one sample timestamped 2999 (a rogue peer, a broken clock) held its transform
    against every later registration the service published, for good. One further ahead than MAX_CLOCK_SKEW
    is now ignored, counted; the service's next registration applies."""
    frames = SiteFrames()
    at = keys.registration("plant", "f", "r1")
    rogue = registered(t=Transform2D(x=99.0)).model_copy(update={"timestamp": datetime(2999, 1, 1, tzinfo=UTC)})
    frames.on_message(Message(at, rogue.model_dump_json().encode(), "application/json"))
    assert frames.rejected == 1 and frames.registration("plant", "f", "r1") is None
    frames.on_message(Message(at, registered().model_dump_json().encode(), "application/json"))
    reg = frames.registration("plant", "f", "r1")
    assert reg is not None and reg.transform is not None and reg.transform.x == 10.0
    soon = registered(t=Transform2D(x=11.0)).model_copy(update={"timestamp": datetime.now(UTC) + timedelta(seconds=5)})
    frames.on_message(Message(at, soon.model_dump_json().encode(), "application/json"))  # skew: taken
    reg = frames.registration("plant", "f", "r1")
    assert reg is not None and reg.transform is not None and reg.transform.x == 11.0


def test_a_flood_of_ignored_registrations_costs_one_log_line_per_kind(caplog: pytest.LogCaptureFixture) -> None:
    """The rate limit was keyed by the first 20 characters of the reason, which name the fleet and robot the
    sample claims: a sender varying them got a log line for each. Now one line per kind of refusal per interval."""
    caplog.set_level(logging.WARNING)
    frames = SiteFrames(log_interval=3600)
    at = keys.registration("plant", "f", "r1")
    for i in range(50):
        frames.on_message(Message(at, registered(fleet=f"f{i}").model_dump_json().encode(), "application/json"))
        frames.on_message(Message(at, b"{" + str(i).encode(), "application/json"))
    assert frames.rejected == 100
    lines = [r.getMessage() for r in caplog.records if "ignoring the site registration" in r.getMessage()]
    assert len(lines) == 2, lines[:4]


# ---------------------------------------------------------------------------------------------- on a real bus


class RecordingConfig(ConnectorConfig):
    robots: int = 1


class RecordingConnector(Connector):
    """Publishes one robot at a fixed pose in its own frame and keeps every command it is handed."""

    type_name = "recording"
    protocol = "test"
    Config = RecordingConfig

    def __init__(self, config: ConnectorConfig):
        super().__init__(config)
        self.commands: list[Command] = []
        self.map_id: str | None = None
        """The map the robot says it is on (its pose's frame_id)."""

    async def run(self, context: ConnectorContext) -> None:
        robot = context.robot("r1")
        while True:
            pose = Pose(x=1.0, y=0.0, frame_id=self.map_id)
            robot.publish_state(RobotState(robot_id="r1", fleet=self.config.fleet, pose=pose))
            await asyncio.sleep(0.05)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        self.commands.append(command)
        return reply(command, CommandStatus.SUCCEEDED, "recorded")


@pytest.mark.timeout(60)
async def test_registrations_on_the_bus_place_states_and_localize_commands():
    plugins = registry_with(RecordingConnector, name="site-recording")
    yaml_text = """
    gateway: {id: gw-site, command_timeout: 5, sites: [plant]}
    connectors:
      - {type: recording, fleet: f}
    """
    async with running_gateway(yaml_text, plugins=plugins) as gw, consumer_bus(gw) as bus:
        connector: Any = gw.connectors[0]
        client = FleetClient(bus)
        states: dict[str, RobotState] = {}
        bus.subscribe(keys.ALL_STATES, lambda m: states.__setitem__(m.key, m.model(RobotState)))
        key = keys.state("f", "r1")
        await wait_until(lambda: key in states, message="a state")
        assert states[key].site_pose is None
        refused = await client.send("f", "r1", MoveTo(pose=Pose(x=10.0, y=-1.0, frame_id="plant")))
        assert refused.status == CommandStatus.REJECTED and "not registered in site 'plant'" in refused.message
        assert connector.commands == []

        # hostile samples first: the gateway ignores them and goes on
        bus.put(keys.registration("plant", "f", "r1"), b"\xff\xfe not json")
        bus.put(keys.registration("plant", "f", "r1"), registered(robot="other").model_dump_json())
        bus.publish(keys.registration("plant", "f", "r1"), registered())
        await wait_until(lambda: (s := states.get(key)) is not None and s.site_pose is not None, message="site pose")
        sp = states[key].site_pose
        assert sp is not None and sp.frame_id == "plant"
        assert math.isclose(sp.x, 10.0, abs_tol=1e-9) and math.isclose(sp.y, -1.0, abs_tol=1e-9)
        assert gw.sites.rejected == 2

        ok = await client.send("f", "r1", MoveTo(pose=Pose(x=10.0, y=-1.0, theta=math.pi / 2, frame_id="plant")))
        assert ok.status == CommandStatus.SUCCEEDED, ok.message
        got = connector.commands[-1].action.pose
        assert math.isclose(got.x, 1.0, abs_tol=1e-9) and math.isclose(got.y, 0.0, abs_tol=1e-9)
        assert math.isclose(got.theta, 0.0, abs_tol=1e-9) and got.frame_id == "m1"

        bus.publish(keys.registration("plant", "f", "r1"), unregistered(reason="its map changed from m1 to m2"))
        await wait_until(lambda: (s := states.get(key)) is not None and s.site_pose is None, message="unplaced")
        again = await client.send("f", "r1", MoveTo(pose=Pose(x=10.0, y=-1.0, frame_id="plant")))
        assert again.status == CommandStatus.REJECTED and "its map changed from m1 to m2" in again.message


@pytest.mark.timeout(60)
async def test_site_routes_and_overflowing_site_poses_on_the_bus():
    plugins = registry_with(RecordingConnector, name="site-recording-routes")
    yaml_text = """
    gateway: {id: gw-site-routes, command_timeout: 5, sites: [plant]}
    connectors:
      - {type: recording, fleet: f}
    """
    async with running_gateway(yaml_text, plugins=plugins) as gw, consumer_bus(gw) as bus:
        connector: Any = gw.connectors[0]
        client = FleetClient(bus)
        await wait_until(lambda: gw.contexts["recording"].robots.get(("f", "r1")), message="r1")
        route = FollowRoute(waypoints=[Waypoint(pose=Pose(x=10.0, y=-1.0, frame_id="plant"))])
        refused = await client.send("f", "r1", route)
        assert refused.status == CommandStatus.REJECTED and "not registered in site 'plant'" in refused.message
        bus.publish(keys.registration("plant", "f", "r1"), registered(t=Transform2D(x=1e308, theta=math.pi / 4)))
        await wait_until(lambda: gw.sites.registered("f", "r1"), message="registered")
        huge = await client.send("f", "r1", MoveTo(pose=Pose(x=1.7e308, y=-1.7e308, frame_id="plant")))
        assert huge.status == CommandStatus.REJECTED and "beyond any finite pose" in huge.message, huge.message
        assert connector.commands == []
        bus.publish(keys.registration("plant", "f", "r1"), registered())
        await wait_until(
            lambda: (r := gw.sites.registration("plant", "f", "r1")) is not None and r.transform.x == 10.0,
            message="the sound registration",
        )
        ok = await client.send("f", "r1", route)
        assert ok.status == CommandStatus.SUCCEEDED, ok.message
        [stop] = connector.commands[-1].action.waypoints
        assert stop.pose.frame_id == "m1" and math.isclose(stop.pose.x, 1.0, abs_tol=1e-9)
        stats = gw.stats_dict()["robots"]["f/r1"]["commands"]
        assert stats == {"rejected": 2, "succeeded": 1}


@contextlib.asynccontextmanager
async def recording_gateway(name: str) -> AsyncIterator[tuple[Any, Bus]]:
    """A gateway (site plant) serving one recording robot f/r1, and a bus connected to it."""
    plugins = registry_with(RecordingConnector, name=f"site-recording-{name}")
    yaml_text = f"""
    gateway: {{id: gw-site-{name}, command_timeout: 5, sites: [plant]}}
    connectors:
      - {{type: recording, fleet: f}}
    """
    async with running_gateway(yaml_text, plugins=plugins) as gw, consumer_bus(gw) as bus:
        yield gw, bus


@pytest.mark.timeout(60)
async def test_a_site_command_to_a_robot_on_another_map_than_the_registered_one_is_refused() -> None:
    # the robot moved on to map m2 (its state says so; it gets no site pose) while the registration still
    # holds for m1: a site move_to was turned through m1's transform and sent, a target in the wrong map
    async with recording_gateway("maps") as (gw, bus):
        connector: Any = gw.connectors[0]
        client = FleetClient(bus)
        states: dict[str, RobotState] = {}
        bus.subscribe(keys.ALL_STATES, lambda m: states.__setitem__(m.key, m.model(RobotState)))
        key = keys.state("f", "r1")
        connector.map_id = "m1"
        bus.publish(keys.registration("plant", "f", "r1"), registered())
        await wait_until(lambda: (s := states.get(key)) is not None and s.site_pose is not None, message="placed")
        target = MoveTo(pose=Pose(x=10.0, y=-1.0, frame_id="plant"))
        ok = await client.send("f", "r1", target)
        assert ok.status == CommandStatus.SUCCEEDED and connector.commands[-1].action.pose.frame_id == "m1"

        connector.map_id = "m2"
        await wait_until(lambda: (s := states.get(key)) is not None and s.site_pose is None, message="unplaced")
        refused = await client.send("f", "r1", target)
        assert refused.status == CommandStatus.REJECTED, refused.message
        assert "on map 'm2'" in refused.message and "holds for map 'm1'" in refused.message
        route = FollowRoute(waypoints=[Waypoint(pose=Pose(x=10.0, y=-1.0, frame_id="plant"))])
        assert (await client.send("f", "r1", route)).status == CommandStatus.REJECTED
        assert len(connector.commands) == 1
        # a robot-frame command still passes: it names the robot's own map
        own = await client.send("f", "r1", MoveTo(pose=Pose(x=1.0, y=0.0, frame_id="m2")))
        assert own.status == CommandStatus.SUCCEEDED and len(connector.commands) == 2


@pytest.mark.timeout(60)
async def test_a_huge_registration_reason_is_not_carried_into_replies() -> None:
    # a registration's reason had no bound: one of a megabyte came back in every refused site command's reply
    # (and in every poll of a dashboard listing the robot), as a presence's reason never does (500 characters)
    async with recording_gateway("reason") as (gw, bus):
        client = FleetClient(bus)
        await wait_until(lambda: gw.contexts["recording"].robots.get(("f", "r1")), message="r1")
        bus.publish(keys.registration("plant", "f", "r1"), unregistered(reason="not linked: " + "x" * 1_000_000))
        await wait_until(lambda: gw.sites.registration("plant", "f", "r1") is not None, message="the registration")
        refused = await client.send("f", "r1", MoveTo(pose=Pose(x=1.0, y=1.0, frame_id="plant")))
        assert refused.status == CommandStatus.REJECTED and "(not linked: xxx" in refused.message
        assert len(refused.message) < 1000, len(refused.message)
