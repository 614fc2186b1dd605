"""The built-in ``sim`` connector: simulated robots that drive loops and drain their batteries.

It runs the gateway's whole path (a vendor-shaped JSON document, the declared
mapping, validation, the bus) without any external robot, so it serves as the
example connector, the benchmark load and a test peer. Its vendor document::

    {"pos": {"x_mm": 1200.0, "y_mm": -300.0, "heading_deg": 90.0},
     "speed_mm_s": 500.0, "batt": 0.87, "status": "RUNNING", "job": "job-3"}

A robot drives its loop until it is sent somewhere: ``move_to`` and
``follow_route`` (waypoints with a pose) drive it straight from stop to stop at
``speed`` and reply when the last stop is reached (``failed`` when cancelled or
replaced by another move); it then stands ``IDLE`` there. ``init_position``
puts it at a pose. Named goals (``move_to_goal``, waypoints without a pose) are
refused: a sim robot knows no stations.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from typing import Any, Literal

from pydantic import Field, model_validator

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.lang.normalize import StateNormalizer
from fleetmesh.gateway.lang.targets import StateMapping
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import FollowRoute, InitPosition, MoveTo, Pose

__all__ = ["SIM_MAPPING", "SimConfig", "SimConnector", "SimRobot"]

SIM_MAPPING: dict[str, Any] = {
    "pose.x": {"path": "pos.x_mm", "unit": "mm"},
    "pose.y": {"path": "pos.y_mm", "unit": "mm"},
    "pose.theta": {"path": "pos.heading_deg", "unit": "deg"},
    "velocity.linear": {"path": "speed_mm_s", "unit": "mm/s"},
    "battery.percent": {"path": "batt", "unit": "fraction"},
    "battery.charging": {"path": "status", "map": {"CHARGING": True}, "default": False},
    "operational_state": {
        "path": "status",
        "map": {"RUNNING": "moving", "IDLE": "idle", "PAUSED": "paused", "CHARGING": "charging"},
        "default": "unknown",
    },
    "task_id": {"path": "job", "optional": True},
}
"""The default mapping from the sim's vendor document to RobotState."""


class SimConfig(ConnectorConfig):
    """Simulated robots."""

    type: Literal["sim"] = "sim"
    robots: int = Field(3, ge=1, le=100_000, description="How many robots.")
    prefix: str = Field("sim-", description="Robot ids are <prefix><n>.")
    rate: float = Field(2.0, gt=0, le=1000, description="State updates per second per robot.")
    speed: float = Field(1.0, gt=0, le=100, description="Driving speed of move_to and follow_route, m/s.")
    state: StateMapping = Field(
        default_factory=lambda: StateMapping.model_validate(SIM_MAPPING),
        description="Mapping from the vendor document to RobotState.",
    )

    @model_validator(mode="after")
    def _within_max_robots(self) -> SimConfig:
        if self.robots > self.max_robots:
            raise ValueError(f"robots {self.robots} is more than max_robots {self.max_robots}")
        # the last id is the longest: a prefix no robot id can start with is refused here, not at run
        keys.check_segment(f"{self.prefix}{self.robots - 1}", "robot id (prefix + number)")
        return self


class SimRobot:
    """One simulated robot's kinematics: a loop, or straight lines to the stops it was sent to."""

    def __init__(self, index: int, speed: float = 1.0):
        self.index = index
        self.radius = 2000.0 + 100.0 * (index % 10)
        self.phase = index * 0.7
        self.battery = 1.0 - (index % 7) * 0.05
        self.paused = False
        self.job: str | None = f"job-{index}"
        self.speed = speed * 1000.0
        self.looping = True
        self.x = self.y = self.heading = 0.0  # mm, mm, rad; used once the loop is left
        self.stops: deque[tuple[float, float, float]] = deque()
        self.arrived: asyncio.Future[tuple[CommandStatus, str]] | None = None
        self._t: float | None = None
        self.seq = 0
        """Documents made so far (``seq`` in each: a gap in what a consumer got is a lost message)."""

    def go(self, stops: list[Pose]) -> asyncio.Future[tuple[CommandStatus, str]]:
        """Drive to ``stops`` in order; the future settles when the last is reached or the move ends."""
        self._leave_loop()
        self.settle(CommandStatus.FAILED, "replaced by a new move")
        self.stops = deque((p.x * 1000.0, p.y * 1000.0, p.theta) for p in stops)
        self.arrived = asyncio.get_running_loop().create_future()
        return self.arrived

    def place(self, pose: Pose) -> None:
        """Put the robot at ``pose`` (it stops whatever it was driving)."""
        self._leave_loop()
        self.settle(CommandStatus.FAILED, "position re-initialised")
        self.stops.clear()
        self.x, self.y, self.heading = pose.x * 1000.0, pose.y * 1000.0, pose.theta

    def settle(self, status: CommandStatus, message: str) -> None:
        """End the current move with this outcome."""
        if self.arrived is not None and not self.arrived.done():
            self.arrived.set_result((status, message))
        self.arrived = None

    def _leave_loop(self) -> None:
        if self.looping and self._t is not None:
            self.x, self.y, self.heading = self._loop_pose(self._t)
        self.looping = False

    def _loop_pose(self, t: float) -> tuple[float, float, float]:
        angle = self.phase + (0.0 if self.paused else t * 0.25)
        return self.radius * math.cos(angle), self.radius * math.sin(angle), angle + math.pi / 2

    def _step(self, dt: float) -> bool:
        """Advance toward the next stop; whether the robot moved."""
        if self.paused or not self.stops:
            return False
        tx, ty, ttheta = self.stops[0]
        dx, dy = tx - self.x, ty - self.y
        dist = math.hypot(dx, dy)
        reach = self.speed * dt
        if dist <= reach:
            self.x, self.y, self.heading = tx, ty, ttheta
            self.stops.popleft()
            if not self.stops:
                self.settle(CommandStatus.SUCCEEDED, f"reached ({tx / 1000:g}, {ty / 1000:g})")
        else:
            self.x, self.y, self.heading = self.x + dx / dist * reach, self.y + dy / dist * reach, math.atan2(dy, dx)
        return True

    def document(self, t: float) -> dict[str, Any]:
        """The vendor document at time ``t``."""
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        self.seq += 1
        if self.looping:
            x, y, heading = self._loop_pose(t)
            moving = not self.paused
            speed = 0.0 if self.paused else self.radius * 0.25
            status = "PAUSED" if self.paused else "RUNNING"
        else:
            moving = self._step(dt)
            x, y, heading = self.x, self.y, self.heading
            speed = self.speed if moving else 0.0
            status = "PAUSED" if self.paused else "RUNNING" if moving else "IDLE"
        if moving:
            self.battery = max(0.05, self.battery - 0.00001)
        return {
            "pos": {"x_mm": x, "y_mm": y, "heading_deg": math.degrees(heading) % 360.0},
            "speed_mm_s": speed,
            "batt": self.battery,
            "status": status,
            "job": self.job,
            "seq": self.seq,
        }


class SimConnector(Connector[SimConfig]):
    """Publishes ``robots`` simulated robots at ``rate`` Hz; takes pause, resume and cancel."""

    type_name = "sim"
    protocol = "sim"
    Config = SimConfig
    supported_actions = ("move_to", "follow_route", "init_position", "pause", "resume", "cancel")
    """What handle_command takes (an egress's VDA 5050 factsheet lists these)."""

    def __init__(self, config: SimConfig):
        super().__init__(config)
        self.normalizer = StateNormalizer(config.state)
        self.sims: dict[str, SimRobot] = {}

    async def run(self, context: ConnectorContext) -> None:
        cfg = self.config
        handles = []
        for i in range(cfg.robots):
            rid = f"{cfg.prefix}{i}"
            self.sims.setdefault(rid, SimRobot(i, cfg.speed))
            handles.append((context.robot(rid), self.sims[rid]))
        period = 1.0 / cfg.rate
        start = time.monotonic()
        tick = 0
        while True:
            now = time.monotonic() - start
            for handle, sim in handles:
                handle.ingest(sim.document(now), state=self.normalizer)
            tick += 1
            await asyncio.sleep(max(0.0, start + tick * period - time.monotonic()))

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        sim = self.sims.get(robot.robot_id)
        action = command.action
        if sim is None:
            return reply(command, CommandStatus.UNREACHABLE, "unknown robot")
        if isinstance(action, MoveTo | FollowRoute):
            stops = [action.pose] if isinstance(action, MoveTo) else [w.pose for w in action.waypoints]
            if any(p is None for p in stops):
                return reply(command, CommandStatus.REJECTED, "sim robots know no named nodes: every stop needs a pose")
            status, message = await sim.go([p for p in stops if p is not None])
            return reply(command, status, message)
        if isinstance(action, InitPosition):
            sim.place(action.pose)
        elif action.type == "pause":
            sim.paused = True
        elif action.type == "resume":
            sim.paused = False
        elif action.type == "cancel":
            sim.job = None
            sim.stops.clear()
            sim.settle(CommandStatus.FAILED, "cancelled")
        else:
            return reply(command, CommandStatus.REJECTED, f"sim robots do not support {action.type!r}")
        return reply(command, CommandStatus.SUCCEEDED, f"{action.type} done")
