"""A site with ground truth, for tests, benchmarks and demos: robots mapping one building, each in its own frame.

Each :class:`MappingRobot` drives a route through part of a synthetic warehouse
(:func:`fleetmesh.mapmerge.generate.warehouse`) and scans it with a ray-cast lidar
(:func:`~fleetmesh.mapmerge.generate.cast_rays`). Its map is kept in its *own* frame, the way a
SLAM robot has it: the frame starts at the robot's first pose, rotated by ``heading``, so
``truth`` (robot frame -> site frame, the building's frame) is that start pose. The map grows
with :meth:`MappingRobot.advance`; :meth:`MappingRobot.grid` is the current partial map,
axis-aligned in the robot's frame (resampled nearest-neighbour from the building).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from fleetmesh.gateway.sdk import apply_transform as apply
from fleetmesh.gateway.sdk import invert_transform as invert
from fleetmesh.mapmerge.generate import LidarConfig, cast_rays, known_bbox, plan_route, warehouse
from fleetmesh.mapmerge.grid import UNKNOWN, GridMap
from fleetmesh.schemas import Transform2D

__all__ = ["MappingRobot", "Site", "site_with_robots"]


def _matrix(t: Transform2D) -> np.ndarray:
    c, s = math.cos(t.theta), math.sin(t.theta)
    return np.array([[c, -s, t.x], [s, c, t.y], [0.0, 0.0, 1.0]])


@dataclass
class MappingRobot:
    """One robot mapping part of the building in its own frame; see the module doc."""

    name: str
    building: GridMap
    poses_px: np.ndarray
    heading: float
    lidar: LidarConfig
    step: int = 0
    margin: int = 4
    seen: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int8))

    def __post_init__(self) -> None:
        b = self.building
        self.seen = np.full(b.cells.shape, UNKNOWN, np.int8)
        start = b.pixel_to_world(self.poses_px[:1])[0]
        self.truth = Transform2D(x=float(start[0]), y=float(start[1]), theta=self.heading)
        # the robot's canvas: the building's corners in the robot frame, axis-aligned there
        h, w = b.cells.shape
        corners = b.pixel_to_world(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]))
        inv = invert(self.truth)
        local = np.array([apply(inv, float(x), float(y))[:2] for x, y in corners])
        lo, hi = local.min(axis=0), local.max(axis=0)
        self._size = (math.ceil((hi[0] - lo[0]) / b.resolution), math.ceil((hi[1] - lo[1]) / b.resolution))
        self._canvas = GridMap(
            cells=np.zeros((self._size[1], self._size[0]), np.int8),
            resolution=b.resolution,
            origin=(float(lo[0]), float(lo[1]), 0.0),
        )
        # robot canvas pixel -> robot world -> site world -> building pixel
        full = np.linalg.inv(b.world_from_pixel()) @ _matrix(self.truth) @ self._canvas.world_from_pixel()
        self._warp = full[:2]

    @property
    def done(self) -> bool:
        """Whether the whole route is driven."""
        return self.step >= len(self.poses_px)

    def advance(self, poses: int) -> None:
        """Drive ``poses`` more poses of the route, scanning at each."""
        new = self.poses_px[self.step : self.step + poses]
        self.step += len(new)
        if len(new) == 0:
            return
        b = self.building
        scan = cast_rays(
            b.cells, new, self.lidar.max_range_m / b.resolution, self.lidar.n_rays, self.lidar.ray_step_cells
        )
        known = scan != UNKNOWN
        self.seen[known] = scan[known]

    def grid(self) -> GridMap:
        """The robot's current map, in its own frame, cropped to what it has seen."""
        shifted = (self.seen.astype(np.int16) + 1).astype(np.uint8)  # unknown -> 0: the border fill is unknown
        warped = cv2.warpAffine(
            shifted,
            self._warp,
            self._size,
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        canvas = (warped.astype(np.int16) - 1).astype(np.int8)
        r0, c0, r1, c1 = known_bbox(canvas)
        r0, c0 = max(0, r0 - self.margin), max(0, c0 - self.margin)
        r1, c1 = min(canvas.shape[0], r1 + self.margin), min(canvas.shape[1], c1 + self.margin)
        ox, oy, _ = self._canvas.origin
        res = self.building.resolution
        bottom = canvas.shape[0] - r1
        return GridMap(
            cells=np.ascontiguousarray(canvas[r0:r1, c0:c1]),
            resolution=res,
            origin=(ox + c0 * res, oy + bottom * res, 0.0),
            name=self.name,
        )

    def site_pose(self, i: int) -> tuple[float, float, float]:
        """The true pose (site frame) at route pose ``i``: position and direction of travel."""
        pts = self.building.pixel_to_world(self.poses_px[[i, min(i + 1, len(self.poses_px) - 1)]])
        (x, y), (nx, ny) = pts
        heading = math.atan2(ny - y, nx - x) if (nx, ny) != (x, y) else self.heading
        return float(x), float(y), heading

    def own_pose(self, i: int) -> tuple[float, float, float]:
        """The same pose in the robot's own frame (what the robot reports)."""
        x, y, theta = self.site_pose(i)
        return apply(invert(self.truth), x, y, theta)


@dataclass
class Site:
    """The building and its robots."""

    building: GridMap
    robots: list[MappingRobot]

    def robot(self, name: str) -> MappingRobot:
        """The robot named ``fleet/robot``."""
        return next(r for r in self.robots if r.name == name)


def site_with_robots(
    names: list[str],
    seed: int = 7,
    size_m: tuple[float, float] = (24.0, 30.0),
    headings_deg: tuple[float, ...] = (0.0, 90.0, -35.0, 150.0, 60.0, -120.0),
) -> Site:
    """A warehouse and one robot per name, each exploring an overlapping vertical band of it."""
    building = warehouse(seed=seed, size_m=size_m, resolution=0.05, name="site")
    lidar = LidarConfig(max_range_m=6.0, n_rays=360)
    h, w = building.cells.shape
    rng = np.random.default_rng(seed)
    n = len(names)
    robots = []
    for i, name in enumerate(names):
        c0 = int(max(0, (i / n - 0.15) * w))
        c1 = int(min(w, ((i + 1) / n + 0.15) * w))
        poses = plan_route(building, rng, (0, c0, h, c1), n_waypoints=6, lidar=lidar)
        robots.append(MappingRobot(name, building, poses, math.radians(headings_deg[i % len(headings_deg)]), lidar))
    return Site(building, robots)
