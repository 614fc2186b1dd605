"""Arbitrary RobotStates and Presences through the report mapping: every message is JSON that validates."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta, timezone
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from fleetmesh.connectors.massrobotics.config import MassRoboticsEgressConfig
from fleetmesh.connectors.massrobotics.report import ReportEncoder, robot_uuid
from fleetmesh.schemas import (
    Battery,
    Command,
    CommandReply,
    CommandStatus,
    MoveTo,
    OperationalState,
    Presence,
    PresenceStatus,
    RobotError,
    RobotState,
    Severity,
    Velocity,
)
from fleetmesh.schemas.models import FollowRoute, Pose, Waypoint

from .conftest import VALIDATORS, check

CFG = MassRoboticsEgressConfig(type="massrobotics", url="ws://127.0.0.1:1/", status_interval=0)

numbers = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(2**53), 2**53)
segment = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,30}", fullmatch=True)
text = st.text(max_size=40)
poses = st.builds(Pose, x=numbers, y=numbers, theta=numbers, frame_id=st.none() | text)
states = st.builds(
    RobotState,
    robot_id=segment,
    fleet=segment,
    vendor=st.none() | text,
    model=st.none() | text,
    timestamp=st.datetimes(
        min_value=datetime(1970, 1, 2),
        max_value=datetime(9998, 1, 1),
        timezones=st.sampled_from([UTC, *(timezone(timedelta(hours=h)) for h in (-12, -5, 14))]),
    ),
    pose=st.none() | poses,
    site_pose=st.none() | poses,
    velocity=st.none() | st.builds(Velocity, linear=numbers, lateral=numbers, angular=numbers),
    battery=st.none() | st.builds(Battery, percent=st.none() | st.floats(0, 100), charging=st.none() | st.booleans()),
    operational_state=st.sampled_from(OperationalState),
    errors=st.lists(st.builds(RobotError, code=text, severity=st.sampled_from(Severity), message=text), max_size=5),
)


@given(st.lists(states, min_size=1, max_size=5))
def test_every_report_of_arbitrary_states_validates(batch: list[RobotState]) -> None:
    encoder = ReportEncoder(CFG)
    for state in batch:
        rows = encoder.on_state(state)
        kinds = [topic.split("/")[0] for topic, _ in rows]
        assert kinds.count("statusReport") == (
            state.pose is not None or bool(state.site_pose and state.site_pose.frame_id)
        )
        for topic, payload in rows:
            message = json.loads(payload)
            check(message)
            assert topic.endswith(message["uuid"]) and message["uuid"] == robot_uuid(state.fleet, state.robot_id)
        offline = encoder.on_presence(
            Presence(robot_id=state.robot_id, fleet=state.fleet, status=PresenceStatus.OFFLINE)
        )
        assert len(offline) == (
            1 if kinds.count("statusReport") or encoder.robots[(state.fleet, state.robot_id)].location else 0
        )
        for _, payload in offline:
            check(json.loads(payload))
            assert json.loads(payload)["operationalState"] == "offline"


def test_the_schemas_at_hand() -> None:
    """Ours always; the standard's own as well when it is placed under ../shared/standards/massrobotics/."""
    from .conftest import OFFICIAL_SCHEMA

    assert set(VALIDATORS) == ({"own", "official"} if OFFICIAL_SCHEMA.is_file() else {"own"})
    bad = {
        "uuid": "not-a-uuid",
        "timestamp": "yesterday",
        "operationalState": "moving",
        "location": {"x": 0, "y": 0, "angle": {"x": 0, "y": 0, "z": 0, "w": 1}, "planarDatum": "x"},
    }
    assert not VALIDATORS["own"].is_valid(bad), "our schema checks the enum and the formats"


frames = st.none() | st.sampled_from(["map", "plant", "elsewhere"])
command_poses = st.builds(Pose, x=numbers, y=numbers, theta=numbers, frame_id=frames)
moves = st.builds(MoveTo, pose=command_poses) | st.builds(
    FollowRoute, waypoints=st.lists(st.builds(Waypoint, pose=command_poses), min_size=1, max_size=30)
)
outcomes = st.none() | st.sampled_from(CommandStatus)


@given(st.lists(st.tuples(states, moves, outcomes), min_size=1, max_size=5))
def test_every_report_of_arbitrary_moves_validates(batch: list[tuple[RobotState, Any, CommandStatus | None]]) -> None:
    """Moves with any numbers (huge, tiny, far apart), in any frame, ending or not: every report validates,
    destinations and path within the standard's 10 items."""
    encoder = ReportEncoder(CFG)
    for state, action, outcome in batch:
        command = Command(id="m", fleet=state.fleet, robot_id=state.robot_id, action=action)
        encoder.on_command(command, None)
        for _, payload in encoder.on_state(state):
            message = json.loads(payload)
            check(message)
            if "destinations" in message:
                assert 1 <= len(message["destinations"]) <= 10 and 1 <= len(message["path"]) <= 10
        if outcome is not None:
            encoder.on_command(command, CommandReply(id="m", status=outcome))
            if outcome is not CommandStatus.ACCEPTED:
                assert encoder.robots[(state.fleet, state.robot_id)].plan is None, "the move ended"


def test_moves_to_robots_never_seen_keep_nothing() -> None:
    """A platform allowed to command a fleet sent moves to ever new robot ids (relayed, unreachable): the
    encoder kept a robot for each, without end. A robot is now kept from its first state only; a move to
    one already seen is tracked as before."""
    encoder = ReportEncoder(CFG)
    move = MoveTo(pose=Pose(x=1.0, y=2.0))
    for i in range(1000):
        ghost = Command(id=f"g{i}", fleet="a", robot_id=f"ghost-{i}", action=move)
        encoder.on_command(ghost, None)
        encoder.on_command(ghost, CommandReply(id=f"g{i}", status=CommandStatus.UNREACHABLE))
    assert encoder.robots == {}
    state = RobotState(robot_id="r1", fleet="a", pose=Pose(x=0.0, y=0.0), operational_state=OperationalState.IDLE)
    encoder.on_state(state)
    encoder.on_command(Command(id="m", fleet="a", robot_id="r1", action=move), None)
    assert encoder.robots[("a", "r1")].plan is not None
