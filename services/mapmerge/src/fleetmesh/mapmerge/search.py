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
"""

from __future__ import annotations

import math
import zlib

import cv2
import numpy as np

from fleetmesh.mapmerge.ambiguity import correlation, layers, spectrum
from fleetmesh.mapmerge.grid import GridMap, coarsened
from fleetmesh.mapmerge.match import compose, invert
from fleetmesh.mapmerge.refine import ChamferField, refine_transform, wall_support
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


def correlative_hypotheses(a: GridMap, b: GridMap, scale: float) -> list[np.ndarray]:
    """Up to :data:`MAX_POSES` b -> a pixel transforms at the b -> a pixel ``scale``, best
    first (module docstring); empty when no pose scores above zero."""
    f = max(1.0, max(a.width, a.height) / SEARCH_SIDE)  # a px per coarse px
    ca, to_ca = coarsened(a, a.resolution * f)
    kb = max(1.0, f / max(scale, 1e-6))
    cb, to_cb = coarsened(b, b.resolution * kb)
    s = scale * kb / f  # coarse b px -> coarse a px
    side = math.ceil(math.hypot(cb.width, cb.height) * s) + 2
    a_occ, a_near, a_free = layers(ca)
    shape = (cv2.getOptimalDFTSize(ca.height + side + 2), cv2.getOptimalDFTSize(ca.width + side + 2))
    # walls of b meet a's near-walls (+) or a's free space (-): one spectrum for both
    sa_walls, sa_occ = spectrum(a_near - a_free, shape), spectrum(a_occ, shape)
    centre = ((cb.width - 1) / 2.0, (cb.height - 1) / 2.0)
    out_centre = ((side - 1) / 2.0, (side - 1) / 2.0)
    peaks: list[tuple[float, float, int, int]] = []  # score, deg, y, x
    for deg in np.arange(0.0, 360.0, ROTATION_STEP_DEG):
        turn = _rotation(float(deg), s, centre, out_centre)
        warped = cv2.warpAffine(
            cb.cells.view(np.uint8),
            turn,
            (side, side),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=255,
        ).view(np.int8)
        b_occ, _, b_free = layers(GridMap(warped, ca.resolution))
        score = correlation([(sa_walls, spectrum(b_occ, shape), 1.0), (sa_occ, spectrum(b_free, shape), -1.0)])
        # a few local maxima per rotation; the global suppression below picks among them
        local = score == cv2.dilate(score, np.ones((2 * SUPPRESS_PX + 1,) * 2, np.uint8))
        ys, xs = np.nonzero(local & (score > 0))
        if len(ys) == 0:
            continue
        top = np.argsort(-score[ys, xs], kind="stable")[:MAX_POSES]
        peaks += [(float(score[ys[i], xs[i]]), float(deg), int(ys[i]), int(xs[i])) for i in top]
    peaks.sort(key=lambda p: -p[0])
    kept: list[tuple[float, float, int, int]] = []
    for p in peaks:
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
    out = []
    for _, deg, y, x in kept:
        ty = y if y < shape[0] - side else y - shape[0]
        tx = x if x < shape[1] - side else x - shape[1]
        shift = np.array([[1.0, 0.0, float(tx)], [0.0, 1.0, float(ty)]])
        turn = _rotation(deg, s, centre, out_centre)
        # b px -> coarse b px -> turned, shifted coarse a px -> a px
        out.append(compose(invert(to_ca), compose(shift, compose(turn, to_cb))))
    return out


#: A pose found without feature support must pass these stricter thresholds (those of a weak
#: feature hypothesis) and show this much overlap: a global search sees every twin of a floor.
SEARCH_MIN_ACCEPTANCE = 0.97
SEARCH_MIN_WALL_AGREEMENT = 0.9
SEARCH_MIN_OVERLAP_FRACTION = 0.25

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
    for scale in scales:
        for m0 in correlative_hypotheses(a, b, scale):
            m, rms, _ = refine_transform(
                field_a,
                points_b,
                m0,
                scale=scale if rigid else None,
                start_tolerance=2.0 * f + 4.0,
                observed_only=False,
            )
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
