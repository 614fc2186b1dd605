"""RobotState and Presence as MassRobotics AMR Interop ``identityReport`` and ``statusReport`` messages.

Pure mapping plus the per-robot memory the egress needs (its UUID, the last
identity sent, the last location, when its last status report went out, the
stops of the move it was sent on); no I/O.

``destinations`` and ``path`` come from the commands the gateway carried to the
robot (``move_to``: one stop, ``follow_route``: its stops with a pose): the
stops not reached yet (at most 10, the standard's limit) with the predicted
time of arrival, and the short-term path, where the robot will be each second
of the next ~10 s if it drives straight from stop to stop. Both assume its
current speed (its ``maxSpeed`` when it stands, else 1 m/s); a stop counts as
reached within ``arrival_radius``. The move's outcome (succeeded, failed,
cancelled, refused) ends them, as does a ``cancel`` or ``init_position``.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from fleetmesh.connectors.massrobotics.config import Identity, MassRoboticsEgressConfig
from fleetmesh.gateway.sdk import CompiledMapping, Selector, compile_mapping, merge_fields
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    OperationalState,
    Pose,
    Presence,
    PresenceStatus,
    RobotState,
)
from fleetmesh.schemas.models import FollowRoute, MoveTo

__all__ = ["NAMESPACE", "Plan", "ReportEncoder", "datum_uuid", "predicted", "quaternion", "robot_uuid", "status_report"]

NAMESPACE = uuid.UUID("1bc99927-8986-4109-92cb-78f67a84a84d")
"""fleetmesh's UUID namespace for MassRobotics ids (uuid5): the same robot has the same UUID on every gateway."""

Row = tuple[str, bytes]

OPERATIONAL_STATES: dict[OperationalState, str] = {
    OperationalState.IDLE: "idle",
    OperationalState.MOVING: "navigating",
    OperationalState.DOCKING: "navigating",
    OperationalState.CHARGING: "charging",
    OperationalState.PAUSED: "waiting",
    OperationalState.WAITING: "waiting",
    OperationalState.MANUAL: "manualOveride",  # sic: the standard's spelling
    OperationalState.ERROR: "disabled",
    OperationalState.EMERGENCY_STOP: "disabled",
    OperationalState.OFFLINE: "offline",
    OperationalState.UNKNOWN: "disabled",  # the standard has no "unknown": not available for work
}
"""Our operational states to the standard's enum (a total map: every state has one)."""


def robot_uuid(fleet: str, robot_id: str) -> str:
    """The robot's ``uuid`` (RFC 4122 version 5 of ``robot/<fleet>/<robot>``)."""
    return str(uuid.uuid5(NAMESPACE, f"robot/{fleet}/{robot_id}"))


def datum_uuid(kind: str, name: str, overrides: dict[str, uuid.UUID]) -> str:
    """The ``planarDatum`` of a site (``kind`` site) or a map (``kind`` map/<fleet>): configured, else derived."""
    given = overrides.get(name)
    return str(given) if given is not None else str(uuid.uuid5(NAMESPACE, f"{kind}/{name}"))


def quaternion(yaw: float) -> dict[str, float]:
    """A rotation of ``yaw`` radians about z as the standard's quaternion."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def _stamp(moment: Any) -> str:
    return str(moment.isoformat()).replace("+00:00", "Z")


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def frames(state: RobotState, cfg: MassRoboticsEgressConfig) -> dict[str | None, tuple[Pose, str]]:
    """The robot's finite poses by frame name, with their planarDatum: its own (also under None: a command
    pose that names no frame is in the robot's own frame), and its site pose when registered."""
    out: dict[str | None, tuple[Pose, str]] = {}
    pose = state.pose
    if pose is not None and _finite(pose.x, pose.y, pose.theta):
        name = pose.frame_id or cfg.map_id
        out[name] = out[None] = (pose, datum_uuid(f"map/{state.fleet}", name, cfg.planar_datums))
    site = state.site_pose
    if site is not None and site.frame_id and _finite(site.x, site.y, site.theta):
        out[site.frame_id] = (site, datum_uuid("site", site.frame_id, cfg.planar_datums))
    return out


def location(state: RobotState, cfg: MassRoboticsEgressConfig) -> dict[str, Any] | None:
    """Where the robot is: its site pose (planarDatum: the site) when registered, else its own pose
    (planarDatum: its map); None without a finite pose."""
    site = state.site_pose
    if site is not None and site.frame_id:
        if not _finite(site.x, site.y, site.theta):
            return None
        pose, datum = site, datum_uuid("site", site.frame_id, cfg.planar_datums)
    elif None in (known := frames(state, cfg)):
        pose, datum = known[None]
    else:
        return None
    return {"x": pose.x, "y": pose.y, "z": 0.0, "angle": quaternion(pose.theta), "planarDatum": datum}


PATH_HORIZON = 10
"""Seconds of short-term path, one point a second (the standard: "~10 sec", at most 10 items)."""
MAX_DESTINATIONS = 10
"""The standard's limit of ``destinations``."""


@dataclass
class Plan:
    """The stops of the move a robot was sent on, not reached yet, and the command that sent it."""

    command: Command
    stops: list[Pose]


def plan_of(command: Command) -> Plan | None:
    """The stops of a move command (a stop without a pose or with a non-finite one is left out)."""
    action = command.action
    if isinstance(action, MoveTo):
        poses: list[Pose | None] = [action.pose]
    elif isinstance(action, FollowRoute):
        poses = [w.pose for w in action.waypoints]
    else:
        return None
    return Plan(command, [p for p in poses if p is not None and _finite(p.x, p.y, p.theta)])


def _point(moment: datetime, x: float, y: float, yaw: float, datum: str | None) -> dict[str, Any]:
    out: dict[str, Any] = {"timestamp": _stamp(moment), "x": x, "y": y, "z": 0.0, "angle": quaternion(yaw)}
    if datum is not None:
        out["planarDatumUUID"] = datum
    return out


MAX_ETA = 1e6
"""Seconds past which no arrival is predicted (a stop further than that is left out, with what follows)."""


def _later(start: datetime, seconds: float) -> datetime | None:
    try:
        return start + timedelta(seconds=seconds) if seconds <= MAX_ETA else None
    except OverflowError:  # a state stamped at the end of the calendar
        return None


def predicted(
    state: RobotState, stops: list[Pose], cfg: MassRoboticsEgressConfig, speed: float, reported_datum: str
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``destinations`` and ``path`` of a robot with these stops ahead at ``speed`` m/s (see the module
    docstring). Stops in a frame the robot has no pose in, and one where it stands already, are left out.
    ``reported_datum``: the planarDatum of its reported location (a point in another datum names its own)."""
    known = frames(state, cfg)
    destinations: list[dict[str, Any]] = []
    path: list[dict[str, Any]] = []
    x = y = travelled = 0.0
    datum: str | None = None
    tick = 1
    end: dict[str, Any] | None = None
    for stop in stops:
        if stop.frame_id not in known:
            continue
        robot_pose, stop_datum = known[stop.frame_id]
        if stop_datum != datum:  # the first stop, or another frame: from where the robot is in that one
            x, y, datum = robot_pose.x, robot_pose.y, stop_datum
        named = None if datum == reported_datum else datum
        length = math.hypot(stop.x - x, stop.y - y)
        if length == 0:
            continue
        arrival = _later(state.timestamp, (travelled + length) / speed) if math.isfinite(length) else None
        if arrival is None:
            break
        heading = math.atan2(stop.y - y, stop.x - x)
        while len(path) < PATH_HORIZON and tick * speed < travelled + length:
            along = (tick * speed - travelled) / length
            moment = _later(state.timestamp, tick)
            if moment is None:  # never: it is before the arrival, which is in the calendar
                break
            path.append(_point(moment, x + (stop.x - x) * along, y + (stop.y - y) * along, heading, named))
            tick += 1
        travelled += length
        end = _point(arrival, stop.x, stop.y, stop.theta, named)
        if len(destinations) < MAX_DESTINATIONS:
            destinations.append(end)
        x, y = stop.x, stop.y
    if end is not None and len(path) < PATH_HORIZON:  # it gets there within the horizon: the path ends there
        path.append(end)
    return destinations, path


def status_report(state: RobotState, cfg: MassRoboticsEgressConfig) -> dict[str, Any] | None:
    """The statusReport of a RobotState; None when it has no location (which the standard requires)."""
    where = location(state, cfg)
    if where is None:
        return None
    out: dict[str, Any] = {
        "uuid": robot_uuid(state.fleet, state.robot_id),
        "timestamp": _stamp(state.timestamp),
        "operationalState": OPERATIONAL_STATES[state.operational_state],
        "location": where,
    }
    v = state.velocity
    if v is not None and _finite(v.linear, v.angular):
        out["velocity"] = {"linear": v.linear, "angular": quaternion(v.angular)}
    if state.battery is not None and state.battery.percent is not None:
        out["batteryPercentage"] = state.battery.percent
    codes = list(dict.fromkeys(e.code for e in state.errors))
    if codes:
        out["errorCodes"] = codes
    return out


_CAMEL = {name: name.split("_")[0] + "".join(p.title() for p in name.split("_")[1:]) for name in Identity.model_fields}


@dataclass
class _Robot:
    uuid: str
    made_of: tuple[str | None, str | None] | None = None
    """(vendor, model) the identity was made from."""
    identity: dict[str, Any] | None = None
    location: dict[str, Any] | None = None
    last_sent: float = -math.inf
    last_key: tuple[Any, ...] | None = None
    plan: Plan | None = None
    """The move it was sent on, while its stops are not all reached."""


class ReportEncoder:
    """Turns a platform's RobotStates and Presences into rows ``(identityReport|statusReport/<uuid>, JSON)``."""

    def __init__(self, cfg: MassRoboticsEgressConfig):
        self.cfg = cfg
        self.groups: list[tuple[Selector, Identity, CompiledMapping | None]] = [
            (Selector(g.robots), g, compile_mapping(g.mapping) if g.mapping is not None else None) for g in cfg.groups
        ]
        self.robots: dict[tuple[str, str], _Robot] = {}
        self.counts: Counter[str] = Counter()

    def _robot(self, fleet: str, robot_id: str) -> _Robot:
        robot = self.robots.get((fleet, robot_id))
        if robot is None:
            robot = self.robots[(fleet, robot_id)] = _Robot(robot_uuid(fleet, robot_id))
        return robot

    def identity(self, state: RobotState) -> dict[str, Any]:
        """The identityReport fields (without uuid and timestamp) of a robot, from its state and the config."""
        fields: dict[str, Any] = {
            "manufacturer_name": state.vendor or state.fleet,
            "robot_model": state.model or "unknown",
            "robot_serial_number": state.robot_id,
            "base_robot_envelope": {"x": 1.0, "y": 1.0},
        }
        fields = merge_fields(fields, self.cfg.identity.model_dump(mode="json", exclude_none=True))
        for selector, group, mapping in self.groups:
            if selector.matches(state.fleet, state.robot_id):
                fields = merge_fields(
                    fields, group.model_dump(mode="json", exclude_none=True, include=set(Identity.model_fields))
                )
                if mapping is not None:
                    fields = merge_fields(
                        fields,
                        mapping(state.model_dump(mode="json"), {"fleet": state.fleet, "robot_id": state.robot_id}),
                    )
                break
        checked = Identity.model_validate(fields)  # what a mapping made is checked like the config
        return {_CAMEL[k]: v for k, v in checked.model_dump(mode="json", exclude_none=True).items()}

    def on_state(self, state: RobotState) -> list[Row]:
        """Rows for one RobotState: its identity when new or changed, its status unless rate-limited."""
        robot = self._robot(state.fleet, state.robot_id)
        rows: list[Row] = []
        if robot.made_of != (state.vendor, state.model):
            identity = self.identity(state)
            robot.made_of = (state.vendor, state.model)
            if identity != robot.identity:
                robot.identity = identity
                rows.append(
                    self._row(
                        "identityReport", robot, {"uuid": robot.uuid, "timestamp": _stamp(state.timestamp), **identity}
                    )
                )
        report = status_report(state, self.cfg)
        if report is None:
            self.counts["no_location"] += 1
            return rows
        robot.location = report["location"]
        ahead = self._ahead(robot, state, report)
        key = (report["operationalState"], tuple(report.get("errorCodes", ())), ahead)
        now = time.monotonic()
        if key == robot.last_key and now - robot.last_sent < self.cfg.status_interval:
            self.counts["rate_limited"] += 1
            return rows
        robot.last_sent, robot.last_key = now, key
        rows.append(self._row("statusReport", robot, report))
        return rows

    def _ahead(self, robot: _Robot, state: RobotState, report: dict[str, Any]) -> int:
        """Drop the stops the robot reached, add ``destinations`` and ``path`` to ``report``; how many stops
        are ahead (a stop reached is a change: its report is not held back)."""
        plan = robot.plan
        if plan is None:
            return 0
        known = frames(state, self.cfg)
        radius = self.cfg.arrival_radius
        while (
            plan.stops
            and (here := known.get(plan.stops[0].frame_id)) is not None
            and math.hypot(plan.stops[0].x - here[0].x, plan.stops[0].y - here[0].y) <= radius
        ):
            plan.stops.pop(0)
        if not plan.stops:
            return 0
        v = state.velocity
        speed = (
            v.linear
            if v is not None and math.isfinite(v.linear) and v.linear > 0.05
            else (robot.identity or {}).get("maxSpeed") or 1.0
        )
        destinations, path = predicted(state, plan.stops, self.cfg, speed, report["location"]["planarDatum"])
        if destinations:
            report["destinations"] = destinations
            report["path"] = path
        return len(plan.stops)

    def on_command(self, command: Command, result: CommandReply | None) -> None:
        """A command to a robot: a move sets its stops (``result`` None: on its way), its outcome or a
        successful cancel or init_position ends them (an ``accepted`` move is still under way). A robot
        with no state yet is not tracked: moves to ever new robot ids (relayed, unreachable) kept one each."""
        robot = self.robots.get((command.fleet, command.robot_id))
        if robot is None:
            return
        if result is None:
            plan = plan_of(command)
            if plan is not None:  # a new move replaces the last (one with no pose we can place: unknown stops)
                robot.plan = plan if plan.stops else None
                self.counts["moves"] += 1
            return
        current = robot.plan
        move_ended = current is not None and current.command is command and result.status is not CommandStatus.ACCEPTED
        stopped = command.action.type in ("cancel", "init_position") and result.status is CommandStatus.SUCCEEDED
        if move_ended or stopped:
            robot.plan = None

    def on_presence(self, presence: Presence) -> list[Row]:
        """An offline robot: a status report ``offline`` at its last location (none if it never had one)."""
        robot = self.robots.get((presence.fleet, presence.robot_id))
        if presence.status is not PresenceStatus.OFFLINE or robot is None or robot.location is None:
            return []
        robot.last_sent, robot.last_key = time.monotonic(), ("offline", ())
        return [
            self._row(
                "statusReport",
                robot,
                {
                    "uuid": robot.uuid,
                    "timestamp": _stamp(presence.timestamp),
                    "operationalState": "offline",
                    "location": robot.location,
                },
            )
        ]

    def _row(self, kind: str, robot: _Robot, doc: dict[str, Any]) -> Row:
        self.counts[kind] += 1
        return f"{kind}/{robot.uuid}", json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
