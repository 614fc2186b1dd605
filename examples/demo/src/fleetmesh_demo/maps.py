"""Simulated mapping: robots explore one warehouse with a ray-cast lidar, and their growing
partial maps are published on the bus as each robot's ``map``, each in its own frame."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetmesh.gateway import keys
from fleetmesh.gateway.bus import Bus
from fleetmesh.mapmerge.generate import LidarConfig, cast_rays, known_bbox, plan_route, warehouse
from fleetmesh.mapmerge.grid import GridMap, to_occupancy_grid

__all__ = ["Explorer", "MapFeeder"]

UNKNOWN = -1


@dataclass
class Explorer:
    """One robot's exploration: its route, how far along it is, and what it has seen."""

    fleet: str
    robot_id: str
    poses: np.ndarray
    rotate_deg: float = 0.0
    step: int = 0
    seen: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int8))


class MapFeeder:
    """Publishes the partial maps of ``robots`` as they explore, a few more poses per tick."""

    def __init__(self, bus: Bus, robots: list[tuple[str, str]], seed: int = 7, poses_per_tick: int = 12):
        self.bus = bus
        self.full = warehouse(seed=seed, size_m=(24.0, 30.0), resolution=0.05, name="demo-warehouse")
        self.lidar = LidarConfig(max_range_m=6.0, n_rays=360)
        self.poses_per_tick = poses_per_tick
        h, w = self.full.cells.shape
        rng = np.random.default_rng(seed)
        n = len(robots)
        self.explorers = []
        for i, (fleet, rid) in enumerate(robots):
            # overlapping vertical bands, one per robot
            c0 = int(max(0, (i / n - 0.12) * w))
            c1 = int(min(w, ((i + 1) / n + 0.12) * w))
            poses = plan_route(self.full, rng, (0, c0, h, c1), n_waypoints=6, lidar=self.lidar)
            self.explorers.append(Explorer(fleet, rid, poses, rotate_deg=(0.0, 90.0, -35.0)[i % 3],
                                           seen=np.full((h, w), UNKNOWN, np.int8)))

    @property
    def done(self) -> bool:
        """Whether every robot has driven its whole route."""
        return all(e.step >= len(e.poses) for e in self.explorers)

    def progress(self) -> float:
        """Fraction of the routes driven."""
        total = sum(len(e.poses) for e in self.explorers)
        return sum(min(e.step, len(e.poses)) for e in self.explorers) / max(1, total)

    def tick(self) -> int:
        """Advance every robot and publish its map; returns how many maps were published."""
        published = 0
        for e in self.explorers:
            if e.step >= len(e.poses):
                continue
            new = e.poses[e.step : e.step + self.poses_per_tick]
            e.step += len(new)
            scan = cast_rays(self.full.cells, new, self.lidar.max_range_m / self.full.resolution,
                             self.lidar.n_rays, self.lidar.ray_step_cells)
            known = scan != UNKNOWN
            e.seen[known] = scan[known]
            grid = self._robot_frame(e)
            msg = to_occupancy_grid(grid, map_id=f"{e.fleet}-{e.robot_id}", robot_id=e.robot_id, fleet=e.fleet)
            self.bus.publish(keys.map_(e.fleet, e.robot_id), msg)
            published += 1
        return published

    def _robot_frame(self, e: Explorer) -> GridMap:
        """The robot's map as the robot would have it: cropped to what it saw, in its own rotated frame."""
        import cv2

        r0, c0, r1, c1 = known_bbox(e.seen)
        cells = e.seen[max(0, r0 - 4) : r1 + 4, max(0, c0 - 4) : c1 + 4]
        if e.rotate_deg:
            h, w = cells.shape
            m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), e.rotate_deg, 1.0)
            cos, sin = abs(m[0, 0]), abs(m[0, 1])
            nw, nh = math.ceil(h * sin + w * cos), math.ceil(h * cos + w * sin)
            m[0, 2] += (nw - w) / 2
            m[1, 2] += (nh - h) / 2
            shifted = (cells.astype(np.int16) + 1).astype(np.uint8)  # unknown -> 0 so the border fill is unknown
            warped = cv2.warpAffine(shifted, m, (nw, nh), flags=cv2.INTER_NEAREST, borderValue=0)
            cells = (warped.astype(np.int16) - 1).astype(np.int8)
        return GridMap(cells=np.ascontiguousarray(cells), resolution=self.full.resolution, origin=(0.0, 0.0, 0.0),
                       name=f"{e.fleet}/{e.robot_id}")
