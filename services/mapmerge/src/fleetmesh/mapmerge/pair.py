"""Estimation and verification of the transform between two maps.

For a pair (a, b) with features detected: ratio-test matching, RANSAC of a
similarity, a rigid or similarity least-squares fit on the inliers (see the
scale modes below), chamfer refinement at full resolution and verification by
cell agreement. Up to :data:`MAX_HYPOTHESES` hypotheses are tried (each on the
matches the previous ones did not explain); the verified one whose cells agree
best wins. Every *different* alignment found, by RANSAC or by the rival search of
:mod:`~fleetmesh.mapmerge.ambiguity` (the quarter-turned twins and the shifts by
a room that RANSAC does not propose), must then be proved wrong by contradicting
walls (:func:`~fleetmesh.mapmerge.ambiguity.indistinguishable`); one that is not
makes the pair ambiguous (a symmetric floor, a row of equal rooms), and it is
rejected with that reason, unless the best dominates it; a rival that *refutes* the best
(:func:`~fleetmesh.mapmerge.ambiguity.refutes`) is taken instead and faces the others in turn.
For a feature hypothesis, walls deep in the other map's observed free space weigh too
(:func:`~fleetmesh.mapmerge.ambiguity.twins`, :func:`~fleetmesh.mapmerge.ambiguity.refutes_deeply`),
and a pair decided by them is searched again, wider, before it is accepted.
When no feature hypothesis verifies and the scale is known, the correlative search of
:mod:`~fleetmesh.mapmerge.search` proposes poses from the walls alone (verified strictly); in
``"free"`` mode the merger may pass candidate scales (:mod:`~fleetmesh.mapmerge.scales`) to
search at, and poses verifying at two different scales refuse the pair as ambiguous. The surviving best alignment is then refined finely and must
prove it is placed within the merge's tolerance (:func:`~fleetmesh.mapmerge.accuracy.settle`:
restarts just outside the tolerance that fit as well refuse it as imprecise). A hypothesis with fewer than :data:`MIN_INLIERS` inliers (but at
least :data:`WEAK_MIN_INLIERS`: small or sparse overlaps) must pass stricter
verification thresholds, and still counts as a rival in the ambiguity check when
it passes only the normal ones.

Scale modes (``scale=``):

* ``"fixed"``: trust both maps' resolutions: the b -> a scale is
  ``res_b / res_a``; a similarity whose scale is off by more than
  :data:`SCALE_TOLERANCE` is rejected, otherwise a rigid fit at that scale is used.
* ``"free"``: ignore the resolutions; rotation, scale and translation are estimated.
* ``"auto"`` (default): like ``"fixed"`` when the estimated scale agrees with
  the resolutions, else like ``"free"`` (the declared resolutions are wrong).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field

import numpy as np

from fleetmesh.mapmerge.accuracy import settle
from fleetmesh.mapmerge.ambiguity import (
    MAX_RIVALS,
    MIN_CONTRADICTION_M,
    MIN_DEEP_M,
    RIVAL_SHARE,
    WIDE_RIVALS,
    WIDE_SHARE,
    contradiction_gap_m,
    deep_gap_m,
    find_rivals,
    indistinguishable,
    polished,
    refutes,
    refutes_deeply,
    twins,
)
from fleetmesh.mapmerge.errors import MergeConfigError
from fleetmesh.mapmerge.features import Features
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.match import (
    RATIO,
    fit_rigid,
    fit_similarity,
    match_features,
    mean_shift,
    ransac_similarity,
    similarity_params,
)
from fleetmesh.mapmerge.refine import (
    ChamferField,
    chamfer_field,
    occupied_points,
    refine_transform,
    wall_support,
)
from fleetmesh.mapmerge.scales import two_scales
from fleetmesh.mapmerge.search import searched_candidates
from fleetmesh.mapmerge.verify import Verification, verify_pair

__all__ = [
    "MIN_INLIERS",
    "SCALE_MODES",
    "PairEstimate",
    "check_scale_mode",
    "confidence",
    "estimate_from_features",
]

SCALE_MODES: tuple[str, ...] = ("auto", "fixed", "free")
#: A hypothesis with at least this many RANSAC inliers is verified with the normal thresholds.
MIN_INLIERS = 8
#: A hypothesis with fewer inliers (but at least this many) must pass the stricter
#: :data:`WEAK_MIN_ACCEPTANCE` and :data:`WEAK_MIN_WALL_AGREEMENT` (small or sparse overlaps).
WEAK_MIN_INLIERS = 5
WEAK_MIN_ACCEPTANCE = 0.97
WEAK_MIN_WALL_AGREEMENT = 0.9
#: Relative deviation of the estimated scale from the declared one still taken as "the same".
SCALE_TOLERANCE = 0.1
#: RANSAC reprojection threshold, in working pixels of map a.
RANSAC_THRESHOLD = 3.0
#: Hypotheses tried per pair.
MAX_HYPOTHESES = 3
#: Two hypotheses whose mean displacement of b's cells differs by more than this (px of a) are different.
DIFFERENT_PX = 8.0
#: How the reason of an ambiguous (repetitive) pair starts.
AMBIGUOUS = "ambiguous"
#: Times the best alignment may be replaced by a rival that refutes it (ambiguity.refutes).
MAX_SWAPS = 2
#: The note of an alignment taken because it refuted the feature hypothesis.
REFUTED = " (a rival alignment that refutes the feature hypothesis)"
#: Inlier correspondences kept per accepted pair for the global refinement.
MAX_CORRESPONDENCES = 64


def confidence(inliers: int, matches: int) -> float:
    """The OpenCV stitcher's match confidence ``inliers / (8 + 0.3 * matches)``."""
    return float(inliers) / (8.0 + 0.3 * float(matches))


def check_scale_mode(scale: str) -> str:
    """Normalise a scale mode; raise :class:`MergeConfigError` for an unknown one."""
    mode = str(scale).strip().lower()
    if mode not in SCALE_MODES:
        raise MergeConfigError(f"unknown scale mode {scale!r}; choose one of {', '.join(SCALE_MODES)}")
    return mode


@dataclass
class PairEstimate:
    """The outcome of estimating the transform between maps a and b.

    Attributes:
        transform: 2x3 float64 matrix mapping PIXEL coords (x=col, y=row) of b
            into pixel coords of a; None when no transform could be estimated.
            Set (for inspection) even when the pair is not accepted.
        matches: ratio-test matches.
        inliers: RANSAC inliers of the chosen hypothesis.
        confidence: ``inliers / (8 + 0.3 * matches)``.
        acceptance: acceptance index agree / (agree + disagree) over cells both
            maps know (None when there is no overlap to judge).
        accepted: True only when the transform verified.
        reason: why it was accepted or not.
        keypoints: keypoints kept in (a, b).
        seconds: wall time of this estimate (matching onwards; plus detection
            when called through :func:`fleetmesh.mapmerge.estimate_pair`).
        wall_agreement: agreement over occupied cells only.
        overlap: cells both maps know, in the finer frame.
        scale: the b -> a scale of the transform.
        rigid: True when the scale was held at the resolutions' ratio.
        rms: RMS chamfer distance (px of a) after refinement.
        correspondences: (N, 2) points of b (pixel coords) supporting the
            transform; the global refinement constrains them.
    """

    transform: np.ndarray | None
    matches: int
    inliers: int
    confidence: float
    acceptance: float | None
    accepted: bool
    reason: str
    keypoints: tuple[int, int]
    seconds: float
    wall_agreement: float | None = None
    overlap: int = 0
    scale: float | None = None
    rigid: bool = False
    rms: float | None = None
    correspondences: np.ndarray | None = field(default=None, repr=False)


@dataclass
class _Candidate:
    transform: np.ndarray
    inliers: int
    rigid: bool
    rms: float
    verification: Verification
    support: np.ndarray
    note: str


def _twin(
    best: Verification, others: list[tuple[np.ndarray, Verification]], depth: bool
) -> tuple[np.ndarray, Verification] | None:
    """The first of ``others`` the maps cannot tell apart from ``best`` (ambiguity.twins; with
    ``depth`` False, ambiguity.indistinguishable), or that refutes it (it outlived the swaps), or None."""
    for other in others:
        rv = other[1]
        alike = (twins(best, rv) or refutes_deeply(rv, best)) if depth else indistinguishable(best, rv)
        if alike or refutes(rv, best):
            return other
    return None


def _dominant(matches: int, inliers: int) -> bool:
    """Whether a hypothesis leaves too few of the ``matches`` it was drawn from for another one."""
    return matches - inliers < max(MIN_INLIERS, inliers // 3)


def estimate_from_features(
    a: GridMap,
    b: GridMap,
    fa: Features,
    fb: Features,
    *,
    scale: str = "auto",
    field_a: ChamferField | None = None,
    points_b: np.ndarray | None = None,
    allow_weak: bool = True,
    ratio: float = RATIO,
    search_scales: tuple[float, ...] = (),
    search_walls: bool = True,
) -> PairEstimate:
    """Estimate, refine and verify the b -> a transform from detected features.

    ``field_a`` (:func:`chamfer_field` of a) and ``points_b``
    (:func:`occupied_points` of b) may be passed in when cached. With
    ``allow_weak`` False, hypotheses need :data:`MIN_INLIERS` (the merger's
    fallback attempts: the more attempts, the less a weak one may be trusted).
    ``ratio`` is the matcher's ratio test (:data:`~fleetmesh.mapmerge.match.RATIO`).
    ``search_scales`` (b -> a px, :func:`~fleetmesh.mapmerge.scales.scale_candidates`) lets
    ``"free"`` mode search the walls at those candidate scales when no feature hypothesis verifies.
    With ``search_walls`` False (the merger's coarse first attempt) the walls are never searched:
    only the feature hypotheses are followed.
    """
    t0 = time.perf_counter()
    mode = check_scale_mode(scale)
    weakest = WEAK_MIN_INLIERS if allow_weak else MIN_INLIERS
    keypoints = (len(fa), len(fb))
    pts_a, pts_b = match_features(fa, fb, ratio)
    n_matches = len(pts_a)

    def fail(reason: str, m: np.ndarray | None = None, inliers: int = 0, v: Verification | None = None) -> PairEstimate:
        return PairEstimate(
            transform=m,
            matches=n_matches,
            inliers=inliers,
            confidence=confidence(inliers, n_matches),
            acceptance=v.acceptance if v else None,
            accepted=False,
            reason=reason,
            keypoints=keypoints,
            seconds=time.perf_counter() - t0,
            wall_agreement=v.wall_agreement if v else None,
            overlap=v.overlap if v else 0,
            scale=similarity_params(m)[3] if m is not None else None,
        )

    if mode == "free" and n_matches < weakest and not search_scales:
        return fail(f"too few feature matches ({n_matches})")  # no known scale to search at
    expected = b.resolution / a.resolution
    threshold = RANSAC_THRESHOLD / max(fa.work_scale, 1e-3)
    if field_a is None:
        field_a = chamfer_field(a)
    if points_b is None:
        points_b = occupied_points(b)

    remaining = np.ones(n_matches, dtype=bool)
    candidates: list[_Candidate] = []
    weak_rivals: list[tuple[np.ndarray, Verification]] = []
    first_failure: tuple[str, np.ndarray | None, int, Verification | None] | None = None
    if n_matches < weakest:
        first_failure = (f"too few feature matches ({n_matches})", None, 0, None)
    for k in range(MAX_HYPOTHESES if n_matches >= weakest else 0):
        idx = np.flatnonzero(remaining)
        if len(idx) < weakest:
            break
        hyp = ransac_similarity(pts_a[idx], pts_b[idx], threshold, seed=12345 + k)
        if hyp is None:
            break
        inl_idx = idx[hyp.inliers]
        n_inl = len(inl_idx)
        remaining[inl_idx] = False
        weak = n_inl < MIN_INLIERS
        if n_inl < weakest:
            if first_failure is None:
                first_failure = (f"too few RANSAC inliers ({n_inl} of {n_matches} matches)", hyp.transform, n_inl, None)
            break
        src, dst = pts_b[inl_idx], pts_a[inl_idx]
        s_est = similarity_params(fit_similarity(src, dst))[3]
        deviates = abs(s_est / expected - 1.0) > SCALE_TOLERANCE
        note = ""
        if mode == "fixed" and deviates:
            if first_failure is None:
                first_failure = (
                    f"estimated scale {s_est:.3f} disagrees with the resolutions' ratio {expected:.3f}",
                    hyp.transform,
                    n_inl,
                    None,
                )
            continue
        rigid = mode == "fixed" or (mode == "auto" and not deviates)
        if mode == "auto" and deviates:
            note = f" (scale {s_est:.3f} estimated: the declared resolutions' ratio is {expected:.3f})"
        m0 = fit_rigid(src, dst, expected) if rigid else fit_similarity(src, dst)
        m, rms, _used = refine_transform(
            field_a,
            points_b,
            m0,
            scale=expected if rigid else None,
            start_tolerance=max(4.0, threshold * 1.5),
            observed_only=False,
        )
        v = verify_pair(a, b, m)
        if (
            v.ok
            and weak
            and ((v.acceptance or 0.0) < WEAK_MIN_ACCEPTANCE or (v.wall_agreement or 0.0) < WEAK_MIN_WALL_AGREEMENT)
        ):
            weak_rivals.append((m, copy.copy(v)))  # still counts against the best's uniqueness
            v.ok = False
            v.reason = (
                f"only {n_inl} RANSAC inliers and the cells agree too little for so few "
                f"(acceptance {v.acceptance or 0.0:.3f}, wall agreement {v.wall_agreement or 0.0:.3f})"
            )
        if not v.ok:
            if first_failure is None:
                first_failure = (f"not verified: {v.reason}", m, n_inl, v)
            continue
        candidates.append(_Candidate(m, n_inl, rigid, rms, v, src, note))
        # an obviously dominant verified hypothesis needs no further search
        if len(candidates) == 1 and _dominant(len(idx), n_inl):
            break

    if not candidates and search_walls and (mode != "free" or search_scales):
        # the features found nothing that verifies: search the walls themselves at the known
        # scale (search.py), or at the candidate scales (scales.py) refining the scale too
        known = mode != "free"
        found, rivals = searched_candidates(
            a, b, field_a, points_b, (expected,) if known else search_scales, rigid=known
        )
        note = " (found by correlative search)" if known else " (found by correlative search at a candidate scale)"
        candidates += [_Candidate(m, 0, known, rms, v, sup, note) for m, rms, v, sup in found]
        weak_rivals += rivals
        # poses that pass the strict thresholds at two scales: the walls fit both, neither is
        # trusted (a rival that only passes the normal ones faces the rival check below)
        if (pair := two_scales([similarity_params(m)[3] for m, _, _, _ in found], SCALE_TOLERANCE)) is not None:
            return fail(
                f"{AMBIGUOUS}: the walls fit at two scales ({pair[0]:.3f} and {pair[1]:.3f}), neither can be trusted",
                found[0][0],
                0,
                found[0][2],
            )
    if not candidates:
        if first_failure is None:
            return fail("RANSAC found no transform")
        return fail(*first_failure)
    # the best verified alignment is the one the cells agree with most; another, different
    # alignment that verifies about as well means the overlap is ambiguous (repetitive layout)
    best = max(candidates, key=lambda c: (c.verification.wall_agreement or 0.0, c.inliers))
    # every other alignment found, by RANSAC (verified, or weak) or by the rival search (the twins
    # RANSAC did not propose: quarter turns, a shift by a room; ambiguity.py), must be proved wrong
    # by contradicting walls. A rival is taken instead only when it refutes the best (far fewer
    # contradictions, in number and in share: ambiguity.refutes), never for its support (a larger
    # wrong overlap can collect more than the true, partial one); then it faces every other in turn.
    scale_b = expected if best.rigid else None
    others = [(c.transform, c.verification) for c in candidates if c is not best]
    others += weak_rivals

    def rivals_of(
        share: float = RIVAL_SHARE, most: int = MAX_RIVALS, wide: bool = False
    ) -> list[tuple[np.ndarray, Verification]]:
        found = find_rivals(
            a,
            b,
            best.transform,
            field_a,
            points_b,
            scale=scale_b,
            different_px=DIFFERENT_PX,
            share=share,
            max_rivals=most,
            skip=tuple(m for m, _ in others),
            fewest_contradictions=wide,
        )
        # each judged at its own best fit, as the best was refined (ambiguity.polished)
        return [
            polished(a, b, field_a, points_b, (r.transform, r.verification), best.verification, scale=scale_b)
            for r in found
        ]

    # depth is weighed only for a feature hypothesis: a pose the correlative search found by the
    # walls alone was picked among every twin of the floor by the same walls, and on a periodic or
    # point-symmetric floor the twin that lines the walls up best is not deeply contradicted
    # either, while the truth may lie where the other map has not looked
    depth = best.inliers > 0

    def refuting(v: Verification) -> bool:
        return refutes(v, best.verification) or (depth and refutes_deeply(v, best.verification))

    by_depth = False  # whether depth decided anything: then the truth may be a twin not yet found
    for _ in range(MAX_SWAPS + 1):
        others += rivals_of()
        others = [(m, v) for m, v in others if mean_shift(best.transform, m, points_b) > DIFFERENT_PX]
        better = [(m, v) for m, v in others if refuting(v)]
        if not better or _ == MAX_SWAPS:
            break
        m, v = min(better, key=lambda o: (o[1].deep_contradictions, o[1].contradictions))
        by_depth = by_depth or not refutes(v, best.verification)
        others.append((best.transform, best.verification))
        best = _Candidate(m, 0, best.rigid, math.nan, v, wall_support(field_a, points_b, m), REFUTED)
    twin = _twin(best.verification, others, depth)
    if twin is None and depth and (by_depth or any(indistinguishable(best.verification, v) for _, v in others)):
        # search wider, the least contradicted candidates first (ambiguity.py): every rival found
        # must be told apart too
        others += [
            (m, v)
            for m, v in rivals_of(WIDE_SHARE, WIDE_RIVALS, wide=True)
            if mean_shift(best.transform, m, points_b) > DIFFERENT_PX
        ]
        twin = _twin(best.verification, others, depth)
    if twin is not None:
        other_m, rv = twin
        turn = round(math.degrees(similarity_params(other_m)[2] - similarity_params(best.transform)[2])) % 360
        return fail(
            f"{AMBIGUOUS}: a rival alignment ({turn} deg turn, "
            f"{mean_shift(best.transform, other_m, points_b):.0f} px away) fits about as well: "
            f"it contradicts {contradiction_gap_m(best.verification, rv):.1f} m of wall more "
            f"({MIN_CONTRADICTION_M:g} m needed to tell them apart), "
            f"{deep_gap_m(best.verification, rv):.1f} m more deep in observed free space ({MIN_DEEP_M:g} m needed)",
            best.transform,
            best.inliers,
            best.verification,
        )
    # the final refinement, and the check that the overlap fixes b within tolerance (accuracy.py)
    final = settle(a, b, field_a, points_b, best.transform, best.verification, scale=expected if best.rigid else None)
    if not final.ok:
        return fail(final.reason, final.transform, best.inliers, final.verification)
    best.transform, best.verification = final.transform, final.verification
    # hypotheses that agree with the best are the same alignment, split by RANSAC: pool them
    same = [best] + [
        c for c in candidates if c is not best and mean_shift(best.transform, c.transform, best.support) <= DIFFERENT_PX
    ]
    n_inliers = sum(c.inliers for c in same)
    support = np.vstack([c.support for c in same])
    if len(support) > MAX_CORRESPONDENCES:
        support = support[np.linspace(0, len(support) - 1, MAX_CORRESPONDENCES).astype(np.int64)]
    v = best.verification
    return PairEstimate(
        transform=best.transform,
        matches=n_matches,
        inliers=n_inliers,
        confidence=confidence(n_inliers, n_matches),
        acceptance=v.acceptance,
        accepted=True,
        reason="verified" + best.note,
        keypoints=keypoints,
        seconds=time.perf_counter() - t0,
        wall_agreement=v.wall_agreement,
        overlap=v.overlap,
        scale=similarity_params(best.transform)[3],
        rigid=best.rigid,
        rms=None if math.isnan(best.rms) else best.rms,
        correspondences=support.copy(),
    )
