"""Hostile commands: NaN, infinities and values past a robot model's limits never reach the robot.

A real HTTP robot (a ThreadingHTTPServer on loopback recording every request) behind the real REST
connector, commands sent as raw bytes over a real Zenoh bus.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest
import zenoh
from hypothesis import event, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus, zenoh_config
from fleetmesh.gateway.testing import GatewayThread, consumer_bus, hostile_json, running_gateway, wait_until
from fleetmesh.schemas import (
    ACTION_NAMES,
    Command,
    CommandReply,
    CommandStatus,
    Custom,
    MoveTo,
    MoveToGoal,
    Pose,
    Teleop,
)


class Robot:
    """An HTTP robot: GET /status answers a pose, every POST body is recorded."""

    def __init__(self) -> None:
        self.received: list[tuple[str, Any]] = []
        robot = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self._answer({"x": 1.0, "y": 2.0})

            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                robot.received.append((self.path, json.loads(body) if body else None))
                self._answer({"ok": True})

            def _answer(self, doc: Any) -> None:
                data = json.dumps(doc).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]


@pytest.fixture
def robot() -> Iterator[Robot]:
    r = Robot()
    thread = threading.Thread(target=r.server.serve_forever, daemon=True)
    thread.start()
    yield r
    r.server.shutdown()
    r.server.server_close()


def config(port: int, limits: str = "") -> str:
    return f"""
        gateway: {{command_timeout: 5}}
        connectors:
          - type: rest
            fleet: f
            base_url: http://127.0.0.1:{port}
            robots: [r1]
            {limits}
            endpoints:
              - {{path: /status, period: 0.2, state: {{pose.x: x, pose.y: y}}}}
            commands:
              move_to: {{path: /move, body: {{x: "${{pose.x}}", y: "${{pose.y}}", theta: "${{pose.theta}}"}}}}
              velocity: {{path: /vel, body: {{v: "${{linear}}", w: "${{angular}}", t: "${{duration}}"}}}}
              custom: {{path: /custom, body: "${{params|json}}"}}
    """


def raw_command(action: str, cid: str) -> bytes:
    """A command whose action is raw JSON text (NaN and Infinity are what some JSON writers emit)."""
    return f'{{"id": "{cid}", "robot_id": "r1", "fleet": "f", "action": {action}}}'.encode()


async def send_raw(bus: Bus, payload: bytes) -> CommandReply:
    [answer] = await bus.get(keys.cmd("f", "r1"), payload)
    return answer.model(CommandReply)


NON_FINITE = {
    "nan_pose": '{"type": "move_to", "pose": {"x": NaN, "y": Infinity}}',
    "inf_theta": '{"type": "move_to", "pose": {"x": 1, "y": 1, "theta": -Infinity}}',
    "overflow_pose": '{"type": "move_to", "pose": {"x": 1e999, "y": 0}}',
    "huge_int_pose": '{"type": "move_to", "pose": {"x": 1' + "0" * 400 + ', "y": 0}}',
    "nan_velocity": '{"type": "velocity", "linear": NaN, "angular": 0}',
    "inf_duration": '{"type": "velocity", "linear": 0.1, "duration": Infinity}',
    "nan_in_params": '{"type": "custom", "name": "custom", "params": {"a": [1, {"b": NaN}]}}',
    # a text a robot reads as a number: a TCP line or a text payload cannot tell "nan" from NaN
    "nan_text_in_params": '{"type": "custom", "name": "custom", "params": {"speed": "nan"}}',
    "inf_text_in_params": '{"type": "custom", "name": "custom", "params": {"a": {"b": ["-Infinity"]}}}',
    "overflow_text_in_params": '{"type": "custom", "name": "custom", "params": {"speed": " 1e999"}}',
}


async def test_non_finite_commands_are_rejected_and_never_reach_the_robot(robot: Robot) -> None:
    async with running_gateway(config(robot.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="r1's state")
        for name, action in NON_FINITE.items():
            answer = await send_raw(bus, raw_command(action, name))
            assert answer.status is CommandStatus.REJECTED, (name, answer)
            assert "malformed command" in answer.message and "finite" in answer.message, (name, answer.message)
            assert answer.id == name  # the sender can match the rejection
        ok = await client.send("f", "r1", MoveTo(pose=Pose(x=3.0, y=4.0)))
        assert ok.status is CommandStatus.SUCCEEDED, ok.message
        assert robot.received == [("/move", {"x": 3.0, "y": 4.0, "theta": 0.0})]


WRONG_TYPES = {
    "bool_speed": ('{"type": "velocity", "linear": true, "angular": 0}', "action.velocity.linear"),
    "bool_duration": ('{"type": "velocity", "linear": 0.1, "duration": true}', "action.velocity.duration"),
    "text_speed": ('{"type": "velocity", "linear": "0.5"}', "action.velocity.linear"),
    "text_x": ('{"type": "move_to", "pose": {"x": "1e3", "y": 0}}', "action.move_to.pose.x"),
    "bool_theta": ('{"type": "move_to", "pose": {"x": 1, "y": 1, "theta": false}}', "action.move_to.pose.theta"),
    "text_waypoint": (
        '{"type": "follow_route", "waypoints": [{"pose": {"x": 1, "y": "2"}}]}',
        "action.follow_route.waypoints.0.pose.y",
    ),
}


async def test_booleans_and_texts_where_numbers_belong_are_rejected(robot: Robot) -> None:
    """Lax parsing took ``true`` for 1 and ``"0.5"`` for 0.5: a velocity command of ``"linear": true`` drove the
    robot at 1 m/s. A command's numbers must be JSON numbers."""
    async with running_gateway(config(robot.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="r1's state")
        for name, (action, where) in WRONG_TYPES.items():
            answer = await send_raw(bus, raw_command(action, name))
            assert answer.status is CommandStatus.REJECTED, (name, answer)
            assert answer.message.startswith(f"malformed command: {where}: Input should be a valid number"), (
                name,
                answer.message,
            )
            assert answer.id == name
        assert robot.received == []
        ints = await send_raw(bus, raw_command('{"type": "velocity", "linear": 1, "angular": 0, "duration": 2}', "i"))
        assert ints.status is CommandStatus.SUCCEEDED, ints.message  # an integer is a number
        assert robot.received == [("/vel", {"v": 1.0, "w": 0.0, "t": 2.0})]


async def test_a_command_value_stays_in_its_path_segment(robot: Robot) -> None:
    """A REST command's path template filled values in as they came: the goal ``../admin/shutdown`` sent the
    command (with the robot's credentials) to /admin/shutdown, ``x?delete=all`` added a query, ``a b#c`` lost
    its ``#c``. Now each value is percent-encoded as one segment, and ``..`` is refused."""
    goal = '{path: "/goal/${goal}"}'
    text = config(robot.port).replace("commands:", f"commands:\n              move_to_goal: {goal}", 1)
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="r1's state")
        for name in ("../admin/shutdown", "x?delete=all", "a b#c", "%2e%2e"):
            sent = await client.send("f", "r1", MoveToGoal(goal=name))
            assert sent.status is CommandStatus.SUCCEEDED, (name, sent.message)
        refused = await client.send("f", "r1", MoveToGoal(goal=".."))
        assert refused.status is CommandStatus.REJECTED and "'..' cannot be filled into a path" in refused.message
        assert [path for path, _ in robot.received] == [
            "/goal/..%2Fadmin%2Fshutdown",
            "/goal/x%3Fdelete%3Dall",
            "/goal/a%20b%23c",
            "/goal/%252e%252e",
        ]


async def test_a_custom_param_never_overrides_the_robots_own_variables(robot: Robot) -> None:
    """A custom action's params were laid over the robot's variables: ``{"guid": "other"}`` (or ``robot_id``)
    rendered another robot's path on a fleet manager's API that names its robots by a configured var."""
    text = (
        config(robot.port)
        .replace("robots: [r1]", "robots: [{id: r1, vars: {guid: abc}}]", 1)
        .replace('custom: {path: /custom, body: "${params|json}"}', 'custom: {path: "/robots/${guid}/${robot_id}/run"}')
    )
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="r1's state")
        params = {"guid": "other", "robot_id": "r2", "fleet": "g"}
        sent = await client.send("f", "r1", Custom(name="custom", params=params))
        assert sent.status is CommandStatus.SUCCEEDED, sent.message
        assert robot.received == [("/robots/abc/r1/run", None)]


LIMITS = "limits: {max_speed: 1.5, max_angular_speed: 1.0, max_duration: 2, area: {x: [-10, 10], y: [0, 20]}}"


async def test_commands_beyond_the_model_limits_are_rejected_saying_why(robot: Robot) -> None:
    async with running_gateway(config(robot.port, LIMITS)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="r1's state")
        refused = {
            "huge_velocity": (Teleop(linear=1e308), "velocity.linear 1e+308 m/s is beyond max_speed 1.5 m/s"),
            "backwards_too_fast": (Teleop(linear=-2.0), "velocity.linear -2 m/s is beyond max_speed 1.5 m/s"),
            "spin": (Teleop(angular=3.0), "velocity.angular 3 rad/s is beyond max_angular_speed 1 rad/s"),
            "long": (Teleop(linear=0.5, duration=60), "velocity.duration 60 s is beyond max_duration 2 s"),
            "far_x": (MoveTo(pose=Pose(x=1e308, y=5)), "move_to.pose.x 1e+308 m is outside the area's x [-10, 10]"),
            "below_y": (MoveTo(pose=Pose(x=0, y=-0.5)), "move_to.pose.y -0.5 m is outside the area's y [0, 20]"),
        }
        for name, (action, why) in refused.items():
            answer = await client.send("f", "r1", action, command_id=name)
            assert answer.status is CommandStatus.REJECTED, (name, answer)
            assert answer.id == name and answer.message == f"beyond the limits of rest: {why}", answer.message
        assert robot.received == []
        # a limited quantity as a text in a custom action's params: a template's |float would make it a number
        # the limits never saw ("speed": "5" went through before)
        for params, name in (({"speed": "5"}, "speed"), ({"nested": {"angular_speed": "9"}}, "nested.angular_speed")):
            answer = await client.send("f", "r1", Custom(name="custom", params=params))
            assert answer.status is CommandStatus.REJECTED, (params, answer)
            assert answer.message.startswith(f"beyond the limits of rest: custom.params.{name} is a text"), (
                answer.message
            )
        assert robot.received == []
        within = await client.send("f", "r1", Teleop(linear=1.5, angular=-1.0, duration=2))
        assert within.status is CommandStatus.SUCCEEDED, within.message
        edge = await client.send("f", "r1", MoveTo(pose=Pose(x=-10, y=20)))
        assert edge.status is CommandStatus.SUCCEEDED, edge.message
        assert robot.received == [
            ("/vel", {"v": 1.5, "w": -1.0, "t": 2.0}),
            ("/move", {"x": -10.0, "y": 20.0, "theta": 0.0}),
        ]
        stats = (await bus.get(keys.stats(gw.id)))[0].json()
        assert stats["robots"]["f/r1"]["commands"] == {"rejected": len(refused) + 2, "succeeded": 2}


def test_the_schema_refuses_non_finite_numbers_everywhere() -> None:
    for name, action in NON_FINITE.items():
        with pytest.raises(ValidationError, match="finite"):
            Command.model_validate_json(raw_command(action, name))
    with pytest.raises(ValidationError, match="finite"):
        Teleop(linear=float("inf"))


@pytest.mark.parametrize(
    "limits",
    [
        "limits: {area: {x: [5, -5], y: [0, 1]}}",
        "limits: {max_speed: .nan}",
        "limits: {max_speed: 0}",
        "limits: {top_speed: 1}",
    ],
)
async def test_bad_limits_are_config_errors(robot: Robot, limits: str) -> None:
    from fleetmesh.gateway.config import ConfigError

    with pytest.raises(ConfigError, match=r"connectors\[0\]\.limits"):
        async with running_gateway(config(robot.port, limits)):
            pass


# ---------------------------------------------------------------------------- fuzzing

FUZZ = settings.get_profile("fuzz-slow" if os.environ.get("FLEETMESH_FUZZ") == "slow" else "fuzz")

FUZZ_CONFIG = """
    gateway: {{command_timeout: 5}}
    connectors:
      - type: sim
        fleet: s
        robots: 1
        rate: 5
      - type: rest
        fleet: f
        base_url: http://127.0.0.1:{port}
        robots: [r1]
        endpoints:
          - {{path: /status, period: 0.5, state: {{pose.x: x, pose.y: y}}}}
        commands:
          move_to: {{path: /move, body: {{x: "${{pose.x|mm|int}}", y: "${{pose.y|cm}}", t: "${{pose.theta|deg|round:1}}"}}}}
          velocity: {{path: "/vel/${{linear|fmt:.3f}}", body: {{w: "${{angular|deg/s}}", t: "${{duration|ms|int}}"}}}}
          move_to_goal: {{path: "/goal/${{goal}}"}}
          dock: {{path: /dock, body: {{station: "${{station?none}}"}}}}
          custom: {{path: /custom, body: {{p: "${{params|json}}", n: "${{n?0|int}}"}}}}
"""


class Target:
    """The real gateway (sim and REST connectors) on its own loop, a real HTTP robot, and a Zenoh
    session of the test's own that sends the fuzzed command bytes."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.gateway = GatewayThread(FUZZ_CONFIG.format(port=robot.port))
        self.session = zenoh.open(zenoh_config(BusConfig(mode="client", listen=[], connect=[self.gateway.endpoint])))

    def send(self, key: str, payload: bytes, attachment: str | None) -> list[CommandReply]:
        kwargs: dict[str, Any] = {"payload": payload, "timeout": 10.0}
        if attachment is not None:
            kwargs["attachment"] = attachment
        out = []
        for answer in self.session.get(key, **kwargs):
            assert answer.ok is not None, answer.err.payload.to_string()
            out.append(CommandReply.model_validate_json(answer.ok.payload.to_bytes()))
        return out

    def close(self) -> None:
        self.session.close()
        self.gateway.close()


@pytest.fixture(scope="module")
def target() -> Iterator[Target]:
    r = Robot()
    thread = threading.Thread(target=r.server.serve_forever, daemon=True)
    thread.start()
    t = Target(r)
    deadline = time.monotonic() + 60  # a bound for a stalled run, not a timing
    while not all(
        h.online
        for h in (
            t.gateway.gateway.contexts["rest"].robots.get(("f", "r1")),
            t.gateway.gateway.contexts["sim"].robots.get(("s", "sim-0")),
        )
        if h
    ):
        assert time.monotonic() < deadline, "robots not online"
        time.sleep(0.05)
    yield t
    t.close()
    r.server.shutdown()
    r.server.server_close()


number = (
    st.floats() | st.integers() | st.sampled_from([1e308, -1e308, 1e306, 2**63, 10**400, 0, -0.0]) | st.text(max_size=4)
)
scalar = st.none() | st.booleans() | number | st.text(max_size=10)
anything = hostile_json(scalar, max_leaves=10)
pose = st.fixed_dictionaries({}, optional={"x": number, "y": number, "theta": number, "frame_id": scalar})
action = st.fixed_dictionaries(
    {"type": st.sampled_from([*ACTION_NAMES, "fly", ""]) | scalar},
    optional={
        "pose": pose | anything,
        "linear": number,
        "angular": number,
        "duration": number,
        "goal": st.text(max_size=8) | scalar,
        "station": scalar,
        "name": st.sampled_from(["custom", "x"]),
        "params": st.dictionaries(st.sampled_from(["n", "a", "params"]), anything, max_size=3) | anything,
    },
)
command = st.fixed_dictionaries(
    {
        "id": st.text(min_size=1, max_size=8),
        "robot_id": st.sampled_from(["r1", "sim-0", "other"]),
        "fleet": st.sampled_from(["f", "s"]),
        "action": action | anything,
    },
    optional={
        "schema_version": st.sampled_from(["1.0", "2.0"]),
        "issuer": scalar,
        "deadline": st.sampled_from(["2000-01-01T00:00:00Z", "2999-01-01T00:00:00Z", "now", ""]) | scalar,
        "timestamp": scalar,
        "extra": anything,
    },
)
real = st.floats(-1e4, 1e4) | st.floats(-1e4, 1e4) | number
plausible_action = st.one_of(
    st.fixed_dictionaries(
        {"type": st.just("move_to"), "pose": st.fixed_dictionaries({"x": real, "y": real}, optional={"theta": real})}
    ),
    st.fixed_dictionaries(
        {"type": st.just("velocity")},
        optional={"linear": real, "angular": real, "duration": st.floats(0.01, 5) | number},
    ),
    st.fixed_dictionaries({"type": st.sampled_from(["move_to_goal"]), "goal": st.text(max_size=8)}),
    st.fixed_dictionaries(
        {"type": st.sampled_from(["pause", "resume", "cancel", "dock"])}, optional={"station": st.text(max_size=5)}
    ),
    st.fixed_dictionaries(
        {"type": st.just("custom"), "name": st.just("custom")},
        optional={"params": st.dictionaries(st.sampled_from(["n", "a"]), anything, max_size=2)},
    ),
)


def plausible(robot: tuple[str, str]) -> st.SearchStrategy[bytes]:
    """A command for ``robot`` that is often valid, with hostile numbers and text mixed in."""
    return st.fixed_dictionaries(
        {
            "id": st.text(min_size=1, max_size=8),
            "fleet": st.just(robot[0]),
            "robot_id": st.just(robot[1]),
            "action": plausible_action,
        }
    ).map(lambda c: json.dumps(c).encode())


payloads = (
    command.map(lambda c: json.dumps(c).encode())  # json writes NaN and Infinity as such
    | anything.map(lambda v: json.dumps(v).encode())
    | st.binary(max_size=64)
)
ROBOTS = [("f", "r1"), ("s", "sim-0")]


@FUZZ
@given(
    robot=st.sampled_from(ROBOTS),
    data=st.data(),
    attachment=st.none() | st.text(max_size=20) | st.just('{"platform": "x", "token": 1}'),
)
def test_fuzz_command_payloads_on_the_bus_get_one_reply(
    target: Target, robot: tuple[str, str], data: st.DataObject, attachment: str | None
) -> None:
    payload = data.draw(st.integers(0, 2).flatmap(lambda i: payloads if i == 0 else plausible(robot)), "payload")
    sent = len(target.robot.received)
    [answer] = target.send(keys.cmd(*robot), payload, attachment)
    event(answer.status.value)
    assert answer.status is not CommandStatus.FAILED, answer.message  # a handler raised
    if answer.status is CommandStatus.REJECTED and len(target.robot.received) == sent:
        return
    for _, body in target.robot.received[sent:]:  # what reached the robot is finite JSON
        json.dumps(body, allow_nan=False)
