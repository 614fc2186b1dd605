"""The final refinement places b to sub-pixel accuracy, and an overlap that cannot fix b within
tolerance is refused (accuracy.py); a's unknown area carries no evidence (refine.py)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, accuracy
from fleetmesh.mapmerge.accuracy import IMPRECISE, MAX_TOL_PX, displacement, known_points, settle
from fleetmesh.mapmerge.refine import chamfer_field, occupied_points, refine_transform
from fleetmesh.mapmerge.verify import verify_pair

RES = 0.05


def rooms_world() -> np.ndarray:
    """A 300x400 floor of unequal rooms and boxes (0 free, 100 wall): every direction is pinned."""
    occ = np.zeros((300, 400), np.uint8)
    cv2.rectangle(occ, (5, 5), (394, 294), 1, 2)
    cv2.line(occ, (130, 5), (130, 180), 1, 2)
    cv2.line(occ, (250, 120), (250, 294), 1, 2)
    cv2.line(occ, (5, 180), (90, 180), 1, 2)
    cv2.line(occ, (290, 90), (394, 90), 1, 2)
    cv2.rectangle(occ, (40, 40), (70, 60), 1, -1)
    cv2.rectangle(occ, (180, 220), (215, 235), 1, -1)
    cv2.circle(occ, (320, 200), 12, 1, -1)
    cv2.rectangle(occ, (160, 60), (175, 100), 1, -1)
    return np.where(occ > 0, 100, 0).astype(np.int8)


def corridor_world() -> np.ndarray:
    """A long straight corridor, nothing else: nothing fixes the position along it."""
    cells = np.full((200, 900), -1, np.int8)
    cells[90:111, :] = 0
    cells[88:90, :] = 100
    cells[111:113, :] = 100
    return cells


def window(world: np.ndarray, x0: int, x1: int) -> np.ndarray:
    """The world known only in columns x0..x1 (unknown elsewhere)."""
    cells = np.full_like(world, -1)
    cells[:, x0:x1] = world[:, x0:x1]
    return cells


def nudged(m: np.ndarray, deg: float, dx: float, dy: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    r = np.array([[c, -s], [s, c]])
    return np.column_stack([r @ m[:, :2], r @ m[:, 2] + [dx, dy]])


IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def assert_settled_sub_pixel(a_until: int, start: np.ndarray) -> None:
    """The rooms seen left of ``a_until`` and right of 120, settled from ``start``: accepted, placed
    to sub-pixel accuracy."""
    world = rooms_world()
    a, b = GridMap(window(world, 0, a_until), RES), GridMap(window(world, 120, 400), RES)
    v = verify_pair(a, b, start)
    assert v.ok
    out = settle(a, b, chamfer_field(a), occupied_points(b), start, v, scale=1.0)
    assert out.ok, out.reason
    mean, worst = displacement(out.transform, IDENTITY, known_points(b))
    assert mean < 0.5 and worst < 1.0, (mean, worst)


def test_settle_places_a_well_pinned_overlap_to_sub_pixel_accuracy() -> None:
    assert_settled_sub_pixel(260, nudged(IDENTITY, 0.6, 1.8, -1.4))


def test_settle_refuses_an_overlap_that_does_not_fix_b_within_tolerance() -> None:
    world = corridor_world()
    a, b = GridMap(window(world, 0, 500), RES), GridMap(window(world, 300, 900), RES)
    v = verify_pair(a, b, IDENTITY)
    assert v.ok  # every wall in the overlap agrees: verification alone would merge it
    out = settle(a, b, chamfer_field(a), occupied_points(b), IDENTITY, v, scale=1.0)
    assert not out.ok
    assert out.reason.startswith(IMPRECISE)
    assert out.local_rivals >= 1


def test_probed_alignments_are_measured_on_b_known_cells() -> None:
    world = rooms_world()
    b = GridMap(window(world, 120, 400), RES)
    mean, worst = displacement(IDENTITY, nudged(IDENTITY, 0.0, MAX_TOL_PX, 0.0), known_points(b))
    assert math.isclose(mean, MAX_TOL_PX) and math.isclose(worst, MAX_TOL_PX)


def test_walls_in_a_unknown_area_do_not_drag_the_refinement() -> None:
    # b saw a wall just beyond the edge of a's known area, 7 px from a wall a did see: pulled onto
    # a's wall, the refinement would slide b off the true alignment
    world = rooms_world()
    world_b = world.copy()
    world_b[20:280, 258:260] = 100  # a wall just past where a stopped seeing
    a, b = GridMap(window(world, 0, 256), RES), GridMap(window(world_b, 120, 400), RES)
    field = chamfer_field(a)
    assert not field.observed(np.array([[258.0, 100.0]]))[0] and field.observed(np.array([[200.0, 100.0]]))[0]
    pts = occupied_points(b, 100000)
    seen, _, _ = refine_transform(field, pts, IDENTITY, scale=1.0, start_tolerance=8.0, end_tolerance=1.0)
    blind, _, _ = refine_transform(
        field, pts, IDENTITY, scale=1.0, start_tolerance=8.0, end_tolerance=1.0, observed_only=False
    )
    known = known_points(b)
    assert displacement(seen, IDENTITY, known)[0] < 0.5
    assert displacement(blind, IDENTITY, known)[0] > displacement(seen, IDENTITY, known)[0]


def test_a_restart_is_judged_at_its_own_best_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    # restarts refined on only 50 of b's walls stop short of the accepted alignment's basin, a few
    # px off, where the walls cannot tell them from it: judged as they were left, they refused a
    # well-pinned overlap as imprecise. Refined as finely as the accepted alignment, they rejoin it
    monkeypatch.setattr(accuracy, "PROBE_POINTS", 50)
    assert_settled_sub_pixel(200, IDENTITY)


def _settle_both_ways(
    monkeypatch: pytest.MonkeyPatch, a: GridMap, b: GridMap, start: np.ndarray
) -> tuple[accuracy.Settled, accuracy.Settled, list[bool]]:
    """settle with restarts stopped once back near the settled alignment, then run to the end;
    and whether any restart stopped early."""
    field, pts = chamfer_field(a), occupied_points(b)
    v = verify_pair(a, b, start)
    stopped: list[bool] = []
    came_back = accuracy._came_back

    def watched(best: np.ndarray, known_b: np.ndarray) -> tuple[object, list[bool]]:
        test, flag = came_back(best, known_b)

        def watch(step: int, m: np.ndarray) -> bool:
            done = test(step, m)
            stopped.append(done)
            return done

        return watch, flag

    with monkeypatch.context() as patch:
        patch.setattr(accuracy, "_came_back", watched)
        early = settle(a, b, field, pts, start, v, scale=1.0)
    with monkeypatch.context() as patch:
        patch.setattr(accuracy, "RETURN_MIN_STEPS", 10**6)  # never back early: every restart to its end
        full = settle(a, b, field, pts, start, v, scale=1.0)
    return early, full, stopped


@pytest.mark.parametrize("a_until", [200, 260])
def test_restarts_stopped_once_back_give_the_verdict_of_full_restarts(
    monkeypatch: pytest.MonkeyPatch, a_until: int
) -> None:
    world = rooms_world()
    a, b = GridMap(window(world, 0, a_until), RES), GridMap(window(world, 120, 400), RES)
    early, full, stopped = _settle_both_ways(monkeypatch, a, b, nudged(IDENTITY, 0.6, 1.8, -1.4))
    assert any(stopped)  # the restarts came back: the early exit was taken
    assert early.ok and full.ok
    assert np.array_equal(early.transform, full.transform)
    assert early.local_rivals == full.local_rivals == 0


def test_restarts_that_leave_are_refined_to_the_end_and_still_refuse(monkeypatch: pytest.MonkeyPatch) -> None:
    world = corridor_world()
    a, b = GridMap(window(world, 0, 500), RES), GridMap(window(world, 300, 900), RES)
    early, full, _ = _settle_both_ways(monkeypatch, a, b, IDENTITY)
    assert not early.ok and not full.ok
    assert early.reason == full.reason and early.reason.startswith(IMPRECISE)
    assert early.local_rivals == full.local_rivals >= 1
