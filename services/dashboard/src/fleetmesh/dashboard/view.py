"""What the dashboard shows, fed by bus messages: robots, site poses, trails, telemetry, maps, replies, counters.

:class:`FleetView` takes raw :class:`~fleetmesh.gateway.infra.bus.Message` samples (its ``on_*`` methods
are bus handlers), validates each against the schema, keeps only the robots its platform may read,
and answers :meth:`FleetView.snapshot` (the JSON the page polls) and :meth:`FleetView.site_map`
(the site grid). A robot is drawn only at the ``site_pose`` its gateway put in its RobotState for
this site: nothing is computed or guessed here; every other robot is listed with the reason.
"""

from __future__ import annotations

import base64
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ValidationError

from fleetmesh.dashboard.sitemap import SiteGrid, compose
from fleetmesh.gateway.sdk import Message, RateLimitedLog, RobotTable, keys, registration_fault
from fleetmesh.schemas import (
    CommandReply,
    OccupancyGrid,
    Presence,
    RegistrationStatus,
    RobotState,
    SiteRegistration,
    Telemetry,
    Transform2D,
)

__all__ = ["FleetView"]

log = logging.getLogger(__name__)

TRAIL_POINTS = 300
"""Site poses kept per robot for its trail."""
TRAIL_STEP = 0.05
"""Metres a robot moves before its trail gets a new point."""
REPLIES = 50
"""Command replies kept for the page."""

Robot = tuple[str, str]


def _drawn(grid: OccupancyGrid) -> tuple[Any, ...]:
    """What of a map its picture depends on (not its timestamp)."""
    return grid.map_id, grid.resolution, grid.origin, grid.width, grid.height, grid.data


def _placing(reg: SiteRegistration) -> tuple[Any, ...]:
    """What of a registration the site map depends on (see :meth:`FleetView.layers`)."""
    return reg.status, reg.transform, reg.map_id


class FleetView:
    """The dashboard's picture of the bus for one site, as one platform may read it."""

    def __init__(
        self,
        site: str,
        map_key: str | None = None,
        may_read: Callable[[str, str], bool] | None = None,
        log_interval: float = 10.0,
    ):
        self.site = site
        self.map_key = map_key
        self.may_read = may_read or (lambda fleet, robot_id: True)
        self.table = RobotTable()
        self.telemetry: dict[tuple[str, str, str], Telemetry] = {}
        self.registrations: dict[Robot, SiteRegistration] = {}
        self.robot_maps: dict[Robot, OccupancyGrid] = {}
        self.background: OccupancyGrid | None = None
        self.trails: dict[Robot, deque[list[float]]] = {}
        self.replies: deque[dict[str, Any]] = deque(maxlen=REPLIES)
        self.rejected: dict[str, int] = {}
        self.map_version = 0
        self._grid: tuple[int, SiteGrid | None] | None = None
        self._ratelog = RateLimitedLog(log, log_interval)

    # ------------------------------------------------------------------ bus handlers

    def _decode(self, msg: Message, cls: type[Any], kind: str) -> Any:
        if msg.deleted:
            return None
        try:
            return cls.model_validate_json(msg.payload)
        except (ValidationError, ValueError) as exc:
            self.rejected[kind] = self.rejected.get(kind, 0) + 1
            self._ratelog.warning(
                f"bad {kind}",
                "ignoring an undecodable %s at %.200s: %s (%d so far)",
                kind,
                msg.key,
                " ".join(str(exc).split())[:200],  # one line, as pydantic's errors are not
                self.rejected[kind],
            )
            return None

    def _ours(self, msg: Message, model: BaseModel, fleet: str, robot_id: str, kind: str) -> bool:
        """Whether a robot message sits at its own key and is one the platform may read."""
        parsed = keys.parse_robot_key(msg.key)
        if parsed is None or (parsed.fleet, parsed.robot_id) != (fleet, robot_id):
            self.rejected[kind] = self.rejected.get(kind, 0) + 1
            self._ratelog.warning(
                f"misplaced {kind}", "ignoring a %s for %s/%s at %.200s", kind, fleet, robot_id, msg.key
            )
            return False
        return self.may_read(fleet, robot_id)

    def on_state(self, msg: Message) -> None:
        state: RobotState | None = self._decode(msg, RobotState, "state")
        if state is None or not self._ours(msg, state, state.fleet, state.robot_id, "state"):
            return
        self.table.on_state(state)
        robot = (state.fleet, state.robot_id)
        pose = self.site_pose(state)
        if pose is None:
            self.trails.pop(robot, None)
            return
        trail = self.trails.setdefault(robot, deque(maxlen=TRAIL_POINTS))
        if not trail or math.hypot(pose[0] - trail[-1][0], pose[1] - trail[-1][1]) >= TRAIL_STEP:
            trail.append([round(pose[0], 3), round(pose[1], 3)])  # as the page gets it: once, not every poll

    def on_presence(self, msg: Message) -> None:
        p: Presence | None = self._decode(msg, Presence, "presence")
        if p is not None and self._ours(msg, p, p.fleet, p.robot_id, "presence"):
            self.table.on_presence(p)

    def on_alive(self, key: str, alive: bool) -> None:
        parsed = keys.parse_robot_key(key)
        if parsed is not None and self.may_read(parsed.fleet, parsed.robot_id):
            self.table.on_alive(key, alive)

    def on_telemetry(self, msg: Message) -> None:
        t: Telemetry | None = self._decode(msg, Telemetry, "telemetry")
        if t is not None and self._ours(msg, t, t.fleet, t.robot_id, "telemetry"):
            self.telemetry[(t.fleet, t.robot_id, t.name)] = t

    def on_robot_map(self, msg: Message) -> None:
        grid: OccupancyGrid | None = self._decode(msg, OccupancyGrid, "map")
        parsed = keys.parse_robot_key(msg.key)
        if grid is None or parsed is None or not self.may_read(parsed.fleet, parsed.robot_id):
            return
        robot = (parsed.fleet, parsed.robot_id)
        held = self.robot_maps.get(robot)
        self.robot_maps[robot] = grid
        if held is None or _drawn(held) != _drawn(grid):  # a map republished as it was changes no picture
            self.map_version += 1

    def on_registration(self, msg: Message) -> None:
        reg: SiteRegistration | None = self._decode(msg, SiteRegistration, "registration")
        if reg is None or reg.site != self.site:
            return
        fault = registration_fault(reg, msg.key)  # the gateway's own checks (gateway.infra.site)
        if fault is not None and fault[0] != "key":  # a sample at another robot's key is not counted
            self.rejected["registration"] = self.rejected.get("registration", 0) + 1
        if fault is not None or not self.may_read(reg.fleet, reg.robot_id):
            return
        held = self.registrations.get((reg.fleet, reg.robot_id))
        if held is not None and held.timestamp > reg.timestamp:
            return
        self.registrations[(reg.fleet, reg.robot_id)] = reg
        if held is None or _placing(held) != _placing(reg):  # the service republishes every registration
            self.map_version += 1

    def on_background(self, msg: Message) -> None:
        grid: OccupancyGrid | None = self._decode(msg, OccupancyGrid, "map")
        if grid is not None:
            self.background = grid
            self.map_version += 1

    def on_stats(self, stats: Any) -> None:
        if not isinstance(stats, dict) or not self.table.on_stats(stats):
            self.rejected["stats"] = self.rejected.get("stats", 0) + 1
            self._ratelog.warning(
                "bad stats", "ignoring a gateway's stats that do not render (%d so far)", self.rejected["stats"]
            )

    def on_reply(self, record: dict[str, Any], reply: CommandReply | None) -> None:
        """Record a command sent (``reply`` None) or its reply."""
        if reply is not None:
            record.update(status=reply.status.value, message=reply.message[:300], replied=time.time())
        elif record not in self.replies:
            self.replies.appendleft(record)

    # ------------------------------------------------------------------ reading

    def site_pose(self, state: RobotState) -> tuple[float, float, float] | None:
        """The robot's pose in this site, as its gateway published it; None when it has none (or not finite)."""
        p = state.site_pose
        if p is None or p.frame_id != self.site or not all(math.isfinite(v) for v in (p.x, p.y, p.theta)):
            return None
        return p.x, p.y, p.theta

    def why_unplaced(self, robot: Robot, state: RobotState | None) -> str:
        """Why a robot has no site pose here, in words."""
        reg = self.registrations.get(robot)
        if state is None:
            return "no state yet"
        if state.site_pose is not None and state.site_pose.frame_id != self.site:
            return f"its site pose is in {state.site_pose.frame_id!r}, not {self.site!r}"
        if reg is None:
            return f"no registration in site {self.site!r} yet"
        if reg.status == RegistrationStatus.UNREGISTERED:
            return f"unregistered: {reg.reason or 'no verified transform'}"
        if state.pose is None:
            return "its state has no pose"
        return "registered; its gateway adds no site pose yet"

    def layers(self) -> list[tuple[OccupancyGrid, Transform2D]]:
        """What the site map is made of: the background map, else every registered robot's own map."""
        if self.map_key is not None:
            return [(self.background, Transform2D())] if self.background is not None else []
        out = []
        for robot, grid in sorted(self.robot_maps.items()):
            reg = self.registrations.get(robot)
            if reg is None or reg.status != RegistrationStatus.REGISTERED or reg.transform is None:
                continue
            if reg.map_id is not None and reg.map_id != grid.map_id:
                continue  # the robot has moved on to a map this transform does not hold for
            out.append((grid, reg.transform))
        return out

    def site_map(self) -> SiteGrid | None:
        """The site grid as last composed (see :meth:`stale` and :meth:`compose`)."""
        return self._grid[1] if self._grid is not None else None

    def stale(self) -> bool:
        """Whether a map or registration changed since the site grid was last composed."""
        return self._grid is None or self._grid[0] != self.map_version

    def compose(self) -> Callable[[], None]:
        """Take what the site grid is made of now; the returned call composes it (in a worker thread, as
        it may take a while for big maps) and keeps the result."""
        version, layers = self.map_version, self.layers()

        def left_out(grid: OccupancyGrid, why: str) -> None:
            self.rejected["map_layer"] = self.rejected.get("map_layer", 0) + 1
            self._ratelog.warning("map layer", "leaving a map out of the site map: %.300s", why)

        def run() -> None:
            try:
                grid = compose(layers, left_out=left_out)
            except Exception:  # a bug: the map as it was stays, and this version is not tried again
                self._grid = (version, self.site_map())
                raise
            self._grid = (version, grid)

        return run

    def map_json(self) -> dict[str, Any]:
        """The site grid for the page: size, resolution, origin, cells (int8, base64); ``cells`` null when none."""
        grid = self.site_map()
        if grid is None:
            return {"version": self.map_version, "cells": None}
        return {
            "version": self.map_version,
            "width": grid.width,
            "height": grid.height,
            "resolution": grid.resolution,
            "origin": {"x": grid.origin_x, "y": grid.origin_y},
            "cells": base64.b64encode(grid.cells.tobytes()).decode("ascii"),
        }

    def robots(self, may_command: Callable[[str, str], bool]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """Placed robots (with site pose, trail, state) and the others (with the reason)."""
        rows = {
            (r[0], r[1]): dict(zip(RobotTable.HEADER, (c.strip() for c in r), strict=True)) for r in self.table.rows()
        }
        placed, unplaced = [], []
        for robot, row in rows.items():
            state = self.table.states.get(robot)
            pose = self.site_pose(state) if state is not None else None
            entry: dict[str, Any] = {
                "fleet": robot[0],
                "robot_id": robot[1],
                "row": row,
                "online": row["PRESENCE"] == "online",
                "state": state.operational_state.value if state else "unknown",
                "commandable": may_command(*robot),
            }
            if pose is None:
                entry["reason"] = self.why_unplaced(robot, state)
                unplaced.append(entry)
                continue
            entry["site_pose"] = {"x": pose[0], "y": pose[1], "theta": pose[2]}
            entry["trail"] = list(self.trails.get(robot, ()))
            placed.append(entry)
        return placed, unplaced

    def telemetry_lines(self) -> list[str]:
        """One line per telemetry stream: ``fleet/robot name: reading value unit, ...``."""
        lines = []
        for (fleet, rid, name), t in sorted(self.telemetry.items()):
            values = ", ".join(
                f"{r.name} {r.value:g}{(' ' + r.unit) if r.unit else ''}"
                if isinstance(r.value, int | float) and not isinstance(r.value, bool)
                else f"{r.name} {r.value}"
                for r in t.readings
            )
            lines.append(f"{fleet}/{rid} {name}: {values}")
        return lines

    def snapshot(self, may_command: Callable[[str, str], bool]) -> dict[str, Any]:
        """Everything the page shows but the map cells."""
        placed, unplaced = self.robots(may_command)
        grid = self.site_map()
        return {
            "site": self.site,
            "header": list(RobotTable.HEADER),
            "robots": placed,
            "unregistered": unplaced,
            "telemetry": self.telemetry_lines(),
            "replies": list(self.replies),
            "counters": self.table.render_stats(),
            "rejected": dict(self.rejected),
            "map": None
            if grid is None
            else {
                "version": self.map_version,
                "width": grid.width,
                "height": grid.height,
                "resolution": grid.resolution,
                "origin": {"x": grid.origin_x, "y": grid.origin_y},
                "source": self.map_key or "registered robot maps",
                "layers": len(self.layers()),
            },
        }
