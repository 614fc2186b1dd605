"""Verification of maps of two resolutions: a wall of the coarser map is only known to within
half its cell, so the wall tolerance is at least that (verify.tolerance_px)."""

from __future__ import annotations

import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, estimate_pair
from fleetmesh.mapmerge.evaluate import build_case, full_sweeps, synthetic_sources, transform_error
from fleetmesh.mapmerge.generate import LidarConfig
from fleetmesh.mapmerge.refine import occupied_points
from fleetmesh.mapmerge.verify import TOLERANCE, tolerance_px, verify_pair

#: Fine px per coarse cell below.
K = 7


def fine_rooms() -> np.ndarray:
    """A floor of 1 px walls, each in the middle of a K-px block: the coarse cells that hold
    them reach K // 2 px (half a coarse cell) beyond them on either side."""
    side = 28 * K
    cells = np.zeros((side, side), np.int8)
    for i in (K // 2, 52, 108, 150, side - 1 - K // 2):  # each i % K == K // 2
        cells[i, K // 2 : side - K // 2] = 100
        cells[K // 2 : side - K // 2, i] = 100
    return cells


def coarsened(cells: np.ndarray, k: int) -> np.ndarray:
    """``cells`` on a k times coarser grid: a coarse cell is occupied if any of its fine ones is."""
    h, w = cells.shape
    blocks = cells.reshape(h // k, k, w // k, k)
    return np.where((blocks == 100).any(axis=(1, 3)), 100, 0).astype(np.int8)


def test_the_tolerance_is_at_least_half_a_coarse_cell() -> None:
    assert tolerance_px(1.0) == tolerance_px(2.0) == tolerance_px(4.02) == TOLERANCE
    assert tolerance_px(4.5) == tolerance_px(5.0) == 3
    assert tolerance_px(K) == 4


def test_a_coarse_maps_wall_within_half_a_coarse_cell_is_no_contradiction() -> None:
    a = GridMap(fine_rooms(), 0.05)
    b = GridMap(coarsened(fine_rooms(), K), 0.05 * K)
    truth = np.array([[K, 0.0, (K - 1) / 2], [0.0, K, (K - 1) / 2]])  # b px centres -> a px centres
    inverse = np.linalg.inv(np.vstack([truth, [0.0, 0.0, 1.0]]))[:2]
    for v in (verify_pair(a, b, truth), verify_pair(b, a, inverse)):  # either map the coarse one
        assert v.contradictions == 0 and v.ok, v
    # a wall well beyond the tolerance still contradicts: the fine map's walls moved 2 coarse cells
    off = truth + np.array([[0.0, 0.0, 2 * K], [0.0, 0.0, 0.0]])
    assert verify_pair(a, b, off).contradictions > 0


def test_the_hotel_crop_enlarged_4_5x_is_refused_not_merged_wrong() -> None:
    # crop b of the generated hotel is one row of identical rooms: a pose a room over fits its
    # walls as well as the truth. The true pose, fitted a fraction of a coarse cell off, was
    # counted hundreds of contradicting cells at the fine frame's fixed tolerance, so the
    # rival a room over won and was accepted 142 px off
    sweep = next(s for s in full_sweeps() if s.name == "crop-scale")
    src = next(s for s in synthetic_sources(0, buildings=1) if s.name == "hotel_0")
    case = build_case(src, sweep, sweep.values.index(4.5), 0, LidarConfig())
    est = estimate_pair(case.a, case.b, detector="akaze", scale="free", threads=1)
    if est.accepted:
        mean_err, max_err = transform_error(est.transform, case.truth, occupied_points(case.b))
        assert mean_err < 3.0 and max_err < 8.0, (mean_err, max_err, est.reason)
    assert not est.accepted, est.reason


def test_a_map_shrunk_onto_a_few_cells_of_the_other_is_not_verified() -> None:
    # a refinement that shrinks b 100 times lays it on 2 x 2 cells of a: seen from b's frame, a's
    # cells are 100 px blocks whose half-cell tolerance would cover anything
    a = GridMap(fine_rooms(), 0.05)
    shrunk = np.array([[0.01, 0.0, 52.0], [0.0, 0.01, 52.0]])
    v = verify_pair(a, a, shrunk)
    assert not v.ok and v.reason.startswith("overlap too small"), v


def walled_room(extra_wall: bool) -> np.ndarray:
    """A 60x80 room with 2 px walls, free inside; ``extra_wall``: a 2 m wall (40 x 2 px at
    0.05 m) across the middle of the room."""
    cells = np.zeros((60, 80), np.int8)
    cells[:2, :] = cells[-2:, :] = cells[:, :2] = cells[:, -2:] = 100
    if extra_wall:
        cells[29:31, 20:60] = 100
    return cells


@pytest.mark.parametrize("k", [1, 3, 5])
def test_a_contradicted_wall_weighs_its_length_at_any_scale_ratio(k: int) -> None:
    # b is the room with a 2 m wall a does not have, enlarged k times with its declared
    # resolution unchanged (the crop-scale sweep, "free" mode): the wall is 2 m at every k. Counted
    # in the finer frame's cells at b's declared resolution it read 2 k^2 m, so a rival one
    # coarse cell off contradicted "metres" of wall and was told apart from the true pose
    a = GridMap(walled_room(False), 0.05)
    b = GridMap(np.kron(walled_room(True), np.ones((k, k), np.int8)), 0.05)
    to_a = np.array([[1.0 / k, 0.0, (1.0 - k) / (2 * k)], [0.0, 1.0 / k, (1.0 - k) / (2 * k)]])
    v = verify_pair(a, b, to_a)
    assert v.contradictions > 0 and v.deep_contradictions > 0
    assert v.wall_m(v.contradictions) == pytest.approx(2.0, rel=0.15)
    assert v.wall_m(v.deep_contradictions) == pytest.approx(2.0, rel=0.15)
    assert v.cell_m == pytest.approx(0.05 / k)
