"""Occupancy-aware fusion of aligned maps into one grid.

Each map is warped into the merged frame with nearest-neighbour sampling;
pixels outside it are *unknown*, never black. A map shrunk by the warp (finer
than the merged grid) is first block-reduced with priority occupied > free >
unknown, so thin walls survive. Cells are then combined by a rule:

* ``"max"`` (default, conservative): the most occupied known value wins, i.e.
  occupied beats any probability beats free; unknown never overwrites known.
* ``"vote"``: occupied if at least as many maps say occupied as say free,
  free if more say free; cells only seen as uncertain keep the largest
  probability; unknown never overwrites known.

Both rules are independent of the order of the maps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from fleetmesh.mapmerge.errors import MergeConfigError
from fleetmesh.mapmerge.grid import FREE_MAX, OCCUPIED_MIN, GridMap
from fleetmesh.mapmerge.match import apply, compose

__all__ = ["FUSION_RULES", "canvas_bounds", "fuse", "warp_cells"]

FUSION_RULES: tuple[str, ...] = ("max", "vote")


def _block_reduce(cells: np.ndarray, k: int) -> np.ndarray:
    h, w = cells.shape
    ph, pw = (-h) % k, (-w) % k
    padded = np.pad(cells, ((0, ph), (0, pw)), constant_values=-1)
    return padded.reshape((h + ph) // k, k, (w + pw) // k, k).max(axis=(1, 3))


def known_bbox(grid: GridMap) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) inclusive bounds of the known cells (the whole map if none)."""
    ys, xs = np.nonzero(grid.known_mask())
    if len(xs) == 0:
        return 0, 0, grid.width - 1, grid.height - 1
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def canvas_bounds(maps: Sequence[GridMap], poses: Sequence[np.ndarray]) -> tuple[int, int, int, int]:
    """(x0, y0, width, height) of the smallest reference-pixel canvas holding every map's known cells."""
    lo = np.array([math.inf, math.inf])
    hi = np.array([-math.inf, -math.inf])
    for grid, pose in zip(maps, poses, strict=True):
        x0, y0, x1, y1 = known_bbox(grid)
        corners = np.array([[x0 - 0.5, y0 - 0.5], [x1 + 0.5, y0 - 0.5], [x0 - 0.5, y1 + 0.5], [x1 + 0.5, y1 + 0.5]])
        moved = apply(pose, corners)
        lo = np.minimum(lo, moved.min(axis=0))
        hi = np.maximum(hi, moved.max(axis=0))
    x0, y0 = math.floor(lo[0] + 0.5), math.floor(lo[1] + 0.5)
    x1, y1 = math.ceil(hi[0] - 0.5), math.ceil(hi[1] - 0.5)
    return x0, y0, max(1, x1 - x0 + 1), max(1, y1 - y0 + 1)


def warp_cells(grid: GridMap, transform: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``grid``'s cells warped by ``transform`` (its px -> canvas px) into a canvas of ``size`` (w, h).

    Nearest-neighbour; outside the map is unknown (-1). Returns int8.
    """
    m = np.asarray(transform, np.float64)
    cells = grid.cells
    scale = math.sqrt(abs(float(np.linalg.det(m[:, :2]))))
    if scale < 0.8:
        k = max(1, round(1.0 / scale))
        if k > 1:
            cells = _block_reduce(cells, k)
            m = compose(m, np.array([[k, 0.0, (k - 1) / 2.0], [0.0, k, (k - 1) / 2.0]]))
    out = cv2.warpAffine(
        np.ascontiguousarray(cells).view(np.uint8),
        m,
        size,
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    )
    return out.view(np.int8)


def fuse(
    maps: Sequence[GridMap], transforms: Sequence[np.ndarray], size: tuple[int, int], rule: str = "max"
) -> np.ndarray:
    """Fuse ``maps`` warped by ``transforms`` (map px -> merged px) into an int8 (h, w) grid."""
    if rule not in FUSION_RULES:
        raise MergeConfigError(f"unknown fusion rule {rule!r}; choose one of {', '.join(FUSION_RULES)}")
    w, h = size
    merged = np.full((h, w), -1, np.int8)
    n_occ = np.zeros((h, w), np.int16) if rule == "vote" else None
    n_free = np.zeros((h, w), np.int16) if rule == "vote" else None
    for grid, m in zip(maps, transforms, strict=True):
        warped = warp_cells(grid, m, size)
        np.maximum(merged, warped, out=merged)
        if n_occ is not None and n_free is not None:
            n_occ += warped >= OCCUPIED_MIN
            n_free += (warped >= 0) & (warped <= FREE_MAX)
    if n_occ is not None and n_free is not None:
        voted = (n_occ > 0) | (n_free > 0)
        merged = np.where(voted & (n_occ >= n_free) & (n_occ > 0), np.int8(100), merged)
        merged = np.where(voted & (n_free > n_occ), np.int8(0), merged).astype(np.int8)
    return merged
