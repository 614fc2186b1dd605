"""RobotState and Presence as MassRobotics AMR Interop ``identityReport`` and ``statusReport`` messages.

Pure mapping plus the per-robot memory the egress needs (its UUID, the last
identity sent, the last location, when its last status report went out); no I/O.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from typing import Any

from fleetmesh.connectors.massrobotics.config import Identity, MassRoboticsEgressConfig
from fleetmesh.gateway.sdk import CompiledMapping, Selector, compile_mapping, merge_fields
from fleetmesh.schemas import OperationalState, Presence, PresenceStatus, RobotState

__all__ = ["NAMESPACE", "ReportEncoder", "datum_uuid", "quaternion", "robot_uuid", "status_report"]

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


def location(state: RobotState, cfg: MassRoboticsEgressConfig) -> dict[str, Any] | None:
    """Where the robot is: its site pose (planarDatum: the site) when registered, else its own pose
    (planarDatum: its map); None without a finite pose."""
    site = state.site_pose
    if site is not None and site.frame_id:
        pose, datum = site, datum_uuid("site", site.frame_id, cfg.planar_datums)
    elif state.pose is not None:
        pose = state.pose
        name = pose.frame_id or cfg.map_id
        datum = datum_uuid(f"map/{state.fleet}", name, cfg.planar_datums)
    else:
        return None
    if not _finite(pose.x, pose.y, pose.theta):
        return None
    return {"x": pose.x, "y": pose.y, "z": 0.0, "angle": quaternion(pose.theta), "planarDatum": datum}


def status_report(state: RobotState, cfg: MassRoboticsEgressConfig) -> dict[str, Any] | None:
    """The statusReport of a RobotState; None when it has no location (which the standard requires)."""
    where = location(state, cfg)
    if where is None:
        return None
    out: dict[str, Any] = {"uuid": robot_uuid(state.fleet, state.robot_id), "timestamp": _stamp(state.timestamp),
                           "operationalState": OPERATIONAL_STATES[state.operational_state], "location": where}
    v = state.velocity
    if v is not None and _finite(v.linear, v.angular):
        out["velocity"] = {"linear": v.linear, "angular": quaternion(v.angular)}
    if state.battery is not None and state.battery.percent is not None:
        out["batteryPercentage"] = state.battery.percent
    codes = list(dict.fromkeys(e.code for e in state.errors))
    if codes:
        out["errorCodes"] = codes
    return out


_CAMEL = {name: name.split("_")[0] + "".join(p.title() for p in name.split("_")[1:])
          for name in Identity.model_fields}


@dataclass
class _Robot:
    uuid: str
    made_of: tuple[str | None, str | None] | None = None
    """(vendor, model) the identity was made from."""
    identity: dict[str, Any] | None = None
    location: dict[str, Any] | None = None
    last_sent: float = -math.inf
    last_key: tuple[str, tuple[str, ...]] | None = None


class ReportEncoder:
    """Turns a platform's RobotStates and Presences into rows ``(identityReport|statusReport/<uuid>, JSON)``."""

    def __init__(self, cfg: MassRoboticsEgressConfig):
        self.cfg = cfg
        self.groups: list[tuple[Selector, Identity, CompiledMapping | None]] = [
            (Selector(g.robots), g, compile_mapping(g.mapping) if g.mapping is not None else None)
            for g in cfg.groups]
        self.robots: dict[tuple[str, str], _Robot] = {}
        self.counts: Counter[str] = Counter()

    def _robot(self, fleet: str, robot_id: str) -> _Robot:
        robot = self.robots.get((fleet, robot_id))
        if robot is None:
            robot = self.robots[(fleet, robot_id)] = _Robot(robot_uuid(fleet, robot_id))
        return robot

    def identity(self, state: RobotState) -> dict[str, Any]:
        """The identityReport fields (without uuid and timestamp) of a robot, from its state and the config."""
        fields: dict[str, Any] = {"manufacturer_name": state.vendor or state.fleet,
                                  "robot_model": state.model or "unknown",
                                  "robot_serial_number": state.robot_id,
                                  "base_robot_envelope": {"x": 1.0, "y": 1.0}}
        fields = merge_fields(fields, self.cfg.identity.model_dump(mode="json", exclude_none=True))
        for selector, group, mapping in self.groups:
            if selector.matches(state.fleet, state.robot_id):
                fields = merge_fields(fields, group.model_dump(mode="json", exclude_none=True,
                                                               include=set(Identity.model_fields)))
                if mapping is not None:
                    fields = merge_fields(fields, mapping(state.model_dump(mode="json"),
                                                          {"fleet": state.fleet, "robot_id": state.robot_id}))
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
                rows.append(self._row("identityReport", robot, {"uuid": robot.uuid,
                                                                "timestamp": _stamp(state.timestamp), **identity}))
        report = status_report(state, self.cfg)
        if report is None:
            self.counts["no_location"] += 1
            return rows
        robot.location = report["location"]
        key = (report["operationalState"], tuple(report.get("errorCodes", ())))
        now = time.monotonic()
        if key == robot.last_key and now - robot.last_sent < self.cfg.status_interval:
            self.counts["rate_limited"] += 1
            return rows
        robot.last_sent, robot.last_key = now, key
        rows.append(self._row("statusReport", robot, report))
        return rows

    def on_presence(self, presence: Presence) -> list[Row]:
        """An offline robot: a status report ``offline`` at its last location (none if it never had one)."""
        robot = self.robots.get((presence.fleet, presence.robot_id))
        if presence.status is not PresenceStatus.OFFLINE or robot is None or robot.location is None:
            return []
        robot.last_sent, robot.last_key = time.monotonic(), ("offline", ())
        return [self._row("statusReport", robot, {"uuid": robot.uuid, "timestamp": _stamp(presence.timestamp),
                                                  "operationalState": "offline", "location": robot.location})]

    def _row(self, kind: str, robot: _Robot, doc: dict[str, Any]) -> Row:
        self.counts[kind] += 1
        return f"{kind}/{robot.uuid}", json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
