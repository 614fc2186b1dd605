"""Correlative search of the b -> a transform, for pairs the features cannot align.

A small or sparse map (a sandbox of a few boxes, a corridor crop) may hold too few distinctive
corners for descriptor matching, while its walls still fix the alignment. When the scale is
known (the resolutions are trusted), :func:`correlative_hypotheses` scores every rotation (in
:data:`ROTATION_STEP_DEG` steps) and every translation of b on a, at the coarse resolution of
the rival search (:mod:`~fleetmesh.mapmerge.ambiguity`), with the same score: walls on walls
minus walls seen through free space (Olson's correlative scan matching, one DFT correlation per
rotation). The best-scoring poses of different rotations and places are returned, best first;
the caller refines and verifies them like feature hypotheses, and every other one that verifies
takes part in the ambiguity check, so a symmetric floor is still refused.

Coarse first: on maps of :data:`COARSE_MIN_SIDE` px or more, every rotation is first scored on a
grid :data:`COARSE_SHRINK` times coarser (under half the DFT work), and only the
:data:`COARSE_KEEP` best rotations and their neighbours are scored at the search's resolution,
the best :data:`TURN_KEEP` also turned by quarter and half turns. The true pose and its twins (a
half turn of a point-symmetric floor, a quarter turn of a square room, a shift by a room at the
same angle) score high on both grids, and a twin the coarse grid ranks above the truth brings
the truth's angle along, so they stay among the poses the rival check sees. (On a quarter of the
evaluation's searched crops, 1 of 84 searches lost the exhaustive search's best pose and 22 of
504 poses were missed, while the refined, verified outcome of every case stayed the same; a
twice-coarser grid without the turns lost the best pose in 6 and missed 74 poses.) Peaks are
looked for in the best-scoring rotations first, and no further once the poses kept cannot change
(each scores above every rotation not looked at): the very poses of looking at every rotation.
(Cheaper plans were tried and left out: each changes which poses a scale proposes, and with
them the rivals a pair is checked against. The best rotations of all candidate scales together
at full resolution, instead of each scale's own, brought a rival at another scale to light that
verifies as well, refusing one correctly merged crop; a first pass on a grid 3x coarser, or on
every other rotation, changed the full-resolution rotations of 1 to 8 of 200 searches.) Of the poses,
one refinement per optimum: a start that lies on a pose a neighbouring scale's start already
reached is that peak again, and a refinement that leaves the scale ladder (b shrunk onto a few
walls) is a failed start, neither verified nor a rival (a rival must verify to count).
"""

from __future__ import annotations

import heapq
import math
import zlib

import cv2
import numpy as np

from fleetmesh.mapmerge.ambiguity import correlation, layers, spectrum, wall_layers
from fleetmesh.mapmerge.grid import GridMap, coarsened
from fleetmesh.mapmerge.match import compose, invert, mean_shift, similarity_params
from fleetmesh.mapmerge.refine import ChamferField, refine_transform, wall_support
from fleetmesh.mapmerge.scales import SPREAD
from fleetmesh.mapmerge.verify import Verification, verify_pair

__all__ = ["MAX_POSES", "ROTATION_STEP_DEG", "SEARCH_SIDE", "correlative_hypotheses", "searched_candidates"]

#: a's longer side, in px of the coarse grid searched (coarser than the rival search's: every
#: rotation is scored, and the refinement starts from a tolerance of two coarse px).
SEARCH_SIDE = 96
#: Rotation step of the search; the chamfer refinement absorbs the rest.
ROTATION_STEP_DEG = 4.0
#: Poses returned (the best-scoring, non-maximum suppressed across rotations).
MAX_POSES = 6
#: Two poses closer than this (coarse px, and twice the rotation step) are one peak.
SUPPRESS_PX = 3


#: Coarse-first rotation search: angles are first scored on a grid this many times coarser,
#: and only the best :data:`COARSE_KEEP` of them (with their neighbours) at full resolution;
#: maps whose longer side is under :data:`COARSE_MIN_SIDE` px are searched at every angle.
COARSE_SHRINK = 1.5
COARSE_KEEP = 12
COARSE_MIN_SIDE = 2 * SEARCH_SIDE
#: The best this many coarse angles are also scored turned by quarter and half turns.
TURN_KEEP = 3

#: Score images kept for the peak search (of the best-scoring angles); others are scored again.
HELD_SCORES = 2 * MAX_POSES

_PEAK_KERNEL = np.ones((2 * SUPPRESS_PX + 1,) * 2, np.uint8)


def _dft_into(pad: np.ndarray, img: np.ndarray) -> np.ndarray:
    """:func:`~fleetmesh.mapmerge.ambiguity.spectrum` of ``img`` through a zeroed buffer whose
    corner every image of one search overwrites whole (no new zero-padded array per image)."""
    pad[: img.shape[0], : img.shape[1]] = img
    return cv2.dft(pad)


def _rotation(deg: float, scale: float, centre: tuple[float, float], out_centre: tuple[float, float]) -> np.ndarray:
    """2x3: rotate by ``deg`` and scale about ``centre``, landing it on ``out_centre``."""
    t = math.radians(deg)
    c, s = scale * math.cos(t), scale * math.sin(t)
    return np.array(
        [
            [c, -s, out_centre[0] - (c * centre[0] - s * centre[1])],
            [s, c, out_centre[1] - (s * centre[0] + c * centre[1])],
        ]
    )


class _Scorer:
    """The correlation score of b turned by any angle on a, at one coarse grid (a's longer side
    :data:`SEARCH_SIDE` / ``shrink`` px) and one b -> a ``scale``; a's spectra are made once."""

    def __init__(self, a: GridMap, b: GridMap, scale: float, shrink: float = 1.0) -> None:
        f = max(1.0, max(a.width, a.height) * shrink / SEARCH_SIDE)  # a px per coarse px
        ca, self.to_ca = coarsened(a, a.resolution * f)
        kb = max(1.0, f / max(scale, 1e-6))
        self.cb, self.to_cb = coarsened(b, b.resolution * kb)
        self.s = scale * kb / f  # coarse b px -> coarse a px
        self.side = math.ceil(math.hypot(self.cb.width, self.cb.height) * self.s) + 2
        a_occ, a_near, a_free = layers(ca)
        self.shape = (
            cv2.getOptimalDFTSize(ca.height + self.side + 2),
            cv2.getOptimalDFTSize(ca.width + self.side + 2),
        )
        # walls of b meet a's near-walls (+) or a's free space (-): one spectrum for both
        self.sa_walls, self.sa_occ = spectrum(a_near - a_free, self.shape), spectrum(a_occ, self.shape)
        self.centre = ((self.cb.width - 1) / 2.0, (self.cb.height - 1) / 2.0)
        self.out_centre = ((self.side - 1) / 2.0, (self.side - 1) / 2.0)
        self.pad = np.zeros(self.shape, np.float32)  # every turned b fills the same side x side corner

    def turn(self, deg: float) -> np.ndarray:
        """2x3: coarse b px -> b turned by ``deg`` in its side x side image."""
        return _rotation(deg, self.s, self.centre, self.out_centre)

    def score(self, deg: float) -> np.ndarray:
        """Score of every (wrapped) shift of b turned by ``deg``."""
        warped = cv2.warpAffine(
            self.cb.cells.view(np.uint8),
            self.turn(deg),
            (self.side, self.side),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=255,
        )
        b_occ, _, b_free = wall_layers(warped)
        return correlation(
            [(self.sa_walls, _dft_into(self.pad, b_occ), 1.0), (self.sa_occ, _dft_into(self.pad, b_free), -1.0)]
        )

    def pose(self, deg: float, y: int, x: int) -> np.ndarray:
        """The b -> a px transform of the score's peak at (y, x) of angle ``deg``."""
        ty = y if y < self.shape[0] - self.side else y - self.shape[0]
        tx = x if x < self.shape[1] - self.side else x - self.shape[1]
        shift = np.array([[1.0, 0.0, float(tx)], [0.0, 1.0, float(ty)]])
        # b px -> coarse b px -> turned, shifted coarse a px -> a px
        return compose(invert(self.to_ca), compose(shift, compose(self.turn(deg), self.to_cb)))


def _angles_to_score(a: GridMap, b: GridMap, scale: float) -> list[float]:
    """The angles the full-resolution search scores: every step when the maps are small, else
    the :data:`COARSE_KEEP` angles scoring best on a grid :data:`COARSE_SHRINK` times coarser
    and their neighbours (the true pose and its twins score high on both grids)."""
    every = [float(d) for d in np.arange(0.0, 360.0, ROTATION_STEP_DEG)]
    if max(a.width, a.height) < COARSE_MIN_SIDE:
        return every
    coarse = _Scorer(a, b, scale, COARSE_SHRINK)
    best = np.array([float(coarse.score(d).max()) for d in every])
    n = len(every)
    keep: set[int] = set()
    order = np.argsort(-best, kind="stable")
    for rank, i in enumerate(order[:COARSE_KEEP]):
        if best[i] <= 0:
            break
        # the best few also with their quarter and half turns: the twins the rival check needs
        # (and the truth, when the coarse grid ranks its twin above it)
        for turn in range(4) if rank < TURN_KEEP else (0,):
            j = int(i) + round(turn * 90.0 / ROTATION_STEP_DEG)
            keep.update(((j - 1) % n, j % n, (j + 1) % n))
    return [every[i] for i in sorted(keep)]


Peak = tuple[float, float, int, int]  # score, deg, y, x


def _local_peaks(score: np.ndarray, deg: float) -> list[Peak]:
    """The :data:`MAX_POSES` best local maxima above zero of one angle's score, best first."""
    local = cv2.compare(score, cv2.dilate(score, _PEAK_KERNEL), cv2.CMP_EQ)
    found = cv2.findNonZero(cv2.bitwise_and(local, (score > 0).view(np.uint8)))
    if found is None:
        return []
    xs, ys = found[:, 0, 0], found[:, 0, 1]  # in np.nonzero's (row-major) order
    top = np.argsort(-score[ys, xs], kind="stable")[:MAX_POSES]
    return [(float(score[ys[i], xs[i]]), deg, int(ys[i]), int(xs[i])) for i in top]


def _suppressed(peaks: list[tuple[Peak, int, int]]) -> list[Peak]:
    """The :data:`MAX_POSES` best of ``peaks`` (each with its angle's index and its rank there,
    the order ties are taken in), none within :data:`SUPPRESS_PX` and twice the rotation step
    of a better one."""
    kept: list[Peak] = []
    for p, _, _ in sorted(peaks, key=lambda e: (-e[0][0], e[1], e[2])):
        if len(kept) == MAX_POSES:
            break
        if any(
            abs((p[1] - q[1] + 180.0) % 360.0 - 180.0) <= 2 * ROTATION_STEP_DEG
            and abs(p[2] - q[2]) <= SUPPRESS_PX
            and abs(p[3] - q[3]) <= SUPPRESS_PX
            for q in kept
        ):
            continue
        kept.append(p)
    return kept


def correlative_hypotheses(a: GridMap, b: GridMap, scale: float) -> list[np.ndarray]:
    """Up to :data:`MAX_POSES` b -> a pixel transforms at the b -> a pixel ``scale``, best
    first (module docstring); empty when no pose scores above zero."""
    scorer = _Scorer(a, b, scale)
    angles = _angles_to_score(a, b, scale)
    # every angle's best score first, the scores themselves kept of the best few angles only
    # (a large b makes large score images); peaks are then looked for angle by angle, the best
    # first, until the poses kept cannot change: MAX_POSES kept, each scoring above every angle
    # not yet looked at (the same poses as looking at every angle, in the same order)
    best: list[float] = []
    held: list[tuple[float, int, np.ndarray]] = []  # a min-heap of (best, -index, score)
    for i, deg in enumerate(angles):
        score = scorer.score(deg)
        best.append(float(score.max()))
        heapq.heappush(held, (best[-1], -i, score))
        if len(held) > HELD_SCORES:
            heapq.heappop(held)
    kept_scores = {-i: score for _, i, score in held}
    peaks: list[tuple[Peak, int, int]] = []
    for i in sorted(range(len(angles)), key=lambda k: -best[k]):
        if best[i] <= 0:
            break
        if len(peaks) >= MAX_POSES and len(kept := _suppressed(peaks)) == MAX_POSES and kept[-1][0] > best[i]:
            break
        score = kept_scores[i] if i in kept_scores else scorer.score(angles[i])
        peaks += [(p, i, r) for r, p in enumerate(_local_peaks(score, angles[i]))]
    return [scorer.pose(deg, y, x) for _, deg, y, x in _suppressed(peaks)]


#: A pose found without feature support must pass these stricter thresholds (those of a weak
#: feature hypothesis) and show this much overlap: a global search sees every twin of a floor.
SEARCH_MIN_ACCEPTANCE = 0.97
SEARCH_MIN_WALL_AGREEMENT = 0.9
SEARCH_MIN_OVERLAP_FRACTION = 0.25

#: Two refinements ending this close (mean px of a over b's walls) reached one optimum.
SAME_PX = 1.0
#: Points of b the test "this start is a pose already refined" compares by (a spread subsample).
PROBE_POINTS = 256


Found = tuple[np.ndarray, float, Verification, np.ndarray]
_last: dict[tuple, tuple[list[Found], list[tuple[np.ndarray, Verification]]]] = {}


def _key(a: GridMap, b: GridMap, scales: tuple[float, ...], rigid: bool) -> tuple:
    crc = zlib.crc32
    return (a.cells.shape, b.cells.shape, crc(a.cells.tobytes()), crc(b.cells.tobytes()), scales, rigid)


def searched_candidates(
    a: GridMap, b: GridMap, field_a: ChamferField, points_b: np.ndarray, scales: tuple[float, ...], *, rigid: bool
) -> tuple[list[Found], list[tuple[np.ndarray, Verification]]]:
    """The poses of :func:`correlative_hypotheses` at each of ``scales`` (b -> a px), refined
    (``rigid``: at that scale; else the scale too) and verified.

    Returns (found, rivals): found are (transform, rms, verification, supporting points of b)
    that pass the stricter thresholds above; rivals are (transform, verification) of the
    other poses, for the ambiguity check. The merger's later attempts on the same maps ask
    again with other features: the last answer is kept.
    """
    key = _key(a, b, tuple(round(x, 9) for x in scales), rigid)
    if key in _last:
        return _last[key]
    found: list[Found] = []
    rivals: list[tuple[np.ndarray, Verification]] = []
    f = max(1.0, max(a.width, a.height) / SEARCH_SIDE)
    probe = points_b[:: max(1, len(points_b) // PROBE_POINTS)]
    refined: list[np.ndarray] = []
    for scale in scales:
        for m0 in correlative_hypotheses(a, b, scale):
            if any(mean_shift(m0, m, probe) <= SUPPRESS_PX * f for m in refined):
                # the start lies on an optimum a start at a neighbouring scale already reached
                # (the peak again, as the suppression within one scale would have it): its
                # refinement would end there too
                continue
            m, rms, _ = refine_transform(
                field_a,
                points_b,
                m0,
                scale=scale if rigid else None,
                start_tolerance=2.0 * f + 4.0,
                observed_only=False,
            )
            if not rigid and not 1.0 / SPREAD <= similarity_params(m)[3] / scale <= SPREAD:
                # the refinement left the ladder (shrinking b onto a few walls fits them all):
                # a failed start, not a pose that could verify or rival one
                continue
            if any(mean_shift(m, r, probe) <= SAME_PX for r in refined):
                continue  # another start's refinement ended here already: one optimum
            refined.append(m)
            v = verify_pair(a, b, m)
            strong = (
                v.ok
                and (v.acceptance or 0.0) >= SEARCH_MIN_ACCEPTANCE
                and (v.wall_agreement or 0.0) >= SEARCH_MIN_WALL_AGREEMENT
                and v.overlap_fraction >= SEARCH_MIN_OVERLAP_FRACTION
            )
            if strong:
                found.append((m, rms, v, wall_support(field_a, points_b, m)))
            else:
                rivals.append((m, v))
    _last.clear()
    _last[key] = (found, rivals)
    return found, rivals
