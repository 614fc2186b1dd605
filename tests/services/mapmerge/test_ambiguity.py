"""Symmetric floors and rows of equal rooms: a merge the walls cannot tell from a rival is refused.

Also the correlative search (search.py): pairs with no usable features are aligned by their
walls at the known scale, and a symmetric floor found that way is still refused."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, estimate_pair
from fleetmesh.mapmerge.ambiguity import dominated, find_rivals, indistinguishable, refutes
from fleetmesh.mapmerge.evaluate import transform_error
from fleetmesh.mapmerge.features import Features
from fleetmesh.mapmerge.match import apply, invert
from fleetmesh.mapmerge.pair import estimate_from_features
from fleetmesh.mapmerge.refine import chamfer_field, occupied_points
from fleetmesh.mapmerge.search import correlative_hypotheses
from fleetmesh.mapmerge.verify import Verification, verify_pair


def corridor(rooms: int, width: int = 70, depth: int = 120, core_at: int | None = None) -> np.ndarray:
    """A corridor with ``rooms`` equal rooms on each side (doors at the same place), optionally a
    stair core (treads drawn) replacing the room pair ``core_at``. 0 free, 100 wall."""
    h, w = 2 * depth + 50, rooms * width + 20
    occ = np.zeros((h, w), np.uint8)
    cv2.rectangle(occ, (5, 5), (w - 6, h - 6), 1, 3)
    yc0, yc1 = 5 + depth, 5 + depth + 40
    for y in (yc0, yc1):
        cv2.line(occ, (5, y), (w - 6, y), 1, 3)
    for k in range(rooms + 1):
        x = 10 + k * width
        cv2.line(occ, (x, 5), (x, yc0), 1, 3)
        cv2.line(occ, (x, yc1), (x, h - 6), 1, 3)
        if k < rooms:
            for y in (yc0, yc1):
                cv2.rectangle(occ, (x + 10, y - 2), (x + 28, y + 2), 0, -1)  # doors
    if core_at is not None:
        x = 10 + core_at * width
        for t in range(20, yc0 - 10, 6):
            cv2.line(occ, (x + 8, t), (x + width // 2, t), 1, 1)
        cv2.rectangle(occ, (x + width // 2 + 5, 30), (x + width - 10, 60), 1, -1)
    return np.where(occ > 0, 100, 0).astype(np.int8)


def rotate180(cells: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(cells[::-1, ::-1])


def test_a_point_symmetric_overlap_is_refused_not_merged() -> None:
    floor = corridor(12)
    w = floor.shape[1]
    # a: the middle of the floor; b: the middle too, turned half a turn. The floor is symmetric
    # under that turn, so the true alignment (a half turn) and the identity both fit every wall.
    a = GridMap(floor[:, w // 4 : 3 * w // 4].copy(), 0.05)
    b = GridMap(rotate180(floor[:, w // 4 + 35 : 3 * w // 4 + 35]), 0.05)
    est = estimate_pair(a, b)
    assert not est.accepted, est.reason
    assert est.reason.startswith("ambiguous"), est.reason


def test_a_shift_by_one_room_is_found_as_a_rival() -> None:
    floor = corridor(10)
    a = GridMap(floor[:, :430].copy(), 0.05)
    b = GridMap(floor[:, 210:640].copy(), 0.05)
    truth = np.array([[1.0, 0.0, 210.0], [0.0, 1.0, 0.0]])
    rivals = find_rivals(a, b, truth, chamfer_field(a), occupied_points(b), scale=1.0, different_px=8.0)
    unturned = [r.transform for r in rivals if abs(r.transform[0, 0] - 1.0) < 0.01]
    along = [float(m[0, 2]) - 210.0 for m in unturned if abs(m[1, 2]) < 3.0]
    assert len(along) >= 2, unturned
    assert all(min(abs(s) % 70, 70 - abs(s) % 70) <= 3 for s in along), along  # whole rooms
    assert any(r.quarter_turns == 2 for r in rivals)  # and the half-turned twin
    assert all(r.verification.overlap > 0 for r in rivals)


def test_equal_rooms_at_low_overlap_are_refused() -> None:
    floor = corridor(14)
    a = GridMap(floor[:, :400].copy(), 0.05)
    b = GridMap(floor[:, 300:700].copy(), 0.05)  # they share a room and a half
    est = estimate_pair(a, b)
    if est.accepted:  # never wrongly
        assert est.transform is not None
        assert abs(est.transform[0, 2] - 300.0) < 3.0 and abs(est.transform[1, 2]) < 3.0, est.reason
    else:
        assert est.reason.startswith("ambiguous") or "overlap" in est.reason, est.reason


def test_equal_rooms_are_resolved_when_the_overlap_holds_what_differs() -> None:
    floor = corridor(10, core_at=4)
    a = GridMap(floor[:, :480].copy(), 0.05)
    b = GridMap(floor[:, 180:700].copy(), 0.05)
    est = estimate_pair(a, b)
    assert est.accepted, est.reason
    assert est.transform is not None
    assert abs(est.transform[0, 2] - 180.0) < 3.0 and abs(est.transform[1, 2]) < 3.0
    v = verify_pair(a, b, est.transform)
    assert v.ok and v.contradictions <= v.support * 0.05


@pytest.mark.parametrize("k", [2, 3])
def test_equal_rooms_with_a_stair_core_enlarged_are_still_resolved(k: int) -> None:
    # the row of equal rooms above whose overlap holds a stair core, b enlarged k times
    # with its declared resolution unchanged ("free" mode): weighed in the coarser map's cells,
    # the walls that differ still tell the shifts by a room apart
    floor = corridor(10, core_at=4)
    a = GridMap(floor[:, :480].copy(), 0.05)
    b = GridMap(np.kron(floor[:, 180:700], np.ones((k, k), np.int8)), 0.05)
    est = estimate_pair(a, b, scale="free", threads=1)
    assert est.accepted, est.reason
    assert est.transform is not None
    truth = np.array([[1.0 / k, 0.0, 180.0 + (1.0 - k) / (2 * k)], [0.0, 1.0 / k, (1.0 - k) / (2 * k)]])
    mean_err, max_err = transform_error(est.transform, truth, occupied_points(b))
    assert mean_err < 3.0 and max_err < 8.0, (mean_err, max_err, est.reason)


def turned(cells: np.ndarray, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``cells`` turned by ``deg`` into a larger canvas (unknown around), and the truth b -> a."""
    h, w = cells.shape
    side = int(np.hypot(h, w)) + 4
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), deg, 1.0)
    m[:, 2] += ((side - w) / 2, (side - h) / 2)
    out = cv2.warpAffine(
        cells.view(np.uint8),
        m,
        (side, side),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    ).view(np.int8)
    return np.ascontiguousarray(out), invert(m)


def error_px(m: np.ndarray, truth: np.ndarray, b: GridMap) -> float:
    pts = occupied_points(b)
    return float(np.linalg.norm(apply(m, pts) - apply(truth, pts), axis=1).mean())


def test_the_search_proposes_the_true_pose_of_a_turned_sparse_room(synth: SimpleNamespace) -> None:
    a = GridMap(synth.sparse_room(), 0.05)
    cells, truth = turned(synth.sparse_room(), 137.0)
    b = GridMap(cells, 0.05)
    poses = correlative_hypotheses(a, b, 1.0)
    assert poses
    assert min(error_px(m, truth, b) for m in poses) < 6.0


def test_a_pair_without_features_is_merged_by_the_search_at_a_known_scale(synth: SimpleNamespace) -> None:
    a = GridMap(synth.sparse_room(), 0.05)
    cells, truth = turned(synth.sparse_room(), 61.0)
    b = GridMap(cells, 0.05)
    est = estimate_from_features(a, b, synth.no_features(), synth.no_features(), scale="auto")
    assert est.accepted, est.reason
    assert "correlative search" in est.reason
    assert est.transform is not None and error_px(est.transform, truth, b) < 1.5
    # without a trusted scale there is nothing to search at: refused as before
    free = estimate_from_features(a, b, synth.no_features(), synth.no_features(), scale="free")
    assert not free.accepted and free.reason.startswith("too few feature matches")


def test_a_symmetric_floor_found_by_the_search_is_refused(synth: SimpleNamespace) -> None:
    floor = corridor(12)
    w = floor.shape[1]
    a = GridMap(floor[:, w // 4 : 3 * w // 4].copy(), 0.05)
    b = GridMap(rotate180(floor[:, w // 4 + 35 : 3 * w // 4 + 35]), 0.05)
    est = estimate_from_features(a, b, synth.no_features(), synth.no_features(), scale="fixed")
    assert not est.accepted
    assert est.reason.startswith("ambiguous"), est.reason


def features_at(points: np.ndarray, seed: int = 7) -> Features:
    """Keypoints at ``points`` with distinct random binary descriptors (the same seed gives the
    same descriptors: two maps built so match point for point)."""
    rng = np.random.default_rng(seed)
    desc = rng.integers(0, 256, (len(points), 61), dtype=np.uint8)
    return Features(np.asarray(points, np.float64), desc, cv2.NORM_HAMMING, 1.0, len(points), 0)


def test_a_wrong_feature_hypothesis_is_replaced_by_the_rival_that_refutes_it() -> None:
    # a row of equal rooms with a stair core: the features (as a repetitive layout can make them)
    # all agree on a shift by one room, which fits every wall but the core's; the rival search
    # finds the true shift, which contradicts no wall, and it is taken instead
    floor = corridor(10, core_at=4)
    a = GridMap(floor[:, :480].copy(), 0.05)
    b = GridMap(floor[:, 180:700].copy(), 0.05)
    wrong_shift = 180.0 + 70.0
    rng = np.random.default_rng(3)
    pts_b = np.column_stack([rng.uniform(20, 200, 14), rng.uniform(20, 270, 14)])
    est = estimate_from_features(
        a, b, features_at(pts_b + np.array([wrong_shift, 0.0])), features_at(pts_b), scale="fixed"
    )
    assert est.accepted, est.reason
    assert "refutes" in est.reason, est.reason
    assert est.transform is not None
    assert abs(est.transform[0, 2] - 180.0) < 3.0 and abs(est.transform[1, 2]) < 3.0


def test_refutation_needs_a_higher_share_of_contradicted_walls_not_only_more() -> None:
    def v(support: int, contradictions: int, fraction: float = 0.5) -> Verification:
        wall = support / (support + contradictions)
        return Verification(0.99, wall, 10000, fraction, 2000, True, "verified", contradictions, 0.05, support)

    # 100 cells (2.5 m) more contradicted, but in the same share: a larger overlap, not a wrong one
    assert not refutes(v(2000, 40), v(6000, 140))
    assert refutes(v(2000, 0), v(6000, 800))  # a seventh of the walls contradicted: refuted
    assert not refutes(v(2000, 0, fraction=0.1), v(6000, 800))  # too little overlap to judge
    # a best that fits well (2 % contradicted) is never replaced, however clean the rival
    assert not refutes(v(2000, 0), v(6000, 140))
    # a rival with far less support and no fewer contradictions is dominated, never ambiguous
    assert dominated(v(6000, 5, 0.9), v(2000, 8)) and not indistinguishable(v(6000, 5, 0.9), v(2000, 8))
    assert not dominated(v(6000, 5, 0.9), v(2000, 2))  # it contradicts less: it might be the truth
    assert not dominated(v(6000, 5, 0.5), v(2000, 8))  # a partial overlap: undecided
