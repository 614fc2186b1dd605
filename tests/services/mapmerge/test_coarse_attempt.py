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
from fleetmesh.mapmerge.pair import AMBIGUOUS
from fleetmesh.mapmerge.refine import occupied_points

from .conftest import Attempt, View

mm = importlib.import_module("fleetmesh.mapmerge.merge")  # the module, not the merge() the package exports
pair_mod = importlib.import_module("fleetmesh.mapmerge.pair")


@pytest.fixture
def easy(synth: SimpleNamespace, robots) -> tuple[View, View]:
    """Two views of the seed-0 warehouse that merge at the first attempt."""
    _, parts = robots
    return synth.view(parts[0], 0.0), synth.view(parts[1], 37.0)


def test_the_coarse_and_the_full_attempt_find_the_same_pose(synth: SimpleNamespace, easy) -> None:
    a, b = easy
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


def test_a_decided_coarse_attempt_is_the_only_attempt(easy, attempts: list[Attempt]) -> None:
    a, b = easy
    est = estimate_pair(a.grid, b.grid, threads=1)
    assert est.accepted, est.reason
    assert [c.coarse for c in attempts] == [True]


def test_there_is_no_coarse_attempt_when_the_scale_is_estimated(easy, attempts: list[Attempt]) -> None:
    # "free" mode: a coarse accept can miss the rival the full attempt finds (test_twins.py's
    # point-symmetric floor enlarged 4x), so its first attempt is the full-scale one
    a, b = easy
    est = estimate_pair(a.grid, b.grid, scale="free", threads=1)
    assert est.accepted, est.reason
    assert not any(c.coarse for c in attempts)


def test_a_pair_the_coarse_attempt_cannot_decide_merges_through_the_full_one(
    synth: SimpleNamespace, easy, attempts: list[Attempt], monkeypatch: pytest.MonkeyPatch
) -> None:
    # a coarse scale far too small for the walls: its features find nothing that verifies
    monkeypatch.setattr(mm, "COARSE", 0.15)
    monkeypatch.setattr(mm, "COARSE_MIN_SIDE", 1)
    a, b = easy
    est = estimate_pair(a.grid, b.grid, threads=1)
    assert attempts[0].coarse and not attempts[0].estimate.accepted, attempts[0].estimate.reason
    assert len(attempts) >= 2 and not attempts[1].coarse
    assert est.accepted, est.reason
    assert est.transform is not None
    mean, worst = synth.transform_error(est.transform, synth.pair_gt(a, b), b.grid)
    assert mean <= 3.0 and worst <= 8.0, (mean, worst)


def test_the_coarse_attempt_never_searches_the_walls(easy, monkeypatch: pytest.MonkeyPatch) -> None:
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
    a, b = easy
    ctx = mm._Context([a.grid, b.grid], "akaze", MAX_KEYPOINTS, 1)
    s = mm._metric_scales(ctx.maps)
    coarse = mm._coarse_scales(ctx, 0, 1, s[0], s[1], "auto")
    assert coarse is not None
    cheap = ctx.estimate(0, 1, *coarse, "auto", search_walls=False)
    assert not cheap.accepted and not searched, cheap.reason
    # the same features with the search allowed: the walls are searched
    ctx.estimate(0, 1, *coarse, "auto")
    assert searched


def test_an_ambiguous_coarse_verdict_ends_the_attempts(synth: SimpleNamespace, attempts: list[Attempt]) -> None:
    # a point-symmetric warehouse and its exact half turn (test_twins.py): the coarse attempt finds
    # the indistinguishable twin; the pair is refused there, no later attempt may merge it
    half = synth.world(3, size=(210, 420), shelves=True)
    canvas = np.vstack([half, half[::-1, ::-1]])
    h, w = canvas.shape
    a = synth.explore(canvas, synth.free_viewpoints(canvas, (10, 10, int(w * 0.65), h - 10), 12, 5))
    b = np.ascontiguousarray(a[::-1, ::-1])
    est = estimate_pair(GridMap(a, 0.05), GridMap(b, 0.05), threads=1)
    first = attempts[0].estimate
    assert len(attempts) == 1 and attempts[0].coarse and first.reason.startswith(AMBIGUOUS), first.reason
    assert not est.accepted and est.reason.startswith(AMBIGUOUS), est.reason


def test_merge_detects_each_map_once_when_the_coarse_attempt_decides(easy) -> None:
    # merge() detects every map up front at the scales the first attempt uses: the coarse ones,
    # keyed as the attempt keys them, so the pair detects nothing again
    from fleetmesh.mapmerge import cache, merge

    a, b = easy
    cache.clear()
    before = cache.DETECTIONS.misses
    result = merge([a.grid, b.grid])
    assert [est.accepted for est in result.pairs.values()] == [True]
    assert cache.DETECTIONS.misses - before == 2
    detected = cache.DETECTIONS.keys()  # (map hash, working scale, ...)
    assert all(key[1] < 1.0 for key in detected)  # type: ignore[index]  # Hashable keys, tuples here
