"""The merger's coarse first attempt: features detected at a reduced working scale, hypotheses
refined and verified at full resolution; only a decisive accept ends the attempts there."""

from __future__ import annotations

import importlib
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, estimate_pair
from fleetmesh.mapmerge.features import MAX_KEYPOINTS
from fleetmesh.mapmerge.match import mean_shift
from fleetmesh.mapmerge.pair import AMBIGUOUS, PairEstimate
from fleetmesh.mapmerge.refine import occupied_points

mm = importlib.import_module("fleetmesh.mapmerge.merge")  # the module, not the merge() the package exports


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[tuple[bool, float, float, PairEstimate]]:
    """Record every attempt the ladder makes (coarse or not, its scales, its outcome), running it for real."""
    calls: list[tuple[bool, float, float, PairEstimate]] = []
    real = mm._Context.estimate

    def recording(self: Any, i: int, j: int, si: float, sj: float, mode: str, **kw: Any) -> PairEstimate:
        est = real(self, i, j, si, sj, mode, **kw)
        calls.append((bool(kw.get("dominant_only", False)), si, sj, PairEstimate(**vars(est))))
        return est

    monkeypatch.setattr(mm._Context, "estimate", recording)
    return calls


def test_the_coarse_and_the_full_attempt_find_the_same_pose(synth: SimpleNamespace, robots) -> None:
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    ctx = mm._Context([a.grid, b.grid], "akaze", MAX_KEYPOINTS, 1)
    s = mm._metric_scales(ctx.maps)
    coarse = mm._coarse_scales(ctx, 0, 1, s[0], s[1], "auto")
    assert coarse is not None and coarse[0] < s[0]
    cheap = ctx.estimate(0, 1, *coarse, "auto", dominant_only=True)
    full = ctx.estimate(0, 1, s[0], s[1], "auto")
    assert cheap.accepted and full.accepted, (cheap.reason, full.reason)
    assert cheap.transform is not None and full.transform is not None
    # the same alignment, refined at full resolution to the same accuracy (each within a pixel)
    assert mean_shift(cheap.transform, full.transform, occupied_points(b.grid)) <= 1.5
    for est in (cheap, full):
        mean, worst = synth.transform_error(est.transform, synth.pair_gt(a, b), b.grid)
        assert mean <= 1.0 and worst <= 2.0, (mean, worst)


def test_a_decided_coarse_attempt_is_the_only_attempt(
    synth: SimpleNamespace, robots, monkeypatch: pytest.MonkeyPatch
) -> None:
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    calls = _spy(monkeypatch)
    est = estimate_pair(a.grid, b.grid, threads=1)
    assert est.accepted, est.reason
    assert [c[0] for c in calls] == [True]


def test_there_is_no_coarse_attempt_when_the_scale_is_estimated(
    synth: SimpleNamespace, robots, monkeypatch: pytest.MonkeyPatch
) -> None:
    # "free" mode: a coarse accept can miss the rival the full attempt finds (test_twins.py's
    # point-symmetric floor enlarged 4x), so its first attempt is the full-scale one
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    calls = _spy(monkeypatch)
    est = estimate_pair(a.grid, b.grid, scale="free", threads=1)
    assert est.accepted, est.reason
    assert not any(c[0] for c in calls)


def test_a_pair_the_coarse_attempt_cannot_decide_merges_through_the_full_one(
    synth: SimpleNamespace, robots, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a coarse scale far too small for the walls: it finds no dominant hypothesis
    monkeypatch.setattr(mm, "COARSE", 0.15)
    monkeypatch.setattr(mm, "COARSE_MIN_SIDE", 1)
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    calls = _spy(monkeypatch)
    est = estimate_pair(a.grid, b.grid, threads=1)
    assert calls[0][0] and not calls[0][3].accepted, calls[0][3].reason
    assert len(calls) >= 2 and not calls[1][0]
    assert est.accepted, est.reason
    assert est.transform is not None
    mean, worst = synth.transform_error(est.transform, synth.pair_gt(a, b), b.grid)
    assert mean <= 3.0 and worst <= 8.0, (mean, worst)


def test_the_coarse_attempt_follows_only_a_dominant_hypothesis(synth: SimpleNamespace, robots) -> None:
    # without a dominant first hypothesis it fails at once, before any refinement or rival search
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[2], 200.0)
    ctx = mm._Context([a.grid, b.grid], "akaze", MAX_KEYPOINTS, 1)
    s = mm._metric_scales(ctx.maps)
    full = ctx.estimate(0, 1, s[0], s[1], "auto")
    cheap = ctx.estimate(0, 1, s[0], s[1], "auto", dominant_only=True)
    if full.accepted and full.matches - full.inliers < max(8, full.inliers // 3):
        assert cheap.accepted
    else:
        assert not cheap.accepted and cheap.reason.startswith("no dominant hypothesis")


def test_an_ambiguous_coarse_verdict_does_not_end_the_attempts(
    synth: SimpleNamespace, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a point-symmetric warehouse and its exact half turn (test_twins.py): the coarse attempt's
    # dominant hypothesis has an indistinguishable twin; the full-scale attempt must still run
    half = synth.world(3, size=(210, 420), shelves=True)
    canvas = np.vstack([half, half[::-1, ::-1]])
    h, w = canvas.shape
    a = synth.explore(canvas, synth.free_viewpoints(canvas, (10, 10, int(w * 0.65), h - 10), 12, 5))
    b = np.ascontiguousarray(a[::-1, ::-1])
    calls = _spy(monkeypatch)
    est = estimate_pair(GridMap(a, 0.05), GridMap(b, 0.05), threads=1)
    assert calls[0][0] and calls[0][3].reason.startswith(AMBIGUOUS), calls[0][3].reason
    assert len(calls) >= 2 and not calls[1][0]
    assert not est.accepted and est.reason.startswith(AMBIGUOUS), est.reason


def test_merge_detects_each_map_once_when_the_coarse_attempt_decides(synth: SimpleNamespace, robots) -> None:
    # merge() detects every map up front at the scales the first attempt uses: the coarse ones,
    # keyed as the attempt keys them, so the pair detects nothing again
    from fleetmesh.mapmerge import cache, merge

    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    cache.clear()
    before = cache.DETECTIONS.misses
    result = merge([a.grid, b.grid])
    assert [est.accepted for est in result.pairs.values()] == [True]
    assert cache.DETECTIONS.misses - before == 2
    detected = cache.DETECTIONS.keys()  # (map hash, working scale, ...)
    assert all(key[1] < 1.0 for key in detected)  # type: ignore[index]  # Hashable keys, tuples here
