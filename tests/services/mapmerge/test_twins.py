"""Twins told apart by free-space evidence, and twins the maps cannot tell apart.

A wall of one map deep in the other's observed free space (the other lidar saw through it) is
strong evidence against a pose; a wall just beyond the tolerance is not (verify.py). A rival
that the walls contradict deeply is told apart, a best that is deeply contradicted is refuted
(ambiguity.py); an exactly symmetric pair shows no such evidence and stays refused."""

from __future__ import annotations

import importlib
import math
from types import SimpleNamespace

import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, ambiguity, estimate_pair
from fleetmesh.mapmerge.ambiguity import MIN_DEEP_M, refutes_deeply, told_apart_by_depth, twins
from fleetmesh.mapmerge.evaluate import (
    build_case,
    eval_points,
    full_sweeps,
    is_correct,
    synthetic_sources,
    transform_error,
)
from fleetmesh.mapmerge.generate import LidarConfig
from fleetmesh.mapmerge.verify import Verification, verify_pair

mm = importlib.import_module("fleetmesh.mapmerge.merge")  # the module, not the merge() the package exports

IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def room(extra: tuple[tuple[slice, slice], ...] = ()) -> np.ndarray:
    """A 120x160 walled room (walls 2 px thick), free inside, with extra wall pieces."""
    cells = np.zeros((120, 160), np.int8)
    cells[:2, :] = cells[-2:, :] = cells[:, :2] = cells[:, -2:] = 100
    for rows, cols in extra:
        cells[rows, cols] = 100
    return cells


def test_a_wall_deep_in_observed_free_space_is_a_deep_contradiction() -> None:
    a = GridMap(room(), 0.05)
    b = GridMap(room(((slice(50, 52), slice(40, 80)),)), 0.05)  # a 2 m wall in the middle of a's free room
    v = verify_pair(a, b, IDENTITY)
    assert v.deep_contradictions == 80 == v.contradictions


def test_a_wall_just_beyond_the_tolerance_is_no_deep_contradiction() -> None:
    a = GridMap(room(((slice(50, 52), slice(40, 80)),)), 0.05)
    b = GridMap(room(((slice(53, 55), slice(40, 80)),)), 0.05)  # the same wall, 3 px off
    v = verify_pair(a, b, IDENTITY)
    assert v.contradictions > 0
    assert v.deep_contradictions == 0


def test_depth_tells_apart_only_when_the_best_is_not_deeply_contradicted_itself() -> None:
    def v(contradictions: int, deep: int, wall: float = 0.99, fraction: float = 0.5) -> Verification:
        return Verification(0.99, wall, 10000, fraction, 2000, True, "verified", contradictions, 0.05, 2000, deep)

    cells = int(2 * MIN_DEEP_M / 0.05)  # MIN_DEEP_M of wall, in cells of both maps
    assert twins(v(20, 0), v(20 + cells - 2, cells - 2))  # less than the bar: still twins
    assert told_apart_by_depth(v(20, 0), v(20 + cells, cells)) and not twins(v(20, 0), v(20 + cells, cells))
    # a best deeply contradicted itself tells nothing apart by depth
    assert not told_apart_by_depth(v(40, cells), v(40 + 2 * cells, 3 * cells))
    # ... and a clean rival with the strict thresholds refutes it; one fitting loosely does not
    assert refutes_deeply(v(10, 0), v(30, cells))
    assert not refutes_deeply(v(10, 0, wall=0.85), v(30, cells))
    assert not refutes_deeply(v(10, 0, fraction=0.1), v(30, cells))


def test_an_office_twin_that_free_space_separates_is_merged_correctly(monkeypatch: pytest.MonkeyPatch) -> None:
    # an explored pair of a generated office (rows of equal rooms): a rival (a shift by a room) fits
    # the walls within the 1 m contradiction bar, but lays walls deep in the other robot's observed
    # free space; the true alignment lays none there, and the wider search finds no twin as clean.
    # Judged by the full-scale attempt: the coarse first attempt's features propose another twin
    # there (one that contradicts fewer walls than the truth), which refuses the pair as ambiguous
    monkeypatch.setattr(mm, "COARSE_MIN_SIDE", 10**9)
    sweep = next(s for s in full_sweeps() if s.name == "explored-random")
    src = next(s for s in synthetic_sources(0, 0, 1) if s.building == "office")
    case = build_case(src, sweep, 3, 0, LidarConfig())
    est = estimate_pair(case.a, case.b, scale=sweep.scale_mode, threads=1)
    assert est.accepted, est.reason
    assert is_correct(*transform_error(est.transform, case.truth, eval_points(case.b))), est.reason
    # it is the depth that tells them apart: weighed by contradictions alone they are twins
    monkeypatch.setattr(ambiguity, "MIN_DEEP_M", math.inf)
    without = estimate_pair(case.a, case.b, scale=sweep.scale_mode, threads=1)
    assert not without.accepted and without.reason.startswith("ambiguous"), without.reason


def test_an_exactly_point_symmetric_floor_stays_refused(synth: SimpleNamespace) -> None:
    # a warehouse made point symmetric, explored by two robots from viewpoints that are each
    # other's half turn: b is a turned exactly, so the turned alignment and the true one both
    # fit every wall and every free cell; nothing in the maps tells them apart
    half = synth.world(3, size=(210, 420), shelves=True)
    canvas = np.vstack([half, half[::-1, ::-1]])
    h, w = canvas.shape
    views = synth.free_viewpoints(canvas, (10, 10, int(w * 0.65), h - 10), 12, 5)
    a = synth.explore(canvas, views)
    # what the second robot maps from the half-turned viewpoints, in the canvas frame (the ray
    # caster's rounding is not exactly symmetric, so the symmetry is applied to a directly)
    b = np.ascontiguousarray(a[::-1, ::-1])
    est = estimate_pair(GridMap(a, 0.05), GridMap(b, 0.05), threads=1)
    assert not est.accepted, est.reason
    assert est.reason.startswith("ambiguous"), est.reason


@pytest.mark.parametrize("k", [3, 4])
def test_the_point_symmetric_floor_enlarged_stays_refused(synth: SimpleNamespace, k: int) -> None:
    # the floor above with b enlarged k times, its declared resolution unchanged ("free" mode):
    # the enlarged copy holds no more evidence than b itself, so it stays refused. A rival a
    # coarse cell off used to read as k^2 times the metres of contradicted wall it is
    half = synth.world(3, size=(210, 420), shelves=True)
    canvas = np.vstack([half, half[::-1, ::-1]])
    h, w = canvas.shape
    views = synth.free_viewpoints(canvas, (10, 10, int(w * 0.65), h - 10), 12, 5)
    a = synth.explore(canvas, views)
    b = np.kron(np.ascontiguousarray(a[::-1, ::-1]), np.ones((k, k), np.int8))
    est = estimate_pair(GridMap(a, 0.05), GridMap(b, 0.05), scale="free", threads=1)
    assert not est.accepted, est.reason
    assert est.reason.startswith("ambiguous"), est.reason
