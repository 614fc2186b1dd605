"""Site registration benchmark: robots of three protocols mapping one building, each in its own frame.

One gateway runs a sim robot (built-in connector), a MiR-like REST robot
(examples/robots/rest_robot.py, a subprocess) and a Modbus AGV (examples/robots/modbus_agv.py,
in process), plus the site registration service (``type: site``). Each robot explores a band of a
synthetic warehouse with a ray-cast lidar (fleetmesh.mapmerge.site_scenario); its growing map,
rotated and offset in its own frame, goes on the bus through its connector's ``publish_map``.
The REST and Modbus robots are driven along their routes (their own-frame poses); the sim circles.

Measured (targets from issue 14):

* latency from the map update that links a robot to its registration arriving at a consumer
  (target: within 10 s);
* site poses against the truth: share within 0.10 m and 2 deg (target >= 95 %);
* robots ever placed with a wrong transform (more than 0.25 m or 2 deg off over their map): target 0;
* a site ``move_to``: the own-frame target the REST robot drove to and the Modbus AGV received;
* the published site map: share of its walls on the building's walls (through the true site frame).

    uv run python bench/site.py [--quick] [--floor-plan]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.infra.site import SiteFrames, apply, compose, invert, wrap
from fleetmesh.gateway.testing import (
    consumer_bus,
    free_port,
    import_script,
    running_gateway,
    wait_until,
)
from fleetmesh.mapmerge.grid import from_occupancy_grid, save_map, to_occupancy_grid
from fleetmesh.mapmerge.site import SiteService
from fleetmesh.mapmerge.site_registry import disagreement
from fleetmesh.mapmerge.site_scenario import MappingRobot, Site, site_with_robots
from fleetmesh.schemas import (
    CommandReply,
    MoveTo,
    OccupancyGrid,
    Pose,
    RegistrationStatus,
    RobotState,
    SiteRegistration,
    Transform2D,
)

REPO = Path(__file__).resolve().parents[1]
ROBOTS = REPO / "examples" / "robots"
SITE = "plant"
PASSWORD = "site-bench-secret"
NAMES = ["sim/sim-0", "mir/mir-1", "modbus/agv-1"]
POSE_TOLERANCE = (0.10, math.radians(2.0))
WRONG = (0.25, math.radians(2.0))


def gateway_yaml(rest_port: int, modbus_port: int, state_file: Path, floor_plan: Path | None) -> str:
    """The gateway: sim (2 robots: sim-1 never maps), REST, Modbus, and the site service."""
    mir = yaml.safe_load((REPO / "examples" / "configs" / "mir.yaml").read_text())["connectors"][0]
    mir.update(
        base_url=f"http://127.0.0.1:{rest_port}/robots/${{n}}",
        robots={"count": 1, "id": "mir-${n}"},
        auth={"type": "basic", "username": "admin", "password": PASSWORD},
        offline_after=3,
    )
    for ep in mir["endpoints"]:
        ep["period"] = 0.1
    site: dict[str, Any] = {"type": "site", "site": SITE, "debounce": 0.3, "state_file": str(state_file)}
    if floor_plan is not None:
        site["floor_plan"] = str(floor_plan)
    doc = {
        "gateway": {"id": "site-bench", "command_timeout": 10, "sites": [SITE]},
        "connectors": [
            {"type": "sim", "fleet": "sim", "robots": 2, "rate": 5},
            mir,
            {
                "type": "modbus",
                "fleet": "modbus",
                "period": 0.05,
                "timeout": 1,
                "profiles": {"agv-x": str(REPO / "examples" / "configs" / "profiles" / "agv-x.yaml")},
                "devices": [{"id": "agv-1", "port": modbus_port, "unit": 1, "profile": "agv-x"}],
            },
        ],
        "services": [site],
    }
    return yaml.safe_dump(doc, sort_keys=False)


@dataclass
class Results:
    """What one run measured."""

    link_latency: dict[str, float] = field(default_factory=dict)
    pose_errors: list[tuple[str, float, float]] = field(default_factory=list)
    wrong: dict[str, float] = field(default_factory=dict)
    worst_transform: dict[str, float] = field(default_factory=dict)
    move_to: dict[str, Any] = field(default_factory=dict)
    refused: str = ""
    site_map_walls: float = 0.0
    merges: int = 0
    ticks: int = 0
    seconds: float = 0.0

    def within(self) -> float:
        """Share of pose samples within the tolerance."""
        ok = sum(d <= POSE_TOLERANCE[0] and a <= POSE_TOLERANCE[1] for _, d, a in self.pose_errors)
        return ok / max(1, len(self.pose_errors))

    def summary(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "merges": self.merges,
            "seconds": round(self.seconds, 1),
            "link_latency_s": {k: round(v, 2) for k, v in self.link_latency.items()},
            "pose_samples": len(self.pose_errors),
            "within_0.10m_2deg": round(self.within(), 4),
            "max_pose_error_m": round(max((d for _, d, _ in self.pose_errors), default=0.0), 4),
            "max_pose_error_deg": round(math.degrees(max((a for _, _, a in self.pose_errors), default=0.0)), 3),
            "wrong_transforms": self.wrong,
            "worst_transform_m": {k: round(v, 4) for k, v in self.worst_transform.items()},
            "move_to": self.move_to,
            "refused": self.refused,
            "site_map_walls_on_building_walls": self.site_map_walls,
        }


class SiteRun:
    """One run of the scenario against real robots and a real gateway; see the module doc."""

    def __init__(self, site: Site, gateway: Gateway, bus: Bus, rest_url: str, agvs: Any, floor_plan: bool):
        self.site = site
        self.gw = gateway
        self.bus = bus
        self.rest_url = rest_url
        self.agvs = agvs
        self.floor_plan = floor_plan
        self.service = next(s for s in gateway.services if isinstance(s, SiteService))
        self.client = FleetClient(bus)
        self.regs: dict[str, SiteRegistration] = {}
        self.first_registered: dict[str, float] = {}
        self.states: dict[str, RobotState] = {}
        self.results = Results()

    # ------------------------------------------------------------------ truth

    def site_from_building(self) -> Transform2D:
        """Truth: the building frame into the site frame (identity with a floor plan; else the anchor's)."""
        if self.floor_plan:
            return Transform2D()
        anchor = self.service.registry.anchor
        assert anchor is not None, "no site frame yet"
        return invert(self.site.robot(anchor[0]).truth)

    def true_transform(self, robot: MappingRobot) -> Transform2D:
        """Truth: the robot's map frame into the site frame."""
        return compose(self.site_from_building(), robot.truth)

    # ------------------------------------------------------------------ bus

    def on_registration(self, msg: Message) -> None:
        reg = SiteRegistration.model_validate_json(msg.payload)
        name = f"{reg.fleet}/{reg.robot_id}"
        self.regs[name] = reg
        if reg.status == RegistrationStatus.REGISTERED and reg.transform is not None:
            self.first_registered.setdefault(name, time.monotonic())
            robot = next((r for r in self.site.robots if r.name == name), None)
            if robot is not None and (self.floor_plan or self.service.registry.anchor is not None):
                truth = self.true_transform(robot)
                off = disagreement(reg.transform, truth, self.service.registry.entry(name).extent)
                dtheta = abs(wrap(reg.transform.theta - truth.theta))
                self.results.worst_transform[name] = max(self.results.worst_transform.get(name, 0.0), off)
                if off > WRONG[0] or dtheta > WRONG[1]:
                    self.results.wrong[name] = round(off, 3)

    def on_state(self, msg: Message) -> None:
        state = RobotState.model_validate_json(msg.payload)
        self.states[f"{state.fleet}/{state.robot_id}"] = state

    # ------------------------------------------------------------------ robots

    def drive(self, robot: MappingRobot) -> None:
        """Put the REST and Modbus robots at their current route pose (own frame)."""
        i = max(0, min(robot.step, len(robot.poses_px)) - 1)
        x, y, theta = robot.own_pose(i)
        if robot.name == "mir/mir-1":
            body = json.dumps({"position": {"x": x, "y": y, "orientation": math.degrees(theta)}}).encode()
            req = urllib.request.Request(f"{self.rest_url}/admin/robots/1", data=body, method="POST")
            with urllib.request.urlopen(req, timeout=5):
                pass
        elif robot.name == "modbus/agv-1":
            agv = self.agvs[1]
            agv.x, agv.y, agv.heading = x * 1000.0, y * 1000.0, theta

    def publish_maps(self) -> None:
        for robot in self.site.robots:
            fleet, rid = robot.name.split("/")
            ctx = next(c for c in self.gw.contexts.values() if c.config.fleet == fleet)
            grid = robot.grid()
            ctx.robot(rid).publish_map(to_occupancy_grid(grid, map_id=f"{fleet}-{rid}-map", robot_id=rid, fleet=fleet))

    async def explore(self, poses_per_tick: int, max_ticks: int, until: Any = None) -> None:
        """Grow the maps in lockstep with the service's merges, until every robot is registered
        (and ``until()`` holds, when given)."""
        for tick in range(max_ticks):
            for robot in self.site.robots:
                robot.advance(poses_per_tick)
                await asyncio.to_thread(self.drive, robot)
            merges = self.service.merges
            published = time.monotonic()
            self.publish_maps()
            self.results.ticks = tick + 1
            await self._merged_after(merges)
            newly = [
                n for n in NAMES if self.service.registry.entry(n).registered and n not in self.results.link_latency
            ]
            for name in newly:
                await self._registration_seen(name)
                self.results.link_latency[name] = self.first_registered[name] - published
            if all(n in self.results.link_latency for n in NAMES) and (until is None or until()):
                return
        raise AssertionError(
            f"not all registered after {max_ticks} ticks: { {n: self.service.registry.entry(n).reason for n in NAMES} }"
        )

    async def _merged_after(self, merges: int) -> None:
        await wait_until(lambda: self.service.merges > merges, timeout=120, message="a merge")

    async def _registration_seen(self, name: str) -> None:
        await wait_until(lambda: name in self.first_registered, timeout=30, message=f"{name}'s registration on the bus")

    def truth_site_pose(self, name: str, pose: Pose) -> tuple[float, float, float]:
        return apply(self.true_transform(self.site.robot(name)), pose.x, pose.y, pose.theta)

    def sample(self, name: str, state: RobotState) -> None:
        assert state.pose is not None and state.site_pose is not None
        assert state.site_pose.frame_id == SITE
        tx, ty, tt = self.truth_site_pose(name, state.pose)
        sp = state.site_pose
        self.results.pose_errors.append((name, math.hypot(sp.x - tx, sp.y - ty), abs(wrap(sp.theta - tt))))

    async def poses(self, per_robot: int) -> None:
        """Site pose samples: the REST and Modbus robots set along their routes, the sim as it drives."""
        for name in ("mir/mir-1", "modbus/agv-1"):
            robot = self.site.robot(name)
            for i in [round(k * (len(robot.poses_px) - 1) / max(1, per_robot - 1)) for k in range(per_robot)]:
                robot.step = i + 1
                await asyncio.to_thread(self.drive, robot)
                x, y, _ = robot.own_pose(i)

                def at(n: str = name, px: float = x, py: float = y) -> RobotState | None:
                    s = self.states.get(n)
                    ok = (
                        s is not None
                        and s.pose is not None
                        and s.site_pose is not None
                        and math.hypot(s.pose.x - px, s.pose.y - py) < 0.01
                    )
                    return s if ok else None

                self.sample(name, await wait_until(at, timeout=10, message=f"{name} at pose {i}"))
        seen = 0
        while seen < per_robot:
            s = self.states.get("sim/sim-0")
            if s is not None and s.site_pose is not None:
                self.sample("sim/sim-0", s)
                seen += 1
            await asyncio.sleep(0.2)

    async def site_map_agreement(self) -> float:
        """Share of the published site map's walls that lie on the building's walls (within 2 cells), through
        the true site frame: the site map is in site coordinates."""
        replies = await self.bus.get(keys.site_map(SITE), timeout=5)
        assert replies, "no site map"
        grid = from_occupancy_grid(replies[0].model(OccupancyGrid))
        rows, cols = np.nonzero(grid.occupied_mask())
        world = grid.pixel_to_world(np.stack([cols, rows], axis=1))
        back = invert(self.site_from_building())
        building = np.array([apply(back, float(x), float(y))[:2] for x, y in world])
        b = self.site.building
        px = np.rint(b.world_to_pixel(building)).astype(int)
        walls = cv2.dilate(b.occupied_mask().astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        inside = (px[:, 0] >= 0) & (px[:, 0] < b.width) & (px[:, 1] >= 0) & (px[:, 1] < b.height)
        hits = np.zeros(len(px), bool)
        hits[inside] = walls[px[inside, 1], px[inside, 0]]
        self.results.site_map_walls = round(float(hits.mean()), 4) if len(hits) else 0.0
        return self.results.site_map_walls

    async def site_move_to(self) -> None:
        """A site move_to to the REST robot and the Modbus AGV, checked at the robots; one refused."""
        for name in ("mir/mir-1", "modbus/agv-1"):
            robot = self.site.robot(name)
            j = len(robot.poses_px) // 2
            bx, by, bt = robot.site_pose(j)  # a route pose, in the building frame
            target = apply(self.site_from_building(), bx, by, bt)
            truth_own = robot.own_pose(j)
            fleet, rid = name.split("/")
            reply: CommandReply = await self.client.send(
                fleet, rid, MoveTo(pose=Pose(x=target[0], y=target[1], theta=target[2], frame_id=SITE)), timeout=15
            )
            got = await self._received(name, truth_own)
            self.results.move_to[name] = {
                "reply": reply.status.value,
                "site_target": [round(v, 3) for v in target],
                "own_truth": [round(v, 3) for v in truth_own],
                "received": [round(v, 3) for v in got],
                "error_m": round(math.hypot(got[0] - truth_own[0], got[1] - truth_own[1]), 4),
                "error_deg": round(math.degrees(abs(wrap(got[2] - truth_own[2]))), 3),
            }
        reply = await self.client.send("sim", "sim-1", MoveTo(pose=Pose(x=1.0, y=1.0, frame_id=SITE)), timeout=15)
        self.results.refused = f"{reply.status.value}: {reply.message}"

    async def _received(self, name: str, near: tuple[float, float, float]) -> tuple[float, float, float]:
        if name == "modbus/agv-1":
            agv = self.agvs[1]
            target = await wait_until(
                lambda: agv.target if agv.target is not None or agv.arrived else None,
                timeout=10,
                message="the AGV's target",
            )
            if target is True:
                return agv.x / 1000.0, agv.y / 1000.0, agv.heading
            return target[0] / 1000.0, target[1] / 1000.0, target[2]

        def arrived() -> tuple[float, float, float] | None:  # the REST robot drives to its goal and stops there
            req = urllib.request.Request(f"{self.rest_url}/robots/1/api/v2.0.0/status")
            import base64

            req.add_header("Authorization", "Basic " + base64.b64encode(f"admin:{PASSWORD}".encode()).decode())
            with urllib.request.urlopen(req, timeout=5) as resp:
                doc = json.loads(resp.read())
            if doc["state_id"] != 3 or doc["mission_queue_id"] is not None:
                return None
            p = doc["position"]
            return float(p["x"]), float(p["y"]), math.radians(float(p["orientation"]))

        return await wait_until(
            lambda: asyncio.to_thread(arrived), timeout=30, interval=0.2, message="the REST robot at its goal"
        )


@contextlib.asynccontextmanager
async def site_run(workdir: Path, floor_plan: bool = False, seed: int = 7) -> Any:
    """Robots, gateway and consumer for one run (everything on loopback, free ports)."""
    site = site_with_robots(NAMES, seed=seed)
    plan = save_map(site.building, workdir / "floor.yaml") if floor_plan else None
    agv_sim = import_script(ROBOTS / "modbus_agv.py", "fleetmesh_example_modbus_agv")
    rest_port, modbus_port = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            str(ROBOTS / "rest_robot.py"),
            "--port",
            str(rest_port),
            "--robots",
            "1",
            "--speed",
            "4",
            "--password",
            PASSWORD,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "rest_robot:" in line, f"rest robot did not start: {line!r}"
        async with (
            agv_sim.AgvServer(modbus_port, units=(1,), rate=50) as agvs,
            running_gateway(gateway_yaml(rest_port, modbus_port, workdir / "site-state.json", plan)) as gw,
            consumer_bus(gw) as bus,
        ):
            run = SiteRun(site, gw, bus, f"http://127.0.0.1:{rest_port}", agvs.agvs, floor_plan)
            bus.subscribe(keys.ALL_REGISTRATIONS, run.on_registration)
            bus.subscribe(keys.ALL_STATES, run.on_state)
            yield run
    finally:
        proc.kill()
        proc.wait(10)


async def bench(quick: bool, floor_plan: bool) -> Results:
    with tempfile.TemporaryDirectory() as tmp:
        async with site_run(Path(tmp), floor_plan=floor_plan) as run:
            t0 = time.monotonic()
            await wait_until(lambda: all(n in run.states for n in NAMES), timeout=30, message="every robot's state")
            await run.explore(poses_per_tick=12 if quick else 6, max_ticks=40)
            await run.poses(per_robot=10 if quick else 40)
            await run.site_map_agreement()
            await run.site_move_to()
            run.results.merges = run.service.merges
            run.results.seconds = time.monotonic() - t0
            return run.results


def hot_path_cost(n: int = 20_000) -> dict[str, float]:
    """Microseconds :meth:`SiteFrames.place` adds to a state of an unregistered and of a registered robot."""
    import timeit

    frames = SiteFrames()
    state = RobotState(robot_id="r1", fleet="f", pose=Pose(x=1.0, y=2.0, theta=0.5))
    other = RobotState(robot_id="r2", fleet="f", pose=Pose(x=1.0, y=2.0, theta=0.5))
    frames.update(
        SiteRegistration(
            site=SITE,
            fleet="f",
            robot_id="r1",
            status=RegistrationStatus.REGISTERED,
            transform=Transform2D(x=1.0, y=2.0, theta=0.3),
        )
    )
    return {
        "unregistered_us": round(min(timeit.repeat(lambda: frames.place(other), number=n, repeat=5)) / n * 1e6, 2),
        "registered_us": round(min(timeit.repeat(lambda: frames.place(state), number=n, repeat=5)) / n * 1e6, 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="bigger map steps, fewer pose samples")
    parser.add_argument("--floor-plan", action="store_true", help="give the building's map as the site map")
    args = parser.parse_args()
    results = asyncio.run(bench(args.quick, args.floor_plan))
    summary = {**results.summary(), "site_pose_cost": hot_path_cost()}
    print(json.dumps(summary, indent=2))
    ok = (
        all(v <= 10.0 for v in results.link_latency.values())
        and results.within() >= 0.95
        and not results.wrong
        and all(m["error_m"] <= 0.10 for m in results.move_to.values())
    )
    print(
        f"targets: registered within 10 s, >= 95 % of site poses within 0.10 m / 2 deg, 0 wrong transforms, "
        f"site move_to at the robot within 0.10 m: {'met' if ok else 'NOT met'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
