"""Rival alignments of a verified pair: can the accepted transform be told apart from its twins?

Feature matching proposes one alignment, and verification checks that alignment alone. On a
floor with rows of equal rooms, or a floor that is (nearly) symmetric under a half or quarter
turn, a *different* alignment can fit the overlap as well: a shift by one room, or the turned
twin. RANSAC rarely proposes those (the descriptors of the true match win), so the ambiguity
must be looked for on purpose. :func:`find_rivals` does it as a correlative scan matcher
(Olson, *Real-time correlative scan matching*, 2009) over the whole of map a:

1. b, placed by the accepted transform, and a are rendered at a coarse search resolution
   (:data:`SEARCH_SIDE` px for a's longer side) as three layers: walls, walls within the
   tolerance, and free space away from walls.
2. For b as placed and turned by 90, 180 and 270 degrees (the near-symmetries of a floor
   plan), one correlation (DFTs, a's computed once) scores every translation at once:
   ``walls of b on walls of a - free of b on walls of a - walls of b on free of a``, i.e. the
   evidence for an alignment minus its free-space contradictions (a wall seen through
   free space cannot be there).
3. The best-scoring translations other than the accepted one (non-maximum suppressed, at
   least :data:`RIVAL_SHARE` of the accepted alignment's score) are refined by chamfer
   alignment at full resolution and verified like any hypothesis.

:func:`indistinguishable` then asks whether the walls *prove* the rival wrong. Support (a wall
of one map on a wall of the other) only shows that an alignment is consistent, and a larger
overlap collects more of it, right or wrong: on partial maps the turned twin of a floor often
covers more of a's known area than the true, partial overlap. What rules an alignment out is a
*contradiction*: a wall of one map where the other map saw free space, with no wall within the
tolerance (the lidar saw through where the wall would be). So a rival that passes verification
on its own (it could have been accepted instead: enough overlap, walls and agreement) is told
apart only if it contradicts at least :data:`MIN_CONTRADICTION_M` metres of wall more than the
accepted one, or is :func:`dominated` by it; otherwise the pair is ambiguous and refused with
its reason. A rival is never taken instead for its support (its larger overlap may be what makes
it look better); only one that :func:`refutes` the accepted alignment (far fewer contradictions,
in number and in share) is. The bar is in metres, not a share, so it is stricter the less the overlap shows: a
small overlap holds few walls for a rival to contradict, and that is where every wrong merge of
symmetric floors was found (overlap 5-12 %). Repeated rooms are resolved when the overlap holds
walls that differ (a row's end, a door placed otherwise, a stair core).

Both are weighed fairly: wall metres are counted in the coarser map's cells by map a's metric
(:meth:`~fleetmesh.mapmerge.verify.Verification.wall_m`: enlarged k times, a coarse map's wall
is the same evidence, not k^2 times more), and a rival that would be told apart is first
:func:`polished`: refined on all of b's walls as finely as the accepted alignment, so that it is
not told apart by the contradictions of its own imprecision.

Contradictions are not all alike (:mod:`~fleetmesh.mapmerge.verify`): one a pixel beyond the
tolerance or at the edge of what a robot observed is what the true alignment shows too, so the
bar above is high. A wall landing *deep* in the other map's observed free space (a
:attr:`~fleetmesh.mapmerge.verify.Verification.deep_contradictions` cell) is one the other
lidar saw straight through, and the true alignment of two maps of one building shows next to
none. So a rival is also told apart (:func:`twins`) when it contradicts at least
:data:`MIN_DEEP_M` metres of wall more *deeply* than the accepted alignment, provided the
accepted one is itself not deeply contradicted (less than that); and a rival that is not deeply
contradicted, fits with the strict thresholds of :func:`refutes` and finds the accepted one
deeply contradicted that much refutes it (:func:`refutes_deeply`). Evidence this strong only
settles the rivals that were found, though: a twin that covers more of a than the true,
partial overlap can leave the true alignment scoring below :data:`RIVAL_SHARE`, unseen, and on
a periodic floor many shifts outscore it. When depth decided anything (a rival told apart only
by depth, a best refuted by depth), the caller therefore searches again, wider
(:data:`WIDE_SHARE`, :data:`WIDE_RIVALS`) among the candidates that contradict about as little as
the accepted alignment, and every rival found must be told apart too. Depth is weighed only for a feature hypothesis
(the caller's rule): a pose the correlative search found by the walls alone was chosen among
every twin by the same walls, and on a periodic or point-symmetric floor the best-fitting twin
is not deeply contradicted either, while the truth may lie where the other map has not looked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge.grid import FREE_MAX, OCCUPIED_MIN, GridMap, coarsened
from fleetmesh.mapmerge.match import apply, compose, invert, mean_shift, similarity_params
from fleetmesh.mapmerge.refine import ChamferField, refine_transform
from fleetmesh.mapmerge.verify import TOLERANCE, Verification, verify_pair

__all__ = [
    "MIN_CONTRADICTION_M",
    "MIN_DEEP_M",
    "RIVAL_SHARE",
    "SEARCH_SIDE",
    "WIDE_RIVALS",
    "WIDE_SHARE",
    "Rival",
    "contradiction_gap_m",
    "deep_gap_m",
    "deep_m",
    "dominated",
    "find_rivals",
    "indistinguishable",
    "polished",
    "refutes",
    "refutes_deeply",
    "told_apart_by_depth",
    "twins",
]

#: a's longer side, in px of the coarse search grid.
SEARCH_SIDE = 160
#: A translation scoring at least this share of the accepted alignment's score is a candidate rival.
RIVAL_SHARE = 0.25
#: Candidate rivals refined and verified per pair (the best-scoring ones).
MAX_RIVALS = 8
#: A rival is refined on at most this many of b's occupied points, for this many steps: it only
#: has to reach its local optimum well enough to be verified (walls agree within 2 px).
RIVAL_POINTS = 1500
RIVAL_STEPS = 10
#: A rival that would be told apart is refined as finely as :mod:`~fleetmesh.mapmerge.accuracy`
#: settles the accepted alignment (:func:`polished`), from close by.
POLISH_START_TOLERANCE = 4.0
POLISH_END_TOLERANCE = 1.0
POLISH_STEPS = 30
#: A rival is told apart only when it contradicts at least this many metres of wall more than the accepted one.
MIN_CONTRADICTION_M = 1.0
#: ... or this many metres more wall deep in the other map's free space (a deep contradiction
#: is the lidar seeing through a wall: half the bar of contradictions of any kind).
MIN_DEEP_M = 0.5
#: The wider search when a rival was told apart only by depth: every translation scoring this
#: share of the accepted alignment's, up to this many rivals.
WIDE_SHARE = 0.05
WIDE_RIVALS = 16
#: ... or when the accepted alignment lays at least this share of the smaller map on the other's
#: known cells (nearly all of it: a twin covering more than a partial true overlap is the case
#: support misjudges) and supports this many times the rival's walls, contradicting no more.
DOMINANCE_MIN_OVERLAP = 0.8
DOMINANCE = 2.5
#: A rival refutes the accepted alignment (:func:`refutes`) only with this wall agreement and
#: overlap (share of the smaller map), and when the accepted one's share of contradicted wall
#: cells is at least this many times the rival's.
REFUTE_MIN_WALL_AGREEMENT = 0.9
REFUTE_MIN_OVERLAP = 0.25
REFUTE_SHARE = 2.0


@dataclass
class Rival:
    """A rival alignment: its b -> a transform, the quarter turn it came from and its verification."""

    transform: np.ndarray
    quarter_turns: int
    verification: Verification


#: uint8 view of a grid's int8 cell -> 1 where occupied / free (GridMap.occupied_mask / free_mask).
_OCC_LUT = np.zeros(256, np.uint8)
_OCC_LUT[OCCUPIED_MIN:128] = 1
_FREE_LUT = np.zeros(256, np.uint8)
_FREE_LUT[: FREE_MAX + 1] = 1


def wall_layers(cells_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(walls, walls dilated by one px, free away from walls) of a grid's cells (their uint8 view)
    as uint8 0/1 images (the DFT takes them as they are)."""
    occ = cv2.LUT(cells_u8, _OCC_LUT)
    near = cv2.dilate(occ, np.ones((3, 3), np.uint8))
    return occ, near, cv2.bitwise_and(cv2.LUT(cells_u8, _FREE_LUT), cv2.bitwise_not(near))


def layers(grid: GridMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`wall_layers` of ``grid`` as float32 0/1 images."""
    occ, near, free = wall_layers(grid.cells.view(np.uint8))
    return occ.astype(np.float32), near.astype(np.float32), free.astype(np.float32)


def _rot90(k: int, w: int, h: int) -> np.ndarray:
    """The 2x3 pixel map of ``np.rot90(img, k)`` for an image w wide and h high (old -> new)."""
    m = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for _ in range(k % 4):
        m = compose(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, w - 1.0]]), m)  # (x, y) -> (y, w - 1 - x)
        w, h = h, w
    return m


def spectrum(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The DFT (OpenCV's packed real format) of ``img`` zero-padded to ``shape``."""
    padded = np.zeros(shape, np.float32)
    padded[: img.shape[0], : img.shape[1]] = img
    return cv2.dft(padded)


def correlation(terms: list[tuple[np.ndarray, np.ndarray, float]]) -> np.ndarray:
    """sum of ``weight * C`` over (fixed spectrum, moving spectrum, weight), where
    ``C[t] = sum_x fixed[x + t] * moving[x]`` for every shift t (wrapped): one inverse DFT."""
    total: np.ndarray | None = None
    for fa, fb, weight in terms:
        part = cv2.mulSpectrums(fa, fb, 0, conjB=True)
        if total is not None and weight in (1.0, -1.0):
            # adding or subtracting in place: the values of scaling by +-1 and adding, one pass fewer
            np.add(total, part, out=total) if weight == 1.0 else np.subtract(total, part, out=total)
            continue
        if weight != 1.0:
            np.multiply(part, np.float32(weight), out=part)
        total = part if total is None else np.add(total, part, out=total)
    assert total is not None
    return cv2.idft(total, flags=cv2.DFT_SCALE | cv2.DFT_REAL_OUTPUT)


def find_rivals(
    a: GridMap,
    b: GridMap,
    accepted: np.ndarray,
    field_a: ChamferField,
    points_b: np.ndarray,
    *,
    scale: float | None,
    different_px: float,
    share: float = RIVAL_SHARE,
    max_rivals: int = MAX_RIVALS,
    skip: tuple[np.ndarray, ...] = (),
    fewest_contradictions: bool = False,
) -> list[Rival]:
    """Rival alignments of b on a (see the module docstring), each refined and verified.

    ``accepted`` is the verified b -> a pixel transform; ``scale`` holds the refinement's
    scale (rigid) or None; rivals whose mean displacement of b's occupied points from the
    accepted transform is within ``different_px`` (a px) are the same alignment and skipped.
    """
    s = similarity_params(accepted)[3]
    f = max(1.0, max(a.width, a.height) / SEARCH_SIDE)  # a px per coarse px
    ca, to_ca = coarsened(a, a.resolution * f)
    # b at the coarse scale, placed by the accepted transform (rotation and scale applied)
    cb, to_cb = coarsened(b, b.resolution * max(1.0, f / max(s, 1e-6)))
    place = compose(to_ca, compose(accepted, invert(to_cb)))  # coarse b px -> coarse a px
    corners = np.array([[0, 0], [cb.width, 0], [0, cb.height], [cb.width, cb.height]], float) - 0.5
    moved = apply(place, corners)
    lo = np.floor(moved.min(axis=0))
    size = (int(np.ceil(moved.max(axis=0)[0] - lo[0])) + 1, int(np.ceil(moved.max(axis=0)[1] - lo[1])) + 1)
    crop = compose(np.array([[1.0, 0.0, -lo[0]], [0.0, 1.0, -lo[1]]]), place)
    warped = cv2.warpAffine(
        cb.cells.view(np.uint8), crop, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=255
    ).view(np.int8)
    pb = GridMap(warped, ca.resolution)
    a_occ, a_near, a_free = layers(ca)
    b_occ, _, b_free = layers(pb)
    side = max(pb.height, pb.width)  # room for every shift of b turned any way, without wrapping
    shape = (cv2.getOptimalDFTSize(ca.height + side + 2), cv2.getOptimalDFTSize(ca.width + side + 2))
    sa_near, sa_occ, sa_free = (spectrum(x, shape) for x in (a_near, a_occ, a_free))
    # the accepted alignment puts pb's pixel (0, 0) at lo in coarse a px
    base = (round(float(lo[1])) % shape[0], round(float(lo[0])) % shape[1])

    cands: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # score, turn, y, x
    best_share = 0.0
    best_score = 0.0
    radius = max(1, math.ceil(different_px / f))
    turned: list[tuple[int, int, np.ndarray]] = []
    for k in range(4):
        bo, bf = np.rot90(b_occ, k), np.rot90(b_free, k)
        sbo, sbf = spectrum(bo, shape), spectrum(bf, shape)
        score = correlation([(sa_near, sbo, 1.0), (sa_occ, sbf, -1.0), (sa_free, sbo, -1.0)])
        contra = correlation([(sa_occ, sbf, 1.0), (sa_free, sbo, 1.0)]) if fewest_contradictions else None
        if k == 0:
            best_score = float(score[base])
            if best_score <= 0:
                return []
            if contra is not None:
                best_share = max(float(contra[base]), 1.0) / best_score
            # the accepted alignment and its immediate neighbourhood are not rivals
            y, x = base
            score[max(0, y - radius) : y + radius + 1, max(0, x - radius) : x + radius + 1] = -np.inf
        peaks = (score == cv2.dilate(score, np.ones((2 * radius + 1,) * 2, np.uint8))) & (score >= share * best_score)
        if contra is not None:
            # only the twins that could be the truth: contradicting, per unit of score, not
            # REFUTE_SHARE times more than the accepted alignment (the largest of them first)
            peaks &= contra <= REFUTE_SHARE * best_share * np.maximum(score, 0.0)
        ys, xs = np.nonzero(peaks)
        cands.append((score[ys, xs], np.full(len(ys), k), ys, xs))
        turned.append((bo.shape[0], bo.shape[1], _rot90(k, pb.width, pb.height)))
    scores, turns, ys, xs = (np.concatenate(c) for c in zip(*cands, strict=True))
    # greedy suppression, best first: a plateau of equal scores is one peak
    picked: list[tuple[int, np.ndarray]] = []
    kept: list[tuple[int, int, int]] = []
    for i in np.argsort(-scores, kind="stable"):
        if len(picked) == max_rivals:
            break
        k, y, x = int(turns[i]), int(ys[i]), int(xs[i])
        if any(kk == k and abs(yy - y) <= radius and abs(xx - x) <= radius for kk, yy, xx in kept):
            continue
        kept.append((k, y, x))
        h_k, w_k, turn = turned[k]
        ty = y if y < shape[0] - h_k else y - shape[0]
        tx = x if x < shape[1] - w_k else x - shape[1]
        shift = np.array([[1.0, 0.0, float(tx)], [0.0, 1.0, float(ty)]])
        # b px -> coarse b px -> cropped, turned, shifted coarse a px -> a px
        picked.append((k, compose(invert(to_ca), compose(shift, compose(turn, compose(crop, to_cb))))))
    rivals: list[Rival] = []
    few = points_b[np.linspace(0, len(points_b) - 1, min(len(points_b), RIVAL_POINTS)).astype(np.int64)]
    for k, m0 in picked:
        m, _, _ = refine_transform(
            field_a,
            few,
            m0,
            scale=scale,
            start_tolerance=max(4.0, 2.0 * f + TOLERANCE),
            iterations=RIVAL_STEPS,
            observed_only=False,
        )
        if mean_shift(m, accepted, points_b) <= different_px or any(
            mean_shift(m, r, points_b) <= different_px for r in [*(r.transform for r in rivals), *skip]
        ):
            continue
        rivals.append(Rival(m, k, verify_pair(a, b, m)))
    return rivals


def contradiction_gap_m(best: Verification, rival: Verification) -> float:
    """How many metres more wall ``rival`` contradicts than ``best``
    (:meth:`~fleetmesh.mapmerge.verify.Verification.wall_m`)."""
    return best.wall_m(rival.contradictions - best.contradictions)


def dominated(best: Verification, rival: Verification) -> bool:
    """Whether ``best`` explains the maps so much better than ``rival`` that the rival cannot be
    the truth: ``best`` lays at least :data:`DOMINANCE_MIN_OVERLAP` of the smaller map on the
    other's known cells, supports :data:`DOMINANCE` times the rival's wall cells and the rival
    contradicts at least as many. A twin that covers more than a partial true overlap (the case
    support alone misjudges) also collects the noise of its larger overlap and contradicts the
    walls that differ, so the true rival, contradicting fewer, is not dominated by it; a rival
    with far less support and no fewer contradictions is one whose walls fall mostly where the
    other map has not looked, plus some it contradicts."""
    return (
        best.overlap_fraction >= DOMINANCE_MIN_OVERLAP
        and best.support >= DOMINANCE * rival.support
        and rival.contradictions >= best.contradictions
    )


def _contradiction_share(v: Verification) -> float:
    return v.contradictions / max(1, v.support + v.contradictions)


def refutes(rival: Verification, best: Verification) -> bool:
    """Whether ``rival`` proves ``best`` wrong: ``best`` passed only the lenient wall agreement
    (below :data:`REFUTE_MIN_WALL_AGREEMENT`: more than a tenth of its walls contradicted, more
    than two maps of one building show at the true alignment), ``rival`` passes verification with
    the stricter thresholds (that wall agreement, :data:`REFUTE_MIN_OVERLAP`), and ``best``
    contradicts at least :data:`MIN_CONTRADICTION_M` metres of wall more *and* at least
    :data:`REFUTE_SHARE` times the rival's share of its wall cells. The share matters: a smaller
    overlap contradicts fewer walls only by being smaller. A best that fits well is never
    replaced: lidar maps of one building contradict each other in places (walls seen from
    opposite sides), and a smaller wrong overlap can miss those places."""
    return (
        rival.ok
        and (best.wall_agreement or 0.0) < REFUTE_MIN_WALL_AGREEMENT
        and (rival.wall_agreement or 0.0) >= REFUTE_MIN_WALL_AGREEMENT
        and rival.overlap_fraction >= REFUTE_MIN_OVERLAP
        and contradiction_gap_m(rival, best) >= MIN_CONTRADICTION_M
        and _contradiction_share(best) >= REFUTE_SHARE * _contradiction_share(rival)
    )


def indistinguishable(best: Verification, rival: Verification) -> bool:
    """Whether ``rival`` explains the maps about as well as ``best`` (module docstring): it
    passes verification on its own (it could have been accepted instead), contradicts fewer
    than :data:`MIN_CONTRADICTION_M` metres of wall more than ``best`` and is not
    :func:`dominated` by it."""
    return rival.ok and contradiction_gap_m(best, rival) < MIN_CONTRADICTION_M and not dominated(best, rival)


def deep_m(v: Verification) -> float:
    """Metres of wall deep in the other map's observed free space (as :func:`contradiction_gap_m`)."""
    return v.wall_m(v.deep_contradictions)


def deep_gap_m(best: Verification, rival: Verification) -> float:
    """How many metres more wall ``rival`` contradicts deeply than ``best``."""
    return best.wall_m(rival.deep_contradictions - best.deep_contradictions)


def told_apart_by_depth(best: Verification, rival: Verification) -> bool:
    """Whether ``rival`` contradicts at least :data:`MIN_DEEP_M` metres of wall more deeply than
    ``best`` while ``best`` contradicts less than that deeply (module docstring)."""
    return deep_m(best) < MIN_DEEP_M and deep_gap_m(best, rival) >= MIN_DEEP_M


def twins(best: Verification, rival: Verification) -> bool:
    """Whether ``rival`` is :func:`indistinguishable` from ``best`` and not
    :func:`told_apart_by_depth` either: the maps cannot tell the two alignments apart."""
    return indistinguishable(best, rival) and not told_apart_by_depth(best, rival)


def refutes_deeply(rival: Verification, best: Verification) -> bool:
    """Whether ``rival`` proves ``best`` wrong by depth: ``rival`` passes verification with the
    strict thresholds of :func:`refutes` and ``best`` is :func:`told_apart_by_depth` from it
    (the rival is not deeply contradicted; ``best`` is, by :data:`MIN_DEEP_M` more)."""
    return (
        rival.ok
        and (rival.wall_agreement or 0.0) >= REFUTE_MIN_WALL_AGREEMENT
        and rival.overlap_fraction >= REFUTE_MIN_OVERLAP
        and told_apart_by_depth(rival, best)
    )


def polished(
    a: GridMap,
    b: GridMap,
    field_a: ChamferField,
    points_b: np.ndarray,
    rival: tuple[np.ndarray, Verification],
    best: Verification,
    *,
    scale: float | None,
    same: Callable[[Verification, Verification], bool] | None = twins,
    observed_only: bool = False,
) -> tuple[np.ndarray, Verification]:
    """``rival`` judged at its own best fit: a rival that verifies but is told apart from
    ``best`` (not ``same``, :func:`twins` for :func:`find_rivals`'s rivals; None: every rival
    that verifies) as it was left (a few steps on a sample of b's walls) is refined on all of b's
    walls, finely (:data:`POLISH_STEPS` steps down to :data:`POLISH_END_TOLERANCE` px), and
    verified again; the fit contradicting fewer walls is kept. ``observed_only`` is the
    refinement's (:func:`find_rivals` pulls b's walls in a's unknown area too,
    :func:`~fleetmesh.mapmerge.accuracy.settle` only those a observed).

    The accepted alignment was refined fully; a rival refined less stops a fraction of a pixel
    off, and once the coarser map's walls are enlarged that is several px of the frame compared
    in: contradictions of the rival's imprecision, not of the maps, that would tell it apart.
    """
    m, v = rival
    if not v.ok or (same is not None and same(best, v)):
        return rival
    m2, _, _ = refine_transform(
        field_a,
        points_b,
        m,
        scale=scale,
        start_tolerance=POLISH_START_TOLERANCE,
        end_tolerance=POLISH_END_TOLERANCE,
        iterations=POLISH_STEPS,
        observed_only=observed_only,
    )
    v2 = verify_pair(a, b, m2)
    return (m2, v2) if v2.ok and v2.contradictions < v.contradictions else rival
