"""Merging any number of occupancy grids: the orchestration.

1. Order the maps canonically (most known cells first, content hash to break
   ties), so the result does not depend on the order they were given in.
2. Detect features on every map's structure image at a working scale
   (:mod:`~fleetmesh.mapmerge.features`), in parallel.
3. Estimate and verify every pair (:mod:`~fleetmesh.mapmerge.pair`).
4. Take the largest connected component of accepted pairs, solve globally
   consistent poses in the reference's frame (:mod:`~fleetmesh.mapmerge.graph`);
   the reference is the component's map with the most known cells.
5. Fuse (:mod:`~fleetmesh.mapmerge.fuse`) and report
   (:mod:`~fleetmesh.mapmerge.report`). Maps that match nothing, or only maps
   outside the merged component, are listed in ``left_out`` with the reason.

Working scale: with ``scale="fixed"`` or ``"auto"`` all maps are detected at one
common metric working resolution (so features of the same wall look alike);
with ``"free"`` each map is scaled to fit :data:`WORK_MAX_SIDE`. In ``"auto"``
a pair that fails at the metric scales is retried at the per-map ones when
they differ (images scaled while their declared resolutions are the same).

Coarse first attempt: every pair is first tried with both maps detected at :data:`COARSE` times
their working scales (half the pixels; AKAZE's cost is about linear in them), unless a map's
coarse working image would be shorter than :data:`COARSE_MIN_SIDE` px. The hypotheses are refined
and verified at full resolution, and face the same rival check, as in every attempt (the working
image only places keypoints); this attempt only never searches the walls (``search_walls=False``
in :func:`~fleetmesh.mapmerge.pair.estimate_from_features`). Its accept ends the attempts, and
so does its ambiguous verdict: a rival that fits about as well is a property of the two maps,
whichever features proposed it, and a later attempt that does not find it is no reason to
merge (this is the rule of every attempt below). Any other failure leaves the pair to the
attempt at the full working scales and the ladder below. It runs only where the scale is known
(``"auto"``, ``"fixed"``): in ``"free"`` mode a point-symmetric floor whose copy is enlarged 4x
is merged by the coarse attempt while the full attempt refuses it as ambiguous.

Free mode's first fallback: dense features (below) at the first scales come before the slower
wall search; only their accept ends the attempts there (an ambiguous dense verdict is given
after the search, when the search does not verify either).

Scale search: the structure image features are detected on is not scale-invariant
(wall thickness and the distance field's range are in working pixels), so two maps whose
contents differ in scale by more than about 2x do not match even with a scale-invariant
detector. When the scale is estimated (``"free"``, and ``"auto"``'s retry) and the first
attempt fails, the pair is retried with the moving map detected at working scales that
undo a relative content scale taken from :data:`SCALE_LADDER` (in both directions),
nearest first to the ratio of the maps' wall thicknesses; the first candidate whose
transform verifies wins (verification is unchanged, so a wrong scale cannot pass it any
more easily than a wrong rotation). Before that ladder, a ``"free"`` pair the first attempt
fails is searched on its walls (:mod:`~fleetmesh.mapmerge.search`) at candidate scales around
the wall-thickness ratio (:mod:`~fleetmesh.mapmerge.scales`): features of a map and its copy
enlarged 3x or more rarely match at any one detection scale, while the walls fit at the right
scale; a pose must verify strictly, and poses verifying at two scales refuse the pair.

Declared resolutions (``"auto"``): the metric working scales are capped at 1 (no
upsampling), so two maps of different declared resolutions may be detected at different
content scales; a failed pair is first retried with the declared ratio undone at detection.

Dense fallback: small or sparse maps give the normal detection too few keypoints (a few
dozen) to match. Every failed attempt's scales are therefore retried with *dense* features
(:func:`~fleetmesh.mapmerge.features.detect_features` with ``dense=True``: lower response
thresholds) and a looser ratio test (:data:`~fleetmesh.mapmerge.match.LOOSE_RATIO`), also
upsampled by :data:`MAX_ZOOM` for small maps, then, in ``"free"`` mode only, with
:data:`SECOND_DETECTOR` (where the scale is known it decided 1 of 432 evaluated explored pairs and
cost about 0.2 s on most pairs that failed, the p90; on crops, whose scale is estimated, it decided
3 of 1056, which the report's sweeps need); weak
hypotheses are admitted under the stricter checks of :mod:`~fleetmesh.mapmerge.pair`. This
applies in every scale mode, ``"fixed"`` included; in ``"free"`` mode the scale search runs
dense attempts after the normal one at every rung, and a last dense-only search tries finer
rungs (:data:`FINE_STEP`) around the wall-thickness prior.

Guards: pairs with a map knowing fewer than :data:`DENSE_MIN_KNOWN` cells get neither dense
nor upsampled attempts (a tiny symmetric room's twin alignment verifies as well as the true
one). A weak result (fewer than :data:`~fleetmesh.mapmerge.pair.MIN_INLIERS` inliers) of a
fallback attempt is rejected when it contradicts a well-supported transform that an earlier
attempt found and that failed verification only narrowly (its acceptance index passed).
Fallbacks run only when the fast path failed: the fast path is unchanged.

Mixed declared resolutions (``"auto"`` and ``"fixed"``): every map finer than the coarsest
is first resampled to the coarsest resolution (:func:`~fleetmesh.mapmerge.grid.coarsened`,
walls kept), and pairs are estimated and verified there; the transforms are carried back
to each map's own pixels for the graph and the fusion, which use the maps as given. Detail
finer than the coarser map cannot be checked against it anyway, and this way a pair at
0.05 and 0.10 m/cell is judged exactly as the same pair at equal resolution (before, the
scale retries and the upsampled verification let through alignments the equal-resolution
pair rejects).

Reuse: features and pair estimates are cached per process by the maps' content
(:mod:`~fleetmesh.mapmerge.cache`), so merging again after one map changed (the service's
continuous mode) detects only that map and estimates only its pairs.

Maps without structure: a map with fewer than :data:`MIN_STRUCTURE` occupied cells (a
wall-less, all-free grid) has nothing to align on. It is never matched, never the
reference, and is left out with that reason, so a blank map cannot push the real one out.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from fleetmesh.mapmerge import cache
from fleetmesh.mapmerge.errors import MergeConfigError
from fleetmesh.mapmerge.features import (
    DETECTORS,
    MAX_KEYPOINTS,
    Features,
    check_detector,
    detect_features,
    wall_thickness,
)
from fleetmesh.mapmerge.fuse import FUSION_RULES, canvas_bounds, fuse
from fleetmesh.mapmerge.graph import Edge, GraphSolution, components, solve_poses
from fleetmesh.mapmerge.grid import GridMap, coarsened, declared_fault
from fleetmesh.mapmerge.match import (
    LOOSE_RATIO,
    RATIO,
    apply,
    compose,
    invert,
    mean_shift,
    similarity_params,
    to3,
)
from fleetmesh.mapmerge.pair import (
    AMBIGUOUS,
    DIFFERENT_PX,
    MIN_INLIERS,
    PairEstimate,
    check_scale_mode,
    estimate_from_features,
)
from fleetmesh.mapmerge.refine import ChamferField, chamfer_field, occupied_points
from fleetmesh.mapmerge.report import (
    LeftOut,
    MapPlacement,
    MergedInfo,
    MergeReport,
    PairReport,
    WorldPose,
)
from fleetmesh.mapmerge.scales import scale_candidates
from fleetmesh.mapmerge.verify import MIN_ACCEPTANCE, MIN_OCCUPIED_OVERLAP

__all__ = [
    "DEFAULT_DETECTOR",
    "DETECTORS",
    "WORK_MAX_SIDE",
    "MergeResult",
    "PairEstimate",
    "estimate_pair",
    "merge",
]

#: The detector used unless another is named (chosen by the evaluation).
DEFAULT_DETECTOR: Literal["akaze"] = "akaze"
#: Maps are detected at a working scale whose longer side is at most this many px (coarse to
#: fine: features only have to find the alignment to a few px, the chamfer refinement and the
#: verification work at full resolution). 600 detects about 2.8x fewer pixels than 1000 did
#: for the same success on the quick evaluation (median time per pair 0.30 s, not 0.56 s).
WORK_MAX_SIDE = 600
#: The first attempt of a pair detects at COARSE times the first working scales (half the
#: pixels: AKAZE's cost is about linear in them); its hypotheses are refined and verified at full
#: resolution like any other, but the walls are not searched (see the module docstring). Its accept
#: or ambiguous verdict ends the attempts; otherwise the first working scales' attempt runs.
COARSE = 0.7
#: ... unless a map's coarse working image would be shorter than this (longer side, px).
COARSE_MIN_SIDE = 200
#: The detector of the fallback attempt after the dense ones (at the first attempt's scales), in
#: ``"free"`` mode only (see the module docstring).
SECOND_DETECTOR = "kaze"
#: In "auto" mode, retry a failed pair at per-map working scales when they differ by more than this ratio.
RETRY_RATIO = 1.25
#: Relative content scales (moving map px per fixed map px, and their inverses) the scale search tries.
SCALE_LADDER = (1.0, 1.5, 2.2, 3.3, 5.0, 7.0)
#: A ladder rung within this ratio of a relative scale already tried is skipped.
LADDER_SKIP = 1.2
#: Finer rungs of the last, dense-only scale search: the prior times FINE_STEP**k for k in FINE_STEPS ...
FINE_STEP = 1.15
FINE_STEPS = (-2, -1, 0, 1, 2, 3)
#: ... skipping rungs within this ratio of a dense attempt already made.
FINE_SKIP = 1.07
#: The dense and upsampled fallback attempts need both maps to know at least this many cells:
#: on a map of a few descriptor windows (a 100x100 room), the few matches they add cannot be
#: told from the twin alignment a symmetric layout offers (both verify).
DENSE_MIN_KNOWN = 12000
#: The scale search does not shrink a map's working image below this many px (longer side).
MIN_WORK_SIDE = 96
#: Small maps (working side at most WORK_MAX_SIDE when zoomed) are also tried upsampled by this factor.
MAX_ZOOM = 2.0
#: A map with fewer occupied cells than this has nothing to align on (the overlap verification
#: needs as many occupied cells, :data:`~fleetmesh.mapmerge.verify.MIN_OCCUPIED_OVERLAP`).
MIN_STRUCTURE = MIN_OCCUPIED_OVERLAP
#: Declared resolutions further apart than this ratio are brought to the coarsest before matching.
SAME_RESOLUTION = 1.01


@dataclass
class MergeResult:
    """The outcome of :func:`merge`.

    Attributes:
        merged: the merged map (None only if there were no maps to merge).
        transforms: per input, in input order: the 2x3 matrix from that
            input's PIXEL coords (x=col, y=row) into the merged map's pixel
            coords, or None when the input was left out.
        report: the :class:`~fleetmesh.mapmerge.report.MergeReport`
            (``report.model_dump(mode="json")`` for JSON).
        left_out: input indices not in the merged map (reasons in the report).
        pairs: every pair estimate, keyed by input indices ``(i, j)`` with
            the transform mapping pixels of j into pixels of i.
    """

    merged: GridMap | None
    transforms: list[np.ndarray | None]
    report: MergeReport
    left_out: list[int]
    pairs: dict[tuple[int, int], PairEstimate] = field(default_factory=dict)


def _metric_scales(maps: Sequence[GridMap]) -> list[float]:
    work_res = max(
        max(g.resolution * max(g.width, g.height) / WORK_MAX_SIDE for g in maps), min(g.resolution for g in maps)
    )
    return [min(1.0, g.resolution / work_res) for g in maps]


def _free_scales(maps: Sequence[GridMap]) -> list[float]:
    return [min(1.0, WORK_MAX_SIDE / max(g.width, g.height)) for g in maps]


class _Context:
    """Per-map caches (features by working scale and density, chamfer fields, occupied points)."""

    def __init__(self, maps: Sequence[GridMap], detector: str, max_keypoints: int, workers: int) -> None:
        self.maps = list(maps)
        self.known = [g.known_cells() for g in self.maps]
        self.detector = detector
        self.max_keypoints = max_keypoints
        self.workers = workers
        self.features: dict[tuple[int, float, bool, str], Features] = {}
        self.fields: dict[int, ChamferField] = {}
        self.points: dict[int, np.ndarray] = {}

        self.thickness: dict[int, float] = {}

    def wall_thickness(self, k: int) -> float:
        if k not in self.thickness:
            self.thickness[k] = wall_thickness(self.maps[k])
        return self.thickness[k]

    def _prepare_one(self, job: tuple[int, float, bool, str]) -> None:
        k, s, dense, det = job
        if job not in self.features:
            grid = self.maps[k]
            self.features[job] = cache.FEATURES.get_or_make(
                (grid.content_hash(), s, dense, det, self.max_keypoints),
                lambda: detect_features(grid, det, work_scale=s, max_keypoints=self.max_keypoints, dense=dense),
            )
        if k not in self.points:
            self.points[k] = occupied_points(self.maps[k])

    def field(self, k: int) -> ChamferField:
        """Map k's chamfer field, made when k is first the fixed map of a pair (the moving map's
        is never read: a two-map estimate makes one field, not two)."""
        if k not in self.fields:
            self.fields[k] = chamfer_field(self.maps[k])
        return self.fields[k]

    def prepare(self, jobs: list[tuple[int, float, bool, str]]) -> None:
        todo = [j for j in jobs if j not in self.features]
        if self.workers > 1 and len(todo) > 1:
            with ThreadPoolExecutor(max_workers=self.workers) as pool:
                list(pool.map(self._prepare_one, todo))
        else:
            for j in todo:
                self._prepare_one(j)

    def estimate(
        self,
        i: int,
        j: int,
        si: float,
        sj: float,
        mode: str,
        *,
        allow_weak: bool = True,
        dense: bool = False,
        detector: str | None = None,
        search_scales: tuple[float, ...] = (),
        search_walls: bool = True,
    ) -> PairEstimate:
        """One attempt; ``dense`` and a ``detector`` other than the chosen one also loosen the
        ratio test; ``search_scales`` (``"free"`` mode) are searched when the features fail;
        ``search_walls`` False: the features alone (see
        :func:`~fleetmesh.mapmerge.pair.estimate_from_features`)."""
        si, sj = round(si, 6), round(sj, 6)
        if min(self.known[i], self.known[j]) < DENSE_MIN_KNOWN:
            allow_weak = False  # a tiny symmetric room's twin alignment verifies with a handful of inliers
        det = detector or self.detector
        self.prepare([(i, si, dense, det), (j, sj, dense, det)])
        return estimate_from_features(
            self.maps[i],
            self.maps[j],
            self.features[(i, si, dense, det)],
            self.features[(j, sj, dense, det)],
            scale=mode,
            field_a=self.field(i),
            points_b=self.points[j],
            allow_weak=allow_weak,
            ratio=LOOSE_RATIO if dense or det != self.detector else RATIO,
            search_scales=search_scales,
            search_walls=search_walls,
        )


def _ladder_scales(
    ctx: _Context,
    i: int,
    j: int,
    base_i: float,
    ratios: Sequence[float],
    tried: list[tuple[float, float]],
    skip: float = LADDER_SKIP,
) -> list[tuple[float, float]]:
    """Working scales (si, sj) for the fallback attempts of a pair, in the order to try them.

    For every relative content scale ``r`` in ``ratios`` (j's content is r times as large
    as i's), nearest to the wall-thickness prior first, j is detected at ``si / r``
    (when that would upsample j past :data:`MAX_ZOOM`, i is detected smaller instead);
    small maps are also tried at :data:`MAX_ZOOM` times that (upsampled: more keypoints
    on maps of a few hundred cells). Candidates close to one already tried are skipped.
    """
    gi, gj = ctx.maps[i], ctx.maps[j]
    side_i, side_j = max(gi.width, gi.height), max(gj.width, gj.height)
    rungs = sorted(set(ratios))
    if len(rungs) > 1:
        prior = ctx.wall_thickness(j) / max(ctx.wall_thickness(i), 1e-6)
        rungs.sort(key=lambda r: (abs(math.log(r / prior)), r))
    out: list[tuple[float, float]] = []
    tiny = min(ctx.known[i], ctx.known[j]) < DENSE_MIN_KNOWN
    for r in rungs:
        for zoom in (1.0,) if tiny else (1.0, MAX_ZOOM):
            si, sj = base_i * zoom, base_i * zoom / r
            if sj > MAX_ZOOM:
                si, sj = si * MAX_ZOOM / sj, MAX_ZOOM
            if zoom > 1.0 and max(si * side_i, sj * side_j) > WORK_MAX_SIDE:
                continue  # only small maps are upsampled
            if sj * side_j > WORK_MAX_SIDE * 1.5:  # keep the working images small
                shrink = WORK_MAX_SIDE * 1.5 / (sj * side_j)
                si, sj = si * shrink, sj * shrink
            if si * side_i < MIN_WORK_SIDE or sj * side_j < MIN_WORK_SIDE:
                continue
            if any(max(si / ti, ti / si) < skip and max(sj / tj, tj / sj) < skip for ti, tj in tried):
                continue
            tried.append((si, sj))
            out.append((si, sj))
    return out


def _coarse_scale(grid: GridMap, s: float, mode: str) -> float | None:
    """A map's working scale in the coarse first attempt (:data:`COARSE` times ``s``, the first
    one), or None when its working image would be shorter than :data:`COARSE_MIN_SIDE` px or
    the scale is estimated (``"free"``: a coarse accept there can miss a rival the full attempt
    finds, see the module docstring)."""
    c = round(s * COARSE, 6)
    return c if mode != "free" and c * max(grid.width, grid.height) >= COARSE_MIN_SIDE else None


def _coarse_scales(ctx: _Context, i: int, j: int, si: float, sj: float, mode: str) -> tuple[float, float] | None:
    """The working scales of the coarse first attempt, or None when there is none (a map is
    already small: the coarse attempt could not save much, and a failed one adds its time)."""
    ci, cj = _coarse_scale(ctx.maps[i], si, mode), _coarse_scale(ctx.maps[j], sj, mode)
    return None if ci is None or cj is None else (ci, cj)


def _zoomed(ctx: _Context, i: int, j: int, si: float, sj: float) -> list[tuple[float, float]]:
    """(si, sj), and both upsampled by :data:`MAX_ZOOM` when the maps are small."""
    gi, gj = ctx.maps[i], ctx.maps[j]
    out = [(si, sj)]
    if max(si * max(gi.width, gi.height), sj * max(gj.width, gj.height)) * MAX_ZOOM <= WORK_MAX_SIDE:
        out.append((si * MAX_ZOOM, sj * MAX_ZOOM))
    return out


def _estimate_pair_ctx(
    ctx: _Context, i: int, j: int, metric: list[float], free: list[float], mode: str
) -> PairEstimate:
    scales = free if mode == "free" else metric
    spent = 0.0
    coarse = _coarse_scales(ctx, i, j, scales[i], scales[j], mode)
    if coarse is not None:
        # features only, no wall search: an accept or an ambiguous verdict (a twin the maps cannot
        # tell apart, whichever features proposed it) ends the attempts, any other failure leaves
        # the pair to the full-scale attempt
        cheap = ctx.estimate(i, j, *coarse, mode, search_walls=False)
        if cheap.accepted or cheap.reason.startswith(AMBIGUOUS):
            return cheap
        spent = cheap.seconds
    est = ctx.estimate(i, j, scales[i], scales[j], mode)
    spent += est.seconds
    if est.accepted or est.reason.startswith(AMBIGUOUS):
        est.seconds = spent
        return est
    dense_tried: list[tuple[float, float]] = []
    dense_ok = min(ctx.maps[i].known_cells(), ctx.maps[j].known_cells()) >= DENSE_MIN_KNOWN

    points_b = ctx.points[j]
    # plausible, well-supported transforms of failed attempts: weak evidence must not contradict them
    strong: list[np.ndarray] = []

    def note(cand: PairEstimate) -> None:
        if (
            not cand.accepted
            and cand.transform is not None
            and cand.inliers >= MIN_INLIERS
            and (cand.acceptance or 0.0) >= MIN_ACCEPTANCE
        ):
            strong.append(cand.transform)

    note(est)

    def final(cand: PairEstimate) -> PairEstimate | None:
        # accepted, or ambiguous (a repetitive layout seen at any attempt: no later one may override it)
        nonlocal spent
        spent += cand.seconds
        note(cand)
        if cand.accepted and cand.inliers < MIN_INLIERS and cand.transform is not None:
            for m in strong:
                if mean_shift(m, cand.transform, points_b) > DIFFERENT_PX:
                    cand.accepted = False
                    cand.reason = (
                        f"only {cand.inliers} RANSAC inliers, against a better-supported alignment "
                        "an earlier attempt found"
                    )
                    break
        if cand.accepted or cand.reason.startswith(AMBIGUOUS):
            cand.seconds = spent
            return cand
        return None

    def dense(si: float, sj: float) -> PairEstimate | None:
        key = (round(si, 6), round(sj, 6))
        if not dense_ok or key in dense_tried:
            return None
        dense_tried.append(key)
        return final(ctx.estimate(i, j, si, sj, mode, dense=True))

    if mode == "free":
        # dense features at the first scales come before the slower wall search, but only their
        # accept ends the attempts here: an ambiguous one is held until the search has run (the
        # verdict it had when it came after the search)
        held: PairEstimate | None = None
        for si, sj in _zoomed(ctx, i, j, scales[i], scales[j]):
            if (done := dense(si, sj)) is not None:
                if done.accepted:
                    return done
                held = done
                break
        # the walls at a few candidate scales (scales.py) before the slower feature ladder; an
        # ambiguous search does not end the attempts (it sees every twin at every candidate
        # scale; the ladder's features may still single out one alignment, which faces its own
        # rival check), but it is the reason given when nothing else verifies
        cands = scale_candidates(ctx.wall_thickness(i), ctx.wall_thickness(j))
        searched = ctx.estimate(i, j, scales[i], scales[j], mode, search_scales=cands)
        if searched.reason.startswith(AMBIGUOUS):
            spent += searched.seconds
            est = searched
        elif (done := final(searched)) is not None:
            return done
        if held is not None:
            held.seconds = spent
            return held
    tried = [(scales[i], scales[j])]
    ratios = [free[i] / free[j]]
    if mode == "auto":
        # trust the resolutions: the metric scales' ratio, and the per-map scales' when they differ
        ratios = [metric[i] / metric[j]]
        r_metric = metric[j] / metric[i]
        r_free = free[j] / free[i]
        if max(r_metric / r_free, r_free / r_metric) > RETRY_RATIO:
            if (done := final(ctx.estimate(i, j, free[i], free[j], mode))) is not None:
                return done
            tried.append((free[i], free[j]))
            ratios.append(free[i] / free[j])
        # the metric scales are capped at 1 (no upsampling), so maps of different declared
        # resolutions can be left at different content scales: undo the declared ratio
        r_decl = ctx.maps[i].resolution / ctx.maps[j].resolution
        si, sj = (metric[i], metric[i] / r_decl) if r_decl >= 1.0 else (metric[j] * r_decl, metric[j])
        far = all(max(si / ti, ti / si, sj / tj, tj / sj) >= LADDER_SKIP for ti, tj in tried)
        if (
            far
            and min(si * max(ctx.maps[i].width, ctx.maps[i].height), sj * max(ctx.maps[j].width, ctx.maps[j].height))
            >= MIN_WORK_SIDE
        ):
            if (done := final(ctx.estimate(i, j, si, sj, mode))) is not None:
                return done
            tried.append((si, sj))
    # dense features and a looser ratio test at the scales already tried (upsampled too when small)
    for si, sj in [z for t in tried for z in _zoomed(ctx, i, j, *t)]:
        if (done := dense(si, sj)) is not None:
            return done
    if mode == "free" and dense_ok and ctx.detector != SECOND_DETECTOR:
        # a second detector (its keypoints and descriptors fail differently), at the scales tried
        for si, sj in tried:
            if (done := final(ctx.estimate(i, j, si, sj, mode, detector=SECOND_DETECTOR))) is not None:
                return done
    if mode == "fixed":
        return est
    if mode == "auto":
        candidates = _ladder_scales(ctx, i, j, metric[i], ratios, tried)
    else:
        ratios += [r for x in SCALE_LADDER for r in (x, 1.0 / x)]
        candidates = _ladder_scales(ctx, i, j, free[i], ratios, tried)
    for si, sj in candidates:
        # normal features first (no weak hypotheses this far down), then dense ones at the same scales
        if (done := final(ctx.estimate(i, j, si, sj, mode, allow_weak=False))) is not None:
            return done
        if (done := dense(si, sj)) is not None:
            return done
    if mode == "free" and dense_ok:
        # the coarse ladder's rungs are too far apart for sparse maps' dense features: finer
        # rungs around the wall-thickness prior (which runs low on explored maps)
        prior = ctx.wall_thickness(j) / max(ctx.wall_thickness(i), 1e-6)
        fine = [prior * FINE_STEP**k for k in FINE_STEPS]
        for si, sj in _ladder_scales(ctx, i, j, free[i], fine, list(dense_tried), skip=FINE_SKIP):
            if (done := dense(si, sj)) is not None:
                return done
    return est


def _common_resolution(
    maps: Sequence[GridMap], mode: str, faults: Sequence[str | None] | None = None
) -> tuple[list[GridMap], list[np.ndarray]]:
    """The maps pairs are estimated on, and each input's pixel transform into its working map.

    In ``"auto"`` and ``"fixed"`` mode maps of different declared resolutions are brought
    to the coarsest one (see the module docstring); otherwise the maps are used as given. Maps
    with a fault (``faults``, :func:`_input_fault`) are left as they are and set no resolution.
    """
    identity = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    sound = [True] * len(maps) if faults is None else [f is None for f in faults]
    resolutions = [g.resolution for g, ok in zip(maps, sound, strict=True) if ok]
    if mode == "free" or not resolutions or max(resolutions) / min(resolutions) <= SAME_RESOLUTION:
        return list(maps), [identity] * len(maps)
    coarsest = max(resolutions)
    out = [
        coarsened(g, coarsest) if ok and coarsest / g.resolution > SAME_RESOLUTION else (g, identity)
        for g, ok in zip(maps, sound, strict=True)
    ]
    return [g for g, _ in out], [t for _, t in out]


def _to_inputs(est: PairEstimate, to_i: np.ndarray, to_j: np.ndarray) -> PairEstimate:
    """Carry an estimate made on working maps back to the inputs' pixels (j's px -> i's px)."""
    if est.transform is not None:
        est.transform = compose(invert(to_i), compose(est.transform, to_j))
        est.scale = similarity_params(est.transform)[3]
    if est.correspondences is not None:
        est.correspondences = apply(invert(to_j), est.correspondences)
    return est


def _input_fault(grid: GridMap) -> str | None:
    """Why ``grid`` cannot be aligned at all (a resolution or origin out of bounds,
    :func:`~fleetmesh.mapmerge.grid.declared_fault`; too few occupied cells), or None."""
    if (declared := declared_fault(grid)) is not None:
        return declared
    occupied = int(np.count_nonzero(grid.occupied_mask()))
    if occupied >= MIN_STRUCTURE:
        return None
    return (
        f"it has no walls or other structure to align on ({occupied} occupied cells, at least {MIN_STRUCTURE} needed)"
    )


def _unaligned(reason: str, keypoints: tuple[int, int] = (0, 0)) -> PairEstimate:
    return PairEstimate(None, 0, 0, 0.0, None, False, reason, keypoints, 0.0)


def _workers(n: int) -> int:
    return max(1, min(n, os.cpu_count() or 1, 4))


def estimate_pair(
    a: GridMap, b: GridMap, *, detector: str = DEFAULT_DETECTOR, scale: str = "auto", threads: int | None = None
) -> PairEstimate:
    """Estimate and verify the transform between two maps.

    Args:
        a: the fixed map.
        b: the moving map.
        detector: one of :data:`DETECTORS`.
        scale: ``"auto"``, ``"fixed"`` or ``"free"`` (see :mod:`fleetmesh.mapmerge.pair`).
        threads: detect the two maps on this many threads (default: up to 2, as the cores allow).

    Returns:
        :class:`PairEstimate` whose ``transform`` (2x3) maps PIXEL coords
        (x=col, y=row, row 0 at the top) of b into pixel coords of a;
        ``accepted`` is True only when the transform verified by cell agreement.
    """
    t0 = time.perf_counter()
    det = check_detector(detector)
    mode = check_scale_mode(scale)
    fault_a, fault_b = _input_fault(a), _input_fault(b)
    if fault_a is not None or fault_b is not None:
        return _unaligned(f"not aligned: {'a' if fault_a is not None else 'b'}: {fault_a or fault_b}")
    maps, to_work = _common_resolution([a, b], mode)
    ctx = _Context(maps, det, MAX_KEYPOINTS, _workers(2) if threads is None else max(1, threads))
    est = _to_inputs(_estimate_pair_ctx(ctx, 0, 1, _metric_scales(maps), _free_scales(maps), mode), *to_work)
    est.seconds = time.perf_counter() - t0
    return est


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(m)[:2]]


def _world_pose(grid: GridMap, merged: GridMap, pixel_transform: np.ndarray) -> WorldPose:
    world = merged.world_from_pixel() @ to3(pixel_transform) @ np.linalg.inv(grid.world_from_pixel())
    tx, ty, yaw, s = similarity_params(world[:2])
    return WorldPose(x=tx, y=ty, yaw=yaw, scale=s)


def merge(
    maps: Sequence[GridMap],
    *,
    detector: str = DEFAULT_DETECTOR,
    scale: str = "auto",
    rule: str = "max",
    max_keypoints: int = MAX_KEYPOINTS,
) -> MergeResult:
    """Merge occupancy grids into one.

    Args:
        maps: any number of maps (at least one), in any order.
        detector: one of :data:`DETECTORS`.
        scale: ``"auto"`` (trust the resolutions unless the maps say otherwise),
            ``"fixed"`` (rigid at the resolutions' ratio) or ``"free"``
            (estimate the scale; the resolutions may be wrong).
        rule: fusion rule, ``"max"`` or ``"vote"`` (see :mod:`fleetmesh.mapmerge.fuse`).
        max_keypoints: keypoints kept per map.

    Returns:
        :class:`MergeResult`. ``transforms[k]`` maps input k's PIXEL coords into
        the merged map's pixel coords (None for inputs left out). The merged
        map keeps the reference map's resolution and yaw; its origin is placed
        so the reference's cells keep their world positions. Permuting the
        inputs permutes ``transforms`` and the report's indices only.

    Raises:
        MergeConfigError: no maps, or an unknown detector, scale mode or rule.
    """
    t_start = time.perf_counter()
    det = check_detector(detector)
    mode = check_scale_mode(scale)
    if rule not in FUSION_RULES:
        raise MergeConfigError(f"unknown fusion rule {rule!r}; choose one of {', '.join(FUSION_RULES)}")
    maps = list(maps)
    n = len(maps)
    if n == 0:
        raise MergeConfigError("no maps to merge")
    faults = [_input_fault(g) for g in maps]
    work, to_work = _common_resolution(maps, mode, faults)
    # known cells counted at the common resolution (a map of 1 mm cells is not 50 times the map
    # of 5 cm cells it is brought to: the smaller one would be searched over the larger's walls)
    known = [g.known_cells() for g in work]
    # maps with structure first: a blank map is never the reference
    order = sorted(range(n), key=lambda k: (faults[k] is not None, -known[k], maps[k].content_hash(), k))
    rank = {k: p for p, k in enumerate(order)}
    timings: dict[str, float] = {}

    metric, free = _metric_scales(work), _free_scales(work)
    ctx = _Context(work, det, max_keypoints, _workers(n))
    t = time.perf_counter()
    if n > 1:
        first = free if mode == "free" else metric
        # the scales the first attempt detects at: the coarse ones where they apply, rounded as
        # _Context.estimate rounds them (else these detections would be made again)
        ctx.prepare(
            [
                (k, _coarse_scale(work[k], first[k], mode) or round(first[k], 6), False, det)
                for k in order
                if faults[k] is None
            ]
        )
    timings["detect"] = time.perf_counter() - t

    def one_pair(ij: tuple[int, int]) -> PairEstimate:
        i, j = ij
        fault = next(((k, f) for k in ij if (f := faults[k]) is not None), None)
        if fault is not None:
            return _unaligned(f"not aligned: {_label(maps, fault[0])}: {fault[1]}")
        gi, gj = work[i], work[j]
        key = (gi.content_hash(), gj.content_hash(), metric[i], metric[j], free[i], free[j], mode, det, max_keypoints)
        t0 = time.perf_counter()
        est = cache.PAIRS.get_or_make(key, lambda: _estimate_pair_ctx(ctx, i, j, metric, free, mode))
        est.seconds = time.perf_counter() - t0  # a cache hit costs (almost) nothing
        return _to_inputs(est, to_work[i], to_work[j])

    t = time.perf_counter()
    pair_keys = [(order[p], order[q]) for p in range(n) for q in range(p + 1, n)]
    pairs: dict[tuple[int, int], PairEstimate] = {}
    if pair_keys:
        with ThreadPoolExecutor(max_workers=_workers(len(pair_keys))) as pool:
            results = list(pool.map(one_pair, pair_keys))
        pairs = dict(zip(pair_keys, results, strict=True))
    timings["pairs"] = time.perf_counter() - t

    # graph over canonical positions, so ties break the same way for any input order
    t = time.perf_counter()
    edges = [
        Edge(
            i=rank[i],
            j=rank[j],
            transform=est.transform,
            weight=est.confidence,
            points_j=est.correspondences if est.correspondences is not None else np.zeros((0, 2)),
            rigid=est.rigid,
        )
        for (i, j), est in pairs.items()
        if est.accepted and est.transform is not None
    ]
    comps = components(n, edges)
    chosen = max(
        comps,
        key=lambda c: (len(c), any(faults[order[p]] is None for p in c), sum(known[order[p]] for p in c), -c[0]),
    )
    solution = solve_poses(chosen, chosen[0], edges)
    timings["graph"] = time.perf_counter() - t

    t = time.perf_counter()
    members = [order[p] for p in solution.nodes]
    ref = order[solution.reference]
    poses = {order[p]: m for p, m in solution.poses.items()}
    x0, y0, width, height = canvas_bounds([maps[k] for k in members], [poses[k] for k in members])
    shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0]])
    placed = {k: compose(shift, poses[k]) for k in members}
    transforms: list[np.ndarray | None] = [placed.get(k) for k in range(n)]
    cells = fuse([maps[k] for k in members], [placed[k] for k in members], (width, height), rule)
    rg = maps[ref]
    ox, oy, yaw = rg.origin
    lx, ly = x0 * rg.resolution, (rg.height - y0 - height) * rg.resolution
    origin = (ox + math.cos(yaw) * lx - math.sin(yaw) * ly, oy + math.sin(yaw) * lx + math.cos(yaw) * ly, yaw)
    merged = GridMap(cells=cells, resolution=rg.resolution, origin=origin, name="merged")
    timings["fuse"] = time.perf_counter() - t

    report = _report(maps, order, pairs, solution, members, ref, transforms, merged, comps, det, mode, rule, faults)
    report.timings = {k: round(v, 4) for k, v in timings.items()}
    report.seconds = round(time.perf_counter() - t_start, 4)
    left = [k for k in range(n) if transforms[k] is None]
    return MergeResult(merged=merged, transforms=transforms, report=report, left_out=left, pairs=pairs)


def _label(maps: Sequence[GridMap], k: int) -> str:
    return f"#{k} {maps[k].name!r}" if maps[k].name else f"#{k}"


def _report(
    maps: list[GridMap],
    order: list[int],
    pairs: dict[tuple[int, int], PairEstimate],
    solution: GraphSolution,
    members: list[int],
    ref: int,
    transforms: list[np.ndarray | None],
    merged: GridMap,
    comps: list[list[int]],
    detector: str,
    mode: str,
    rule: str,
    faults: list[str | None],
) -> MergeReport:
    rank = {k: p for p, k in enumerate(order)}
    member_set = set(members)
    placements = []
    for k, grid in enumerate(maps):
        m = transforms[k]
        placements.append(
            MapPlacement(
                index=k,
                name=grid.name,
                merged=m is not None,
                reference=k == ref,
                pixel_transform=_matrix(m) if m is not None else None,
                world_transform=_world_pose(grid, merged, m) if m is not None else None,
                known_cells=grid.known_cells(),
            )
        )
    pair_reports = []
    for (i, j), est in sorted(pairs.items(), key=lambda kv: (min(kv[0]), max(kv[0]))):
        key = (rank[i], rank[j])
        used = est.accepted and i in member_set and j in member_set and key not in solution.dropped_edges
        reason = est.reason
        if est.accepted and key in solution.dropped_edges:
            reason = f"{est.reason}; dropped: {solution.dropped_edges[key]}"
        pair_reports.append(
            PairReport(
                i=i,
                j=j,
                name_i=maps[i].name,
                name_j=maps[j].name,
                matches=est.matches,
                inliers=est.inliers,
                confidence=round(est.confidence, 4),
                acceptance=None if est.acceptance is None else round(est.acceptance, 4),
                wall_agreement=None if est.wall_agreement is None else round(est.wall_agreement, 4),
                overlap_cells=est.overlap,
                scale=None if est.scale is None else round(est.scale, 5),
                rigid=est.rigid,
                accepted=est.accepted,
                used=used,
                residual_px=round(solution.residuals[key], 3) if key in solution.residuals else None,
                reason=reason,
                keypoints=est.keypoints,
                seconds=round(est.seconds, 4),
                transform=_matrix(est.transform) if est.transform is not None else None,
            )
        )
    left: list[LeftOut] = []
    comp_of = {order[p]: [order[q] for q in c] for c in comps for p in c}
    for k in range(len(maps)):
        if k in member_set:
            continue
        mine = [(ij, est) for ij, est in pairs.items() if k in ij]
        if (fault := faults[k]) is not None:
            reason = f"not aligned: {fault}"
        elif any(est.accepted for _, est in mine):
            group = sorted(comp_of[k])
            others = ", ".join(_label(maps, g) for g in group)
            reason = (
                f"its group ({others}) does not connect to the merged group of {len(members)} map(s); "
                "only the largest group is merged"
            )
        elif not mine:
            reason = "no other map to match"
        else:
            (bi, bj), best = max(mine, key=lambda kv: (kv[1].inliers, -min(kv[0]), -max(kv[0])))
            other = bj if bi == k else bi
            reason = f"matched no other map (best attempt, with {_label(maps, other)}: {best.reason})"
        left.append(LeftOut(index=k, name=maps[k].name, reason=reason))
    info = MergedInfo(
        width=merged.width,
        height=merged.height,
        resolution=merged.resolution,
        origin=merged.origin,
        known_cells=merged.known_cells(),
    )
    return MergeReport(
        detector=detector,
        scale_mode=mode,
        fusion_rule=rule,
        inputs=len(maps),
        reference=ref,
        merged=info,
        maps=placements,
        pairs=pair_reports,
        left_out=left,
    )
