"""A simulated robot that maps one building with a ray-cast lidar while it drives (for the example robots).

Every example robot that explores (``rest_robot.py --map-robots``, ``vda5050_agv.py --map-robots``) maps
the same synthetic building (the map-merging service's warehouse generator, chosen by a seed), each along its
own route through one band of it, and each in ITS OWN frame: the frame starts where the robot started,
turned by a per-robot angle, as a SLAM map does. Its map grows as it drives and is served
in the robot's frame: an axis-aligned grid on a fixed lattice of that frame (origin_theta 0), so a
growing map keeps its cells where they were.

Needs numpy, OpenCV and fleetmesh-mapmerge (the workspace has them); robots that do not explore do
not import this module.
"""

from __future__ import annotations

import base64
import functools
import math
import uuid
from typing import Any

import cv2
import numpy as np

from fleetmesh.mapmerge.generate import LidarConfig, cast_rays, plan_route, warehouse
from fleetmesh.mapmerge.grid import GridMap

__all__ = ["FRAME_TURNS", "Explorer", "building"]

RESOLUTION = 0.05
LIDAR = LidarConfig(max_range_m=6.0, n_rays=360)
FRAME_TURNS = (0.0, 90.0, -35.0, 150.0, 60.0, -120.0)
"""Degrees each explorer's frame is turned from the building's, by its band."""


@functools.lru_cache(maxsize=4)
def building(seed: int) -> GridMap:
    """The building every explorer of ``seed`` drives through (24 m x 30 m)."""
    return warehouse(seed=seed, size_m=(24.0, 30.0), resolution=RESOLUTION, name=f"building-{seed}")


class Explorer:
    """One robot's exploration: a route through band ``band`` of ``bands`` (overlapping vertical strips),
    what its lidar has seen, and its own frame."""

    def __init__(self, seed: int, band: int, bands: int, name: str = "map"):
        self.full = building(seed)
        h, w = self.full.cells.shape
        c0 = int(max(0, (band / bands - 0.12) * w))
        c1 = int(min(w, ((band + 1) / bands + 0.12) * w))
        rng = np.random.default_rng([seed, band])
        self.route = plan_route(self.full, rng, (0, c0, h, c1), n_waypoints=10, lidar=LIDAR)  # pixels (x, y)
        self.turn = math.radians(FRAME_TURNS[band % len(FRAME_TURNS)])
        sx, sy = self._metres(self.route[0]) if len(self.route) else (0.0, 0.0)
        self.start = (sx, sy)
        self.name = name
        self.index = 0
        self.version = 0
        self.guid = str(uuid.uuid4())
        self.seen = np.full((h, w), -1, np.int8)
        self._cache: tuple[int, np.ndarray, float, float] | None = None

    # ------------------------------------------------------------------ frames

    def _metres(self, pixel: np.ndarray) -> tuple[float, float]:
        """Building metres of a building pixel (x = column, y = row from the top)."""
        h = self.full.cells.shape[0]
        return (float(pixel[0]) + 0.5) * RESOLUTION, (h - float(pixel[1]) - 0.5) * RESOLUTION

    def to_own(self, bx: float, by: float) -> tuple[float, float]:
        """Building metres into the robot's frame."""
        dx, dy = bx - self.start[0], by - self.start[1]
        c, s = math.cos(self.turn), math.sin(self.turn)
        return c * dx + s * dy, -s * dx + c * dy

    @property
    def done(self) -> bool:
        """Whether the whole route is driven."""
        return self.index >= len(self.route)

    def target(self) -> tuple[float, float] | None:
        """The next route point, in the robot's frame (None at the end of the route)."""
        if self.done:
            return None
        return self.to_own(*self._metres(self.route[self.index]))

    def follow(self, x: float, y: float, budget: float) -> tuple[float, float, float | None]:
        """Drive from (x, y) (own frame) along the route for ``budget`` metres, scanning at every route point
        reached; returns the new (x, y, heading in degrees, None when it did not move)."""
        heading = None
        reached: list[np.ndarray] = []
        while budget > 1e-9 and (goal := self.target()) is not None:
            dx, dy = goal[0] - x, goal[1] - y
            dist = math.hypot(dx, dy)
            if dist > 1e-9:
                heading = math.degrees(math.atan2(dy, dx))
            if dist <= budget:
                x, y = goal
                budget -= dist
                reached.append(self.route[self.index])
                self.index += 1
            else:
                x, y = x + dx / dist * budget, y + dy / dist * budget
                budget = 0.0
        if reached:
            self.scan(np.array(reached))
        return x, y, heading

    def scan(self, poses: np.ndarray) -> None:
        """Lidar scans from ``poses`` (building pixels) into what the robot has seen."""
        seen = cast_rays(self.full.cells, poses, LIDAR.max_range_m / RESOLUTION, LIDAR.n_rays, LIDAR.ray_step_cells)
        known = seen != -1
        self.seen[known] = seen[known]
        self.version += 1

    def rebuild(self) -> None:
        """Forget the map and start a new one (a new guid), as a robot that re-maps does."""
        self.seen[:] = -1
        self.guid = str(uuid.uuid4())
        self.version += 1
        self._cache = None

    # ------------------------------------------------------------------ the map in the robot's frame

    def grid(self) -> tuple[np.ndarray, float, float]:
        """(cells in ROS order, row 0 the lowest y; origin x; origin y) of the map in the robot's frame."""
        if self._cache is not None and self._cache[0] == self.version:
            return self._cache[1], self._cache[2], self._cache[3]
        h, w = self.seen.shape
        rows, cols = np.nonzero(self.seen != -1)
        if rows.size == 0:
            cells, ox, oy = np.full((1, 1), -1, np.int8), 0.0, 0.0
        else:
            bx = (cols + 0.5) * RESOLUTION - self.start[0]
            by = (h - rows - 0.5) * RESOLUTION - self.start[1]
            c, s = math.cos(self.turn), math.sin(self.turn)
            fx, fy = c * bx + s * by, -s * bx + c * by
            margin = 4
            j0, j1 = int(np.floor(fx.min() / RESOLUTION)) - margin, int(np.floor(fx.max() / RESOLUTION)) + margin
            i0, i1 = int(np.floor(fy.min() / RESOLUTION)) - margin, int(np.floor(fy.max() / RESOLUTION)) + margin
            jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1))
            px, py = (jj + 0.5) * RESOLUTION, (ii + 0.5) * RESOLUTION  # cell centres, own frame
            qx = c * px - s * py + self.start[0]
            qy = s * px + c * py + self.start[1]
            col = np.floor(qx / RESOLUTION).astype(np.int64)
            row = h - 1 - np.floor(qy / RESOLUTION).astype(np.int64)
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            cells = np.full(px.shape, -1, np.int8)
            cells[inside] = self.seen[row[inside], col[inside]]
            ox, oy = j0 * RESOLUTION, i0 * RESOLUTION
        self._cache = (self.version, cells, ox, oy)
        return cells, ox, oy

    def png(self) -> str:
        """The map as map_saver writes it (254 free, 0 occupied, 205 unknown; row 0 the top), base64 PNG."""
        cells, _, _ = self.grid()
        img = np.full(cells.shape, 205, np.uint8)
        img[(cells >= 0) & (cells <= 25)] = 254
        img[cells >= 65] = 0
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.flipud(img)))
        assert ok
        return base64.b64encode(buf.tobytes()).decode("ascii")

    def mir_document(self) -> dict[str, Any]:
        """The map as a MiR robot serves it at ``GET /api/v2.0.0/maps/<guid>``."""
        _, ox, oy = self.grid()
        return {
            "guid": self.guid,
            "name": self.name,
            "map": self.png(),
            "resolution": RESOLUTION,
            "origin_x": round(ox, 6),
            "origin_y": round(oy, 6),
            "origin_theta": 0.0,
            "created_by_name": "fleetmesh-sim",
            "url": f"/v2.0.0/maps/{self.guid}",
        }

    def cells_document(self) -> dict[str, Any]:
        """The map as a JSON array of cells (ROS order), with its size and origin."""
        cells, ox, oy = self.grid()
        return {
            "mapId": self.guid,
            "mapVersion": str(self.version),
            "resolution": RESOLUTION,
            "width": int(cells.shape[1]),
            "height": int(cells.shape[0]),
            "origin": {"x": round(ox, 6), "y": round(oy, 6), "theta": 0.0},
            "cells": cells.ravel().tolist(),
        }
