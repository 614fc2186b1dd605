"""Full-resolution refinement of a pair transform by chamfer alignment.

Features are detected at a reduced working scale, so a RANSAC estimate is good
to a working pixel or two. :func:`refine_transform` then aligns b's occupied
cells with a's at full resolution: it minimises the (truncated) distance from
each transformed occupied cell of b to the nearest occupied cell of a, by
Gauss-Newton on a's distance transform, shrinking the truncation as it goes.

Only where a has *observed* (known cells) does its distance field
say anything: a wall of b that lands in a's unknown area is a wall a never saw, and pulling
it onto a's nearest wall drags a correct alignment off (on a partial map most of b's walls
lie there). The field marks unobserved cells (:meth:`ChamferField.observed`) and the
final refinement (:mod:`~fleetmesh.mapmerge.accuracy`) uses only b's points on observed
cells. Hypotheses and their rivals are refined on all of b's walls (``observed_only=False``):
a coarse hypothesis is pulled to its nearest optimum, and the ambiguity check compares
alignments refined alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.match import apply

__all__ = ["ChamferField", "chamfer_field", "occupied_points", "refine_transform", "wall_support"]

MAX_POINTS = 4000


#: The distance field is stored as uint16 in 1/DIST_STEPS px, truncated at 65535 / DIST_STEPS px:
#: a quarter of the memory of float32 (a 6000x6000 map: 72 MB, not 3 x 144 MB with the gradients).
DIST_STEPS = 256.0


#: The 8 neighbour offsets (dx, dy) the Sobel gradient samples, and which of them enter it.
_OFFSETS = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
_RING = np.array(_OFFSETS, np.float64)
_GX_POS = [_OFFSETS.index((1, o)) for o in (-1, 0, 1)]
_GX_NEG = [_OFFSETS.index((-1, o)) for o in (-1, 0, 1)]
_GY_POS = [_OFFSETS.index((o, 1)) for o in (-1, 0, 1)]
_GY_NEG = [_OFFSETS.index((o, -1)) for o in (-1, 0, 1)]
#: The Sobel derivative (weights 1, 2, 1 over 8) of the stored values, in px per px, as one
#: (2, 8) product with the ring: the field's values are integers, so the weighted sums are exact
#: in any order, and so is the scaling by a power of two.
_SOBEL_WEIGHTS = np.zeros((2, 8))
for _row, (_pos, _neg) in enumerate(((_GX_POS, _GX_NEG), (_GY_POS, _GY_NEG))):
    _SOBEL_WEIGHTS[_row, _pos] = (1.0, 2.0, 1.0)
    _SOBEL_WEIGHTS[_row, _neg] = (-1.0, -2.0, -1.0)
_SOBEL_UNIT = 1.0 / (8.0 * DIST_STEPS)
#: the ring's rows by their offset along x (resp. y): -1, 0, +1
_ROWS_BY_DX = [[i for i, (dx, _) in enumerate(_OFFSETS) if dx == o] for o in (-1, 0, 1)]
_ROWS_BY_DY = [[i for i, (_, dy) in enumerate(_OFFSETS) if dy == o] for o in (-1, 0, 1)]
#: remap wants maps no side of which reaches 32767 px.
_REMAP_MAX = 32767


@dataclass
class ChamferField:
    """Truncated distance (px) from every cell to the nearest occupied cell, in fixed point.

    ``dist`` holds ``min(d, 255.99) * DIST_STEPS`` as uint16; :meth:`sample` and
    :meth:`gradient` read it at sub-pixel positions (bilinear), the gradient by
    central differences, so no gradient images are stored. The lowest bit of a
    cell is set where the map has not observed it (:meth:`observed`): no
    second image, and the distance loses only 1/128 px.
    """

    dist: np.ndarray

    def observed(self, pts: np.ndarray) -> np.ndarray:
        """Whether the map observed the cell under each (N, 2) point (x, y); False outside it."""
        h, w = self.dist.shape[:2]
        xi = np.rint(pts[:, 0]).astype(np.int64)
        yi = np.rint(pts[:, 1]).astype(np.int64)
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        out = np.zeros(len(pts), dtype=bool)
        out[inside] = _observed_at(self.dist, xi[inside], yi[inside])
        return out

    def sample(self, pts: np.ndarray) -> np.ndarray:
        """Distances (px) at (N, 2) points (x, y)."""
        return _sample_xy(self.dist, pts[:, 0], pts[:, 1]) / DIST_STEPS

    def gradient(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d/dx, d/dy) of the distance at (N, 2) points: the 3x3 Sobel derivative, sampled.

        Sobel's smoothing across the derivative matters: plain central differences
        converge less well near the field's ridges.
        """
        n = len(pts)
        return _ring_gradient(
            self.dist, pts[:, 0], pts[:, 1], np.empty((8, n), np.float32), np.empty((8, n), np.float32)
        )


def chamfer_field(grid: GridMap) -> ChamferField:
    """Distance (px) from every cell to the nearest occupied cell (see :class:`ChamferField`)."""
    src = np.where(grid.occupied_mask(), np.uint8(0), np.uint8(255))
    dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    del src
    np.minimum(dist, 65535.0 / DIST_STEPS, out=dist)
    np.multiply(dist, DIST_STEPS, out=dist)
    field = dist.astype(np.uint16)
    del dist
    field &= np.uint16(0xFFFE)
    # observed: known cells only. Not their neighbours: a wall of b just beyond a's known
    # area is one a never saw, and counting it drags the alignment (measured: by 3 px mean)
    field |= (~grid.known_mask()).view(np.uint8).astype(np.uint16)
    return ChamferField(dist=field)


def occupied_points(grid: GridMap, max_points: int = MAX_POINTS) -> np.ndarray:
    """Up to ``max_points`` occupied cell centres (x, y), evenly subsampled, deterministic."""
    ys, xs = np.nonzero(grid.occupied_mask())
    pts = np.column_stack([xs, ys]).astype(np.float64)
    if len(pts) > max_points:
        idx = np.linspace(0, len(pts) - 1, max_points).astype(np.int64)
        pts = pts[idx]
    return pts


def _sample_xy(img: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    # remap wants maps no side of which reaches 32767: lay the points out in rows of 4096
    n = len(px)
    if n == 0:
        return np.zeros(0)
    if n <= 4096:  # one row: no padded copies
        mx1 = px.astype(np.float32).reshape(1, n)
        my1 = py.astype(np.float32).reshape(1, n)
        return cv2.remap(img, mx1, my1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0].astype(np.float64)
    cols = 4096
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = px
    my[:n] = py
    out = cv2.remap(
        img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return out.ravel()[:n].astype(np.float64)


def _ring_gradient(
    dist: np.ndarray, px: np.ndarray, py: np.ndarray, bx: np.ndarray, by: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) in px of the field ``dist`` at the points (px, py): its 8 neighbours in one
    remap, one row each, the maps built in (8, >= n) float32 buffers ``bx`` / ``by`` (per-call
    numpy overhead, not the remap, dominates at a few thousand points)."""
    n = len(px)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    mx, my = bx[:, :n], by[:, :n]
    # each row is the float64 coordinate plus its offset, rounded to float32 (as the points'
    # own are for the remap); three distinct rows per axis, copied
    for buf, coord, by_offset in ((mx, px, _ROWS_BY_DX), (my, py, _ROWS_BY_DY)):
        for offset, rows in zip((-1.0, 0.0, 1.0), by_offset, strict=True):
            buf[rows[0]] = coord + offset if offset else coord
            for row in rows[1:]:
                buf[row] = buf[rows[0]]
    if n < _REMAP_MAX:
        ring = cv2.remap(dist, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    else:
        step = _REMAP_MAX - 1
        ring = np.concatenate(
            [
                cv2.remap(
                    dist, mx[:, i : i + step], my[:, i : i + step], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
                )
                for i in range(0, n, step)
            ],
            axis=1,
        )
    g = (_SOBEL_WEIGHTS @ ring.astype(np.float64)) * _SOBEL_UNIT
    return g[0], g[1]


def _observed_at(dist: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """:meth:`ChamferField.observed` for points known to lie inside the field (the lowest bit unset)."""
    return (dist[np.rint(py).astype(np.int64), np.rint(px).astype(np.int64)] & 1) == 0


def refine_transform(
    field: ChamferField,
    points_b: np.ndarray,
    transform: np.ndarray,
    *,
    scale: float | None,
    start_tolerance: float = 6.0,
    end_tolerance: float = 2.0,
    iterations: int = 20,
    observed_only: bool = True,
    settled: Callable[[int, np.ndarray], bool] | None = None,
) -> tuple[np.ndarray, float, int]:
    """Refine a b -> a transform by chamfer alignment of b's occupied points onto a.

    Args:
        field: :func:`chamfer_field` of the fixed map a.
        points_b: occupied points of b (pixel coords), e.g. :func:`occupied_points`.
        transform: the initial 2x3 b -> a transform.
        scale: hold the scale at this value (rigid refinement) or None to refine it too.
        start_tolerance / end_tolerance: truncation distance (a px), shrinking per iteration.
        iterations: Gauss-Newton steps.
        observed_only: use only points on cells a observed (module docstring); False also
            pulls b's walls in a's unknown area onto a's nearest wall (a coarse hypothesis
            whose overlap is mostly unknown to a still reaches the nearest optimum).
        settled: called after each step with the step's index and the transform reached; True
            ends the refinement there (a caller that only asks where a refinement goes can stop
            it once the answer is known).

    Returns:
        (transform, rms, used): the refined transform, the RMS distance of the
        points within ``end_tolerance`` and how many there are. The initial
        transform is returned unchanged when too few points support it.
    """
    dist = field.dist
    h, w = dist.shape[:2]
    m = np.asarray(transform, np.float64).copy()
    a_, b_ = m[0, 0], m[1, 0]
    theta = math.atan2(b_, a_)
    s = math.hypot(a_, b_) if scale is None else float(scale)
    tx, ty = m[0, 2], m[1, 2]
    # the points as two rows: (2, 2) @ (2, n) gives the bits of (n, 2) @ (2, 2).T, faster, and
    # contiguous coordinates for everything after
    pts_t = np.ascontiguousarray(np.asarray(points_b, np.float64).reshape(-1, 2).T)
    x, y = pts_t[0], pts_t[1]
    n = len(x)
    # the same arithmetic, in the same order, as refine_transform always did (its results are
    # bit for bit what they were: a pair's verdict may hang on the last bit); only the work whose
    # result was not read (the observed test of points already rejected) and the per-step
    # overhead (maps, copies, small products) are gone
    mx = np.empty((8, n), np.float32)
    my = np.empty((8, n), np.float32)
    rot = np.empty((2, 2))
    ridge = 1e-6 * np.eye(3 if scale is not None else 4)
    jac_buf = np.empty((n, len(ridge)))

    def build() -> np.ndarray:
        c, sn = s * math.cos(theta), s * math.sin(theta)
        return np.array([[c, -sn, tx], [sn, c, ty]])

    for it in range(iterations):
        tol = start_tolerance + (end_tolerance - start_tolerance) * min(1.0, it / max(1, iterations // 2))
        c, sn = s * math.cos(theta), s * math.sin(theta)
        rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1] = c, -sn, sn, c
        px, py = rot @ pts_t + np.array([[tx], [ty]])
        inside = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        if np.count_nonzero(inside) < 30:
            break
        d = _sample_xy(dist, px, py) / DIST_STEPS
        use = inside & (d < tol)
        if observed_only:
            idx = np.flatnonzero(use)
            use[idx] = _observed_at(dist, px[idx], py[idx])
        ui = np.flatnonzero(use)
        if len(ui) < 30:
            break
        gx, gy = _ring_gradient(dist, px.take(ui), py.take(ui), mx, my)
        r = d.take(ui)
        xu, yu = x.take(ui), y.take(ui)
        jac = jac_buf[: len(ui)]  # C order, (used, unknowns): the layout the products always had
        jac[:, 0] = gx * (-sn * xu - c * yu) + gy * (c * xu - sn * yu)
        jac[:, 1] = gx
        jac[:, 2] = gy
        if scale is None:
            jac[:, 3] = gx * (math.cos(theta) * xu - math.sin(theta) * yu) + gy * (
                math.sin(theta) * xu + math.cos(theta) * yu
            )
        wgt = 1.0 / (1.0 + (r / tol) ** 2)  # Cauchy-like weights
        jtj = jac.T @ (jac * wgt[:, None]) + ridge
        delta = -np.linalg.solve(jtj, jac.T @ (wgt * r))
        theta += delta[0]
        tx += delta[1]
        ty += delta[2]
        if scale is None:
            s = max(1e-3, s + delta[3])
        if abs(delta[0]) < 1e-6 and abs(delta[1]) < 1e-3 and abs(delta[2]) < 1e-3 and it > iterations // 2:
            break
        if settled is not None and settled(it, build()):
            break

    refined = build()
    p = apply(refined, points_b)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    seen = field.observed(p) if observed_only else inside
    d = field.sample(p[seen]) if seen.any() else np.zeros(0)
    close = d[d < end_tolerance]
    if len(close) < 30:
        return np.asarray(transform, np.float64).copy(), float("nan"), len(close)
    return refined, float(np.sqrt(np.mean(close**2))), len(close)


def wall_support(
    field: ChamferField, points_b: np.ndarray, transform: np.ndarray, tolerance: float = 2.0
) -> np.ndarray:
    """The points of ``points_b`` that ``transform`` lays within ``tolerance`` px of a wall of
    the map ``field`` was made from (the correspondences of a pose found without features)."""
    return points_b[field.sample(apply(transform, points_b)) <= tolerance]
