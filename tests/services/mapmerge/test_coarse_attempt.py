"""The merger's coarse first attempt: features detected at a reduced working scale, hypotheses
refined and verified at full resolution, no wall search; its accept or ambiguous verdict ends the
attempts, any other failure leaves the pair to the full-scale attempt."""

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
pair_mod = importlib.import_module("fleetmesh.mapmerge.pair")


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[tuple[bool, float, float, PairEstimate]]:
    """Record every attempt the ladder makes (coarse or not, its scales, its outcome), running it for real."""
    calls: list[tuple[bool, float, float, PairEstimate]] = []
    real = mm._Context.estimate

    def recording(self: Any, i: int, j: int, si: float, sj: float, mode: str, **kw: Any) -> PairEstimate:
        est = real(self, i, j, si, sj, mode, **kw)
        calls.append((not kw.get("search_walls", True), si, sj, PairEstimate(**vars(est))))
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
    cheap = ctx.estimate(0, 1, *coarse, "auto", search_walls=False)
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
    # a coarse scale far too small for the walls: its features find nothing that verifies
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


def test_the_coarse_attempt_never_searches_the_walls(
    synth: SimpleNamespace, robots, monkeypatch: pytest.MonkeyPatch
) -> None:
    # features that find nothing (a coarse scale far too small): the coarse attempt fails without
    # the correlative wall search, which the full-scale attempt runs when its features fail too
    monkeypatch.setattr(mm, "COARSE", 0.15)
    monkeypatch.setattr(mm, "COARSE_MIN_SIDE", 1)
    searched: list[int] = []
    real = pair_mod.searched_candidates

    def counting(*args: Any, **kw: Any) -> Any:
        searched.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(pair_mod, "searched_candidates", counting)
    _, parts = robots
    a, b = synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)
    ctx = mm._Context([a.grid, b.grid], "akaze", MAX_KEYPOINTS, 1)
    s = mm._metric_scales(ctx.maps)
    coarse = mm._coarse_scales(ctx, 0, 1, s[0], s[1], "auto")
    assert coarse is not None
    cheap = ctx.estimate(0, 1, *coarse, "auto", search_walls=False)
    assert not cheap.accepted and not searched, cheap.reason
    # the same features with the search allowed: the walls are searched
    ctx.estimate(0, 1, *coarse, "auto")
    assert searched


def test_an_ambiguous_coarse_verdict_ends_the_attempts(synth: SimpleNamespace, monkeypatch: pytest.MonkeyPatch) -> None:
    # a point-symmetric warehouse and its exact half turn (test_twins.py): the coarse attempt finds
    # the indistinguishable twin; the pair is refused there, no later attempt may merge it
    half = synth.world(3, size=(210, 420), shelves=True)
    canvas = np.vstack([half, half[::-1, ::-1]])
    h, w = canvas.shape
    a = synth.explore(canvas, synth.free_viewpoints(canvas, (10, 10, int(w * 0.65), h - 10), 12, 5))
    b = np.ascontiguousarray(a[::-1, ::-1])
    calls = _spy(monkeypatch)
    est = estimate_pair(GridMap(a, 0.05), GridMap(b, 0.05), threads=1)
    assert len(calls) == 1 and calls[0][0] and calls[0][3].reason.startswith(AMBIGUOUS), calls[0][3].reason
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
