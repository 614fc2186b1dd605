"""Hostile input on the inbound path: garbage, truncated or bit-flipped CDR and NaN/Infinity never crash
the connector; each sample is counted once, and either published or rejected with a category."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.ros2.connector import Ros2Connector
from fleetmesh.connectors.ros2.inbound import TopicRoute
from fleetmesh.connectors.ros2.link import Sample
from fleetmesh.connectors.ros2.types import TypeRegistry, yaw_of
from fleetmesh.gateway.testing import running_gateway, wait_until

pytestmark = pytest.mark.timeout(180)

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
ODOM = "nav_msgs/msg/Odometry"
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


def odometry(x: float, y: float, z: float, v: float, w: float, frame: str) -> dict[str, Any]:
    return {
        "header": {"frame_id": frame},
        "pose": {"pose": {"position": {"x": x, "y": y}, "orientation": {"z": z, "w": 1.0}}},
        "twist": {"twist": {"linear": {"x": v}, "angular": {"z": w}}},
    }


@pytest.fixture
async def routes(gateway_yaml: Callable[..., str]) -> Any:
    """The connector's compiled routes of one nav2 robot (pose from odom), in a running gateway."""
    yaml = gateway_yaml(
        "      - {id: robot1, namespace: /robot1, profile: nav2, nav2: {pose_topic: odom}}\n"
        "      - {id: robot2, namespace: /robot2, topics: [{topic: odom, type: nav_msgs/msg/Odometry,"
        " telemetry: {odo: {speed: twist.twist.linear.x, x: pose.pose.position.x}}}]}"
    )
    async with running_gateway(yaml) as gw:
        connector = gw.connectors[0]
        assert isinstance(connector, Ros2Connector)
        await wait_until(lambda: len(connector.robots) == 2, message="the connector serving")
        by_id = {r.cfg.id: r for r in connector.robots.values()}
        yield {rid: next(t for t in r.topics if t.topic == "odom") for rid, r in by_id.items()}, gw


def _once(route: TopicRoute, payload: bytes) -> tuple[int, int, int]:
    c = route.robot.counters
    before = (c.received, c.normalized, sum(c.rejected.values()))
    route.handle(Sample("0/robot1/odom/x/y", payload, None))  # must not raise, whatever the bytes
    return c.received - before[0], c.normalized - before[1], sum(c.rejected.values()) - before[2]


async def test_garbage_bytes_are_counted_rejections(routes: Any) -> None:
    by_id, _ = routes
    route = by_id["robot1"]

    @FUZZ
    @given(st.binary(max_size=600))
    def garbage(payload: bytes) -> None:
        received, normalized, rejected = _once(route, payload)
        assert received == 1 and normalized + rejected == 1

    garbage()
    assert route.robot.counters.rejected["bad_cdr"] > 0


async def test_mutated_cdr_never_crashes(routes: Any, jazzy: TypeRegistry) -> None:
    by_id, _ = routes
    route = by_id["robot1"]
    valid = jazzy.encode(odometry(1.0, 2.0, 0.3, 0.1, 0.0, "odom"), ODOM)

    @FUZZ
    @given(
        st.integers(0, len(valid)), st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), max_size=8)
    )
    def mutated(cut: int, flips: list[tuple[int, int]]) -> None:
        data = bytearray(valid[:cut] if cut < len(valid) else valid)
        for pos, byte in flips:
            if pos < len(data):
                data[pos] = byte
        received, normalized, rejected = _once(route, bytes(data))
        assert received == 1 and normalized + rejected == 1

    mutated()


async def test_non_finite_values_are_rejected_not_published(routes: Any, jazzy: TypeRegistry) -> None:
    by_id, _ = routes

    @FUZZ
    @given(floats, floats, floats, floats, floats, st.text(max_size=20))
    def values(x: float, y: float, z: float, v: float, w: float, frame: str) -> None:
        payload = jazzy.encode(odometry(x, y, z, v, w, frame), ODOM)
        yaw = yaw_of({"x": 0.0, "y": 0.0, "z": z, "w": 1.0})
        # robot1 maps pose and velocity (yaw from the quaternion); robot2's telemetry reads the whole message
        expect = {
            "robot1": all(math.isfinite(f) for f in (x, y, yaw, v, w)),
            "robot2": all(math.isfinite(f) for f in (x, y, z, v, w)),
        }
        for rid, route in by_id.items():
            finite = expect[rid]
            c = route.robot.counters
            nf = c.rejected["non_finite"]
            received, normalized, rejected = _once(route, payload)
            assert received == 1 and normalized + rejected == 1
            if not finite:
                assert c.rejected["non_finite"] == nf + 1  # a clear rejection, never a null on the bus
            elif "\x00" not in frame:
                assert normalized == 1

    values()
    robot1 = by_id["robot1"].robot
    assert robot1.last_state is None or all(
        math.isfinite(f) for f in (robot1.last_state.pose.x, robot1.last_state.pose.y, robot1.last_state.pose.theta)
    )
