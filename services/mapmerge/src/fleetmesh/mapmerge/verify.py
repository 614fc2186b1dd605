"""Verification of a pair transform by the agreement of the two maps' cells.

After warping one map onto the other (into the finer of the two frames, with
nearest-neighbour sampling), only cells *both* maps know are compared:

* agreement: both free; or occupied in one map with an occupied cell of the
  other within the tolerance (walls a pixel or two apart still agree);
* disagreement: occupied in one map where the other is free with no occupied
  cell within the tolerance.

The tolerance is :data:`TOLERANCE` px of the finer frame, and at least half a cell of the
coarser map (:func:`tolerance_px`): a wall of the coarser map is only known to within half
its cell, which past 4x is over 2 fine px, so a fixed tolerance counts the true pose's walls,
off by a fraction of a coarse cell, as contradictions. For the same reason the overlap must
hold :data:`MIN_OVERLAP_CELLS` of the coarser map's own cells.

The acceptance index (Carpin, *Fast and accurate map merging for multi-robot
systems*, 2008) is ``agree / (agree + disagree)``. Free space dominates it, so
the *wall agreement* (the same ratio over occupied cells only) is checked too:
it is what a plausible but wrong alignment of a repetitive warehouse fails.
A pair is accepted only with enough overlap, enough occupied cells in it, and
both ratios above their thresholds.

Not every disagreement weighs the same. A wall cell a pixel or two beyond the tolerance, or
at the edge of what the other map observed (where a grazing ray marked a cell free), is what
two maps of one building at the true alignment show too. A wall that lands *deep* in the other
map's observed free space (more than :data:`DEEP_PX` from any of its walls and more than
``TOLERANCE`` inside its free area) is one the other robot's lidar saw straight through: it
cannot be there. The contradicting wall pieces that reach that deep (all their cells: a wall
is one piece of evidence, its shallow ends included) are counted on their own as *deep
contradictions*
(:attr:`Verification.deep_contradictions`); they are the strong evidence against a pose that
the rival check (:mod:`~fleetmesh.mapmerge.ambiguity`) weighs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from fleetmesh.mapmerge.grid import FREE_MAX, OCCUPIED_MIN, GridMap
from fleetmesh.mapmerge.match import compose, invert

__all__ = [
    "DEEP_PX",
    "MIN_ACCEPTANCE",
    "MIN_OVERLAP_CELLS",
    "MIN_OVERLAP_FRACTION",
    "MIN_WALL_AGREEMENT",
    "Verification",
    "tolerance_px",
    "verify_pair",
]

#: Cells (in the finer frame) both maps must know; as many of the coarser map's own cells too
#: (a map shrunk onto a handful of the other's cells shows nothing, whatever the tolerance).
MIN_OVERLAP_CELLS = 400
#: ... and that as a fraction of the smaller map's known area.
MIN_OVERLAP_FRACTION = 0.03
#: Occupied cells (of either map) the overlap must contain.
MIN_OCCUPIED_OVERLAP = 40
#: Minimum acceptance index agree / (agree + disagree).
MIN_ACCEPTANCE = 0.95
#: Minimum agreement over occupied cells only.
MIN_WALL_AGREEMENT = 0.8
#: Walls this many px apart (finer frame) still agree, for maps of one resolution; see
#: :func:`tolerance_px` for maps of two.
TOLERANCE = 2
#: A contradicting wall this many px (finer frame) from the other map's walls, and more than
#: the tolerance inside its free area, is a deep contradiction (twice the tolerance: beyond
#: any misregistration the tolerance allows for); it grows with the tolerance.
DEEP_PX = 2 * TOLERANCE
#: The overlap is compared in strips of this many rows (bounded memory on large maps).
STRIP_ROWS = 512


@dataclass
class Verification:
    """The outcome of :func:`verify_pair`."""

    acceptance: float | None
    wall_agreement: float | None
    overlap: int
    overlap_fraction: float
    occupied_overlap: int
    ok: bool
    reason: str
    #: cells where one map's wall meets the other's free space (no wall within the tolerance)
    contradictions: int = 0
    #: metres per cell of the frame compared in (the finer map's, measured by map a's resolution:
    #: in ``"free"`` mode b's declared resolution is not trusted)
    cell_m: float = 0.0
    #: wall cells of either map with a wall of the other within the tolerance
    support: int = 0
    #: contradictions deep in the other map's observed free space (module docstring), once
    #: counted; None until :attr:`deep_contradictions` is first read (it costs a pass of its own)
    deep: int | None = None
    #: counts them (None: there are none)
    count_deep: Callable[[], int] | None = field(default=None, repr=False, compare=False)
    #: cells of the frame compared in per cell of the coarser map, along a side (>= 1)
    ratio: float = 1.0

    @property
    def deep_contradictions(self) -> int:
        """Contradictions deep in the other map's observed free space (module docstring)."""
        if self.deep is None:
            self.deep = self.count_deep() if self.count_deep is not None else 0
            self.count_deep = None  # the maps it read are no longer held
        return self.deep

    def wall_m(self, cells: float) -> float:
        """Metres of wall that ``cells`` compared cells stand for: a wall is about two cells of
        the coarser map thick (``2 * ratio`` cells of the frame compared in), and each of the
        coarser map's cells is one observation, however many finer cells it covers.

        Counted in the finer frame alone (``cells * cell_m / 2``), a coarse map's wall enlarged
        ``ratio`` times would weigh ``ratio ** 2`` times more than the same wall at one resolution:
        a rival a coarse cell off would read as metres of contradicted wall.
        """
        return cells * self.cell_m / (2.0 * self.ratio)

    @property
    def evidence_m(self) -> float:
        """Net wall evidence, in metres: supported minus contradicted wall cells (:meth:`wall_m`)."""
        return self.wall_m(self.support - self.contradictions)

    @property
    def acceptance_ok(self) -> bool:
        """Whether the acceptance index reaches :data:`MIN_ACCEPTANCE`."""
        return self.acceptance is not None and self.acceptance >= MIN_ACCEPTANCE


def tolerance_px(scale: float) -> int:
    """Walls this many px apart still agree when the coarser map's cells are ``scale`` (>= 1)
    of the finer frame's: :data:`TOLERANCE`, and at least half a coarse cell.

    A wall of the coarser map is only known to within half its cell, ``scale / 2`` fine px,
    and a pose fitted to it is off by a fraction of a coarse cell, ``scale`` times that in the
    finer frame; the fixed tolerance covers that up to 4x.
    """
    return max(TOLERANCE, math.ceil(scale / 2.0 - 0.05))  # a scale fitted a hair above 4: still 2


def _warp_into(moving: GridMap, m: np.ndarray, fixed: GridMap) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Warp ``moving`` into ``fixed``'s frame, cropped to the overlap window.

    Returns (fixed_crop, moving_warped, x0, y0) as uint8 views of int8 cells.
    """
    h, w = moving.height, moving.width
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    moved = corners @ m[:, :2].T + m[:, 2]
    x0 = max(0, math.floor(moved[:, 0].min()))
    y0 = max(0, math.floor(moved[:, 1].min()))
    x1 = min(fixed.width, math.ceil(moved[:, 0].max()) + 1)
    y1 = min(fixed.height, math.ceil(moved[:, 1].max()) + 1)
    if x1 <= x0 or y1 <= y0:
        empty = np.zeros((0, 0), np.uint8)
        return empty, empty, x0, y0
    shifted = compose(np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0]]), m)
    warped = cv2.warpAffine(
        moving.cells.view(np.uint8),
        shifted,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    )
    return fixed.cells.view(np.uint8)[y0:y1, x0:x1], warped, x0, y0


def _classes(u8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    occ = (u8 >= OCCUPIED_MIN) & (u8 <= 100)
    free = u8 <= FREE_MAX
    return occ, free


def _reaching(bad: np.ndarray, seeds: np.ndarray, rows: slice) -> int:
    """Cells (within ``rows``) of the connected pieces of ``bad`` that contain a ``seeds`` cell:
    a contradicting wall is one piece of evidence, its shallow ends included."""
    if not seeds.any():
        return 0
    n, labels = cv2.connectedComponents(bad.view(np.uint8), connectivity=8)
    reached = np.zeros(n, bool)
    reached[labels[seeds]] = True
    reached[0] = False
    return int(np.count_nonzero(reached[labels[rows]]))


def _strip(fixed: np.ndarray, moving: np.ndarray, top: int, margin: int, tol: int) -> tuple[slice, list[np.ndarray]]:
    """Rows top..top+STRIP_ROWS read with ``margin`` rows either side (so that dilations see
    across the strip's edges): the strip's rows within them, and occupied, free and near-wall
    (within ``tol`` px) masks of the fixed (1) and moving (2) maps."""
    lo, hi = max(0, top - margin), min(fixed.shape[0], top + STRIP_ROWS + margin)
    occ1, free1 = _classes(fixed[lo:hi])
    occ2, free2 = _classes(moving[lo:hi])
    k = np.ones((2 * tol + 1, 2 * tol + 1), np.uint8)
    near1 = cv2.dilate(occ1.view(np.uint8), k).view(bool)
    near2 = cv2.dilate(occ2.view(np.uint8), k).view(bool)
    rows = slice(top - lo, top - lo + min(STRIP_ROWS, fixed.shape[0] - top))
    return rows, [occ1, free1, near1, occ2, free2, near2]


def _strip_counts(fixed: np.ndarray, moving: np.ndarray, top: int, tol: int) -> np.ndarray:
    """(overlap, free agree, occupied agree, disagree, occupied overlap) over rows top..top+STRIP_ROWS."""
    rows, masks = _strip(fixed, moving, top, tol, tol)
    occ1, free1, near1, occ2, free2, near2 = (x[rows] for x in masks)
    both = (occ1 | free1) & (occ2 | free2)
    return np.array(
        [
            np.count_nonzero(both),
            np.count_nonzero(free1 & free2),
            np.count_nonzero(occ1 & near2 & both) + np.count_nonzero(occ2 & near1 & both),
            np.count_nonzero(occ1 & free2 & ~near2) + np.count_nonzero(occ2 & free1 & ~near1),
            np.count_nonzero((occ1 | occ2) & both),
        ],
        np.int64,
    )


def _strip_deep(fixed: np.ndarray, moving: np.ndarray, top: int, tol: int) -> int:
    """Deep contradictions (module docstring) over rows top..top+STRIP_ROWS."""
    deep_px = DEEP_PX * tol // TOLERANCE
    rows, (occ1, free1, near1, occ2, free2, near2) = _strip(fixed, moving, top, deep_px, tol)
    k = np.ones((2 * tol + 1, 2 * tol + 1), np.uint8)
    kd = np.ones((2 * deep_px + 1, 2 * deep_px + 1), np.uint8)
    deep = 0
    for occ, other_occ, other_free, other_near in ((occ1, occ2, free2, near2), (occ2, occ1, free1, near1)):
        bad = occ & other_free & ~other_near
        if not bad[rows].any():
            continue
        far = cv2.dilate(other_occ.view(np.uint8), kd).view(bool)
        inside = cv2.erode(other_free.view(np.uint8), k, borderValue=0).view(bool)
        deep += _reaching(bad, bad & ~far & inside, rows)
    return deep


def verify_pair(a: GridMap, b: GridMap, transform: np.ndarray) -> Verification:
    """Check a b -> a pixel transform by the agreement of the maps' cells in their overlap."""
    m = np.asarray(transform, np.float64)
    scale = math.sqrt(abs(float(np.linalg.det(m[:, :2]))))
    if scale >= 1.0:
        fixed_crop, warped, _, _ = _warp_into(b, m, a)
        known_fixed, known_moving = a.known_cells(), b.known_cells() * scale * scale
        cell_m = a.resolution
    else:
        fixed_crop, warped, _, _ = _warp_into(a, invert(m), b)
        known_fixed, known_moving = b.known_cells(), a.known_cells() / (scale * scale)
        cell_m = a.resolution * scale  # b's cells by a's metric (b's own may be wrong: "free" mode)
    ratio = max(scale, 1.0 / scale)
    tol = tolerance_px(ratio)
    if fixed_crop.size == 0:
        return Verification(None, None, 0, 0.0, 0, False, "the transform leaves no overlap")
    counts = np.zeros(5, np.int64)
    for top in range(0, fixed_crop.shape[0], STRIP_ROWS):
        counts += _strip_counts(fixed_crop, warped, top, tol)
    overlap, free_agree, occ_agree, disagree, occupied_overlap = (int(c) for c in counts)

    def deep() -> int:  # counted only when asked for: only the rival check weighs it
        return sum(_strip_deep(fixed_crop, warped, top, tol) for top in range(0, fixed_crop.shape[0], STRIP_ROWS))

    smaller = max(1.0, min(known_fixed, known_moving))
    fraction = overlap / smaller
    total = free_agree + occ_agree + disagree
    acceptance = (free_agree + occ_agree) / total if total else None
    walls = occ_agree + disagree
    wall_agreement = occ_agree / walls if walls else None

    def result(ok: bool, reason: str) -> Verification:
        return Verification(
            acceptance,
            wall_agreement,
            overlap,
            fraction,
            occupied_overlap,
            ok,
            reason,
            disagree,
            cell_m,
            occ_agree,
            None,
            deep if disagree else None,
            ratio,
        )

    if min(overlap, overlap / ratio**2) < MIN_OVERLAP_CELLS or fraction < MIN_OVERLAP_FRACTION:
        return result(False, f"overlap too small ({overlap} cells, {fraction:.1%} of the smaller map)")
    if occupied_overlap < MIN_OCCUPIED_OVERLAP:
        return result(False, f"too little structure in the overlap ({occupied_overlap} occupied cells)")
    if acceptance is None or acceptance < MIN_ACCEPTANCE:
        return result(False, f"acceptance index {acceptance or 0.0:.3f} below {MIN_ACCEPTANCE}")
    if wall_agreement is None or wall_agreement < MIN_WALL_AGREEMENT:
        return result(False, f"wall agreement {wall_agreement or 0.0:.3f} below {MIN_WALL_AGREEMENT}")
    return result(True, "verified")
