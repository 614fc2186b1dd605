"""The built-in ``sim`` connector: simulated robots that drive loops and drain their batteries.

It runs the gateway's whole path (a vendor-shaped JSON document, the declared
mapping, validation, the bus) without any external robot, so it serves as the
example connector, the benchmark load and a test peer. Its vendor document::

    {"pos": {"x_mm": 1200.0, "y_mm": -300.0, "heading_deg": 90.0},
     "speed_mm_s": 500.0, "batt": 0.87, "status": "RUNNING", "job": "job-3"}
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Literal

from pydantic import Field, model_validator

from fleetmesh.gateway.config import ConnectorConfig
from fleetmesh.gateway.connector import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.mapping import MappingSpec
from fleetmesh.gateway.normalize import StateNormalizer
from fleetmesh.schemas import Command, CommandReply, CommandStatus

__all__ = ["SIM_MAPPING", "SimConfig", "SimConnector", "SimRobot"]

SIM_MAPPING: dict[str, Any] = {
    "pose.x": {"path": "pos.x_mm", "unit": "mm"},
    "pose.y": {"path": "pos.y_mm", "unit": "mm"},
    "pose.theta": {"path": "pos.heading_deg", "unit": "deg"},
    "velocity.linear": {"path": "speed_mm_s", "unit": "mm/s"},
    "battery.percent": {"path": "batt", "unit": "fraction"},
    "battery.charging": {"path": "status", "map": {"CHARGING": True}, "default": False},
    "operational_state": {"path": "status", "map": {"RUNNING": "moving", "IDLE": "idle", "PAUSED": "paused",
                                                    "CHARGING": "charging"}, "default": "unknown"},
    "task_id": {"path": "job", "optional": True},
}
"""The default mapping from the sim's vendor document to RobotState."""


class SimConfig(ConnectorConfig):
    """Simulated robots."""

    type: Literal["sim"] = "sim"
    robots: int = Field(3, ge=1, le=100_000, description="How many robots.")
    prefix: str = Field("sim-", description="Robot ids are <prefix><n>.")
    rate: float = Field(2.0, gt=0, le=1000, description="State updates per second per robot.")
    state: MappingSpec = Field(default_factory=lambda: MappingSpec.model_validate(SIM_MAPPING),
                               description="Mapping from the vendor document to RobotState.")

    @model_validator(mode="after")
    def _within_max_robots(self) -> SimConfig:
        if self.robots > self.max_robots:
            raise ValueError(f"robots {self.robots} is more than max_robots {self.max_robots}")
        return self


class SimRobot:
    """One simulated robot's kinematics."""

    def __init__(self, index: int):
        self.index = index
        self.radius = 2000.0 + 100.0 * (index % 10)
        self.phase = index * 0.7
        self.battery = 1.0 - (index % 7) * 0.05
        self.paused = False
        self.job: str | None = f"job-{index}"

    def document(self, t: float) -> dict[str, Any]:
        """The vendor document at time ``t``."""
        angle = self.phase + (0.0 if self.paused else t * 0.25)
        if not self.paused:
            self.battery = max(0.05, self.battery - 0.00001)
        return {
            "pos": {"x_mm": self.radius * math.cos(angle), "y_mm": self.radius * math.sin(angle),
                    "heading_deg": math.degrees(angle + math.pi / 2) % 360.0},
            "speed_mm_s": 0.0 if self.paused else self.radius * 0.25,
            "batt": self.battery,
            "status": "PAUSED" if self.paused else "RUNNING",
            "job": self.job,
        }


class SimConnector(Connector):
    """Publishes ``robots`` simulated robots at ``rate`` Hz; takes pause, resume and cancel."""

    type_name = "sim"
    protocol = "sim"
    Config = SimConfig

    def __init__(self, config: SimConfig):
        super().__init__(config)
        self.config: SimConfig = config
        self.normalizer = StateNormalizer(config.state)
        self.sims: dict[str, SimRobot] = {}

    async def run(self, context: ConnectorContext) -> None:
        cfg = self.config
        handles = []
        for i in range(cfg.robots):
            rid = f"{cfg.prefix}{i}"
            self.sims.setdefault(rid, SimRobot(i))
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
        action = command.action.type
        if sim is None:
            return reply(command, CommandStatus.UNREACHABLE, "unknown robot")
        if action == "pause":
            sim.paused = True
        elif action == "resume":
            sim.paused = False
        elif action == "cancel":
            sim.job = None
        else:
            return reply(command, CommandStatus.REJECTED, f"sim robots do not support {action!r}")
        return reply(command, CommandStatus.SUCCEEDED, f"{action} done")
