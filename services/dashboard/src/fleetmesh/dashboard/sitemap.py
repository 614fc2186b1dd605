"""One occupancy grid in the site frame, composed from grids that each sit in the site by a transform.

Each layer is an :class:`~fleetmesh.schemas.OccupancyGrid` (its cells placed by its own ``origin``)
and the :class:`~fleetmesh.schemas.Transform2D` that takes its frame into the site frame (a robot's
registration, or the identity for a map already in the site frame). The result is axis-aligned in
the site frame: every site cell takes the most occupied known value any layer has there (a wall seen
by one robot is not erased by another's free space), unknown where no layer knows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleetmesh.schemas import OccupancyGrid, Transform2D

__all__ = ["MAX_CELLS", "MAX_COORDINATE", "MIN_RESOLUTION", "SiteGrid", "compose"]

MAX_CELLS = 1_000_000
"""The composed grid is coarsened until it has at most this many cells (the browser draws it whole)."""
MAX_COORDINATE = 1e7
"""Metres from the site origin within which a map is drawn and a site command may point (UTM-sized)."""
MIN_RESOLUTION = 1e-6
"""Metres: a map with finer cells is not drawn."""


@dataclass(frozen=True, slots=True)
class SiteGrid:
    """An axis-aligned grid in the site frame: row 0 is the lowest y, cells int8 as in OccupancyGrid."""

    cells: np.ndarray
    resolution: float
    origin_x: float
    origin_y: float

    @property
    def width(self) -> int:
        return int(self.cells.shape[1])

    @property
    def height(self) -> int:
        return int(self.cells.shape[0])


def _chain(t: Transform2D, grid: OccupancyGrid) -> tuple[float, float, float]:
    """Site pose of the grid's cell (0, 0) corner: ``t`` after the grid's own origin."""
    o = grid.origin
    c, s = math.cos(t.theta), math.sin(t.theta)
    return c * o.x - s * o.y + t.x, s * o.x + c * o.y + t.y, t.theta + o.theta


def _corners(grid: OccupancyGrid, x: float, y: float, th: float) -> list[tuple[float, float]]:
    w, h = grid.width * grid.resolution, grid.height * grid.resolution
    c, s = math.cos(th), math.sin(th)
    return [(x + c * u - s * v, y + s * u + c * v) for u, v in ((0, 0), (w, 0), (0, h), (w, h))]


def compose(
    layers: list[tuple[OccupancyGrid, Transform2D]],
    max_cells: int = MAX_CELLS,
    left_out: Callable[[OccupancyGrid, str], None] | None = None,
) -> SiteGrid | None:
    """The layers in one site grid at the finest layer resolution (coarser past ``max_cells``); None for none.

    A layer whose cells do not decode, whose cells are under :data:`MIN_RESOLUTION`, or that lies beyond
    :data:`MAX_COORDINATE` of the site origin, is left out (``left_out(grid, why)`` is told): one bad map must
    not blank, stop or coarsen the others. One layer's cells are decoded at a time."""
    placed, corners = [], []
    for grid, t in layers:
        if grid.width == 0 or grid.height == 0:
            continue
        x, y, th = _chain(t, grid)
        at = _corners(grid, x, y, th)
        why = None
        if not all(abs(v) <= MAX_COORDINATE for p in at for v in p):  # a NaN is never within either
            why = f"map {grid.map_id[:60]!r} lies beyond {MAX_COORDINATE:g} m of the site origin"
        elif grid.resolution < MIN_RESOLUTION:  # its cell counts would overflow, its float32 offsets vanish
            why = f"map {grid.map_id[:60]!r} has {grid.resolution:g} m cells, under {MIN_RESOLUTION:g} m"
        if why is not None:
            if left_out is not None:
                left_out(grid, why)
            continue
        placed.append((grid, x, y, th))
        corners += at
    if not placed:
        return None
    xs, ys = [p[0] for p in corners], [p[1] for p in corners]
    res = min(p[0].resolution for p in placed)
    span_x, span_y = max(xs) - min(xs), max(ys) - min(ys)
    while math.ceil(span_x / res) * math.ceil(span_y / res) > max_cells:
        res *= 1.5
    width, height = max(1, math.ceil(span_x / res)), max(1, math.ceil(span_y / res))
    ox, oy = min(xs), min(ys)
    out = np.full((height, width), -1, np.int16)
    # the centre of every output cell, taken back into each layer's cells; float32 (half the memory) holds
    # offsets from the grid's corner, never site coordinates (at 1e6 m its steps are 0.06 m, over a cell)
    gx, gy = np.meshgrid(
        ((np.arange(width) + 0.5) * res).astype(np.float32),
        ((np.arange(height) + 0.5) * res).astype(np.float32),
    )
    drawn = 0
    for grid, x, y, th in placed:
        try:  # here, not above: every layer's cells at once could take gigabytes
            cells = np.frombuffer(grid.cells(), np.int8).reshape(grid.height, grid.width)
        except ValueError as exc:
            if left_out is not None:
                left_out(grid, str(exc))
            continue
        drawn += 1
        lres = grid.resolution
        c, s = math.cos(th), math.sin(th)
        dx, dy = gx - np.float32(x - ox), gy - np.float32(y - oy)
        col = np.floor((c * dx + s * dy) / lres).astype(np.int64)
        row = np.floor((-s * dx + c * dy) / lres).astype(np.int64)
        inside = (col >= 0) & (col < cells.shape[1]) & (row >= 0) & (row < cells.shape[0])
        values = np.full(out.shape, -1, np.int16)
        values[inside] = cells[row[inside], col[inside]]
        np.maximum(out, values, out=out)
        del cells, values, col, row, inside, dx, dy
    return SiteGrid(out.astype(np.int8), res, ox, oy) if drawn else None
