"""The evaluation's case generator: synthetic warehouses, partial maps and their ground truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import generate as g
from fleetmesh.mapmerge.grid import GridMap, load_map

REAL_MAPS = Path(__file__).resolve().parents[3] / ".." / "shared" / "datasets" / "maps"


def warp_into_a(case: g.PairCase) -> np.ndarray:
    """b's cells carried into a's canvas by the ground-truth transform."""
    h, w = case.a.cells.shape
    out = cv2.warpAffine(
        case.b.cells.view(np.uint8),
        case.truth,
        (w, h),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    )
    return out.view(np.int8)


def agreement(case: g.PairCase) -> tuple[int, float]:
    """(cells known in both, share of them with equal values) after warping b into a."""
    warped = warp_into_a(case)
    both = (warped != -1) & (case.a.cells != -1)
    return int(both.sum()), float(np.mean(warped[both] == case.a.cells[both]))


@pytest.fixture(scope="module")
def full() -> GridMap:
    return g.warehouse(3, (24.0, 30.0))


def test_warehouse_is_deterministic_and_trinary(full: GridMap) -> None:
    again = g.warehouse(3, (24.0, 30.0))
    other = g.warehouse(4, (24.0, 30.0))
    assert np.array_equal(full.cells, again.cells)
    assert not np.array_equal(full.cells, other.cells)
    assert full.cells.shape == (480, 600)
    assert set(np.unique(full.cells).tolist()) == {-1, 0, 100}
    # a building: mostly free inside, walls and shelves occupied, unknown outside
    assert 0.5 < np.mean(full.cells == 0) < 0.95
    assert np.mean(full.cells == 100) > 0.03
    assert full.cells[0, 0] == -1


def test_quarter_turn_shortcut_matches_warp_affine() -> None:
    cells = g.warehouse(1, (10.0, 14.0)).cells
    for k in (1, 2, 3):
        warped, m = g.rotate_scale(cells, 90.0 * k)
        ref = cv2.warpAffine(
            cells.view(np.uint8), m, warped.shape[::-1], flags=cv2.INTER_NEAREST, borderValue=255
        ).view(np.int8)
        assert np.array_equal(warped, ref)


def test_rotate_scale_keeps_every_cell_on_the_canvas() -> None:
    cells = np.zeros((60, 100), np.int8)
    for angle in (0.0, 30.0, 135.0, 250.0):
        for scale in (1.0, 2.5):
            warped, m = g.rotate_scale(cells, angle, scale)
            # the four corner cells land inside the new canvas
            corners = np.array([[0, 0], [99, 0], [0, 59], [99, 59]], float)
            moved = g.apply(m, corners)
            h, w = warped.shape
            assert np.all(moved >= -0.5) and np.all(moved[:, 0] <= w - 0.5)
            assert np.all(moved[:, 1] <= h - 0.5)
            # no known cell is lost: area grows by scale^2 (nearest resampling, +-5%)
            known = np.count_nonzero(warped != -1)
            assert known == pytest.approx(cells.size * scale**2, rel=0.05)


@pytest.mark.parametrize("kind", ["crop", "explored"])
def test_truth_reproduces_a_in_the_overlap(full: GridMap, kind: g.Kind) -> None:
    base = g.base_pair(full, kind, seed=5, max_side=400, min_overlap=0.3)
    assert base.overlap >= 0.3
    exact = g.make_pair(base, 0.0, 1.0)
    n, agree = agreement(exact)
    assert n > 1000 and agree == 1.0
    quarter = g.make_pair(base, 270.0, 1.0)
    n, agree = agreement(quarter)
    assert n > 1000 and agree == 1.0
    rotated = g.make_pair(base, 37.0, 1.5)
    n, agree = agreement(rotated)
    assert n > 1000 and agree > 0.97
    # and the ground truth itself is a rotation by -37 deg and a scale of 1/1.5
    lin = rotated.truth[:, :2] * 1.5
    assert np.allclose(lin @ lin.T, np.eye(2), atol=1e-9)
    assert np.degrees(np.arctan2(lin[1, 0], lin[0, 0])) == pytest.approx(37.0)


def test_declared_resolution(full: GridMap) -> None:
    base = g.base_pair(full, "crop", seed=1, max_side=300)
    assert g.make_pair(base, 0.0, 2.0).b.resolution == full.resolution
    assert g.make_pair(base, 0.0, 2.0, declare_true_resolution=True).b.resolution == pytest.approx(full.resolution / 2)


def test_rays_stop_at_walls() -> None:
    cells = np.zeros((50, 60), np.int8)
    cells[:, 30] = 100
    seen = g.cast_rays(cells, np.array([[10.0, 25.0]]), max_range_cells=200, n_rays=720)
    assert np.all(seen[:, 31:] == -1)  # behind the wall: never seen
    assert seen[25, 30] == 100  # the wall facing the robot
    assert np.all(seen[20:31, 5:29] == 0)  # open space in view
    # a limited range leaves the far cells unknown
    short = g.cast_rays(cells, np.array([[10.0, 25.0]]), max_range_cells=8)
    assert short[25, 25] == -1 and short[25, 12] == 0


def test_explored_map_knows_only_what_rays_reached(full: GridMap) -> None:
    lidar = g.LidarConfig(max_range_m=5.0)
    part = g.explore(full, seed=2, region=(0, 0, 480, 300), lidar=lidar)
    r0, c0 = part.offset
    cells = part.grid.cells
    h, w = cells.shape
    window = full.cells[r0 : r0 + h, c0 : c0 + w]
    known = cells != -1
    assert known.sum() > 2000
    # every known cell is what the full map holds there
    assert np.array_equal(cells[known], window[known])
    # ... and within lidar range of a pose of the route
    ys, xs = np.nonzero(known)
    pts = np.stack([xs + c0, ys + r0], axis=1).astype(float)
    poses = part.poses
    assert len(poses) > 5
    d = np.full(len(pts), np.inf)
    for p in poses:
        d = np.minimum(d, np.hypot(*(pts - p).T))
    assert d.max() <= lidar.max_range_m / full.resolution + 1.0
    # robots drive in free space
    px = np.rint(poses).astype(int)
    assert np.all(full.cells[px[:, 1], px[:, 0]] == 0)
    # the frontier is ragged: free cells of the full map in the explored bbox stay unknown
    assert np.mean(~known & (window == 0)) > 0.02


def test_overlap_measure() -> None:
    world = GridMap(cells=np.zeros((100, 100), np.int8), resolution=0.05)
    a = g.crop(world, (0, 0, 100, 60))
    b = g.crop(world, (0, 40, 100, 100))
    ov, iou = g.overlap(a, b, (100, 100))
    assert ov == pytest.approx(2000 / 6000)
    assert iou == pytest.approx(2000 / 10000)
    c = g.crop(world, (0, 70, 100, 100))
    assert g.overlap(a, c, (100, 100)) == (0.0, 0.0)


def test_base_pair_is_deterministic(full: GridMap) -> None:
    one = g.base_pair(full, "explored", seed=9, max_side=350)
    two = g.base_pair(full, "explored", seed=9, max_side=350)
    assert np.array_equal(one.a.grid.cells, two.a.grid.cells)
    assert np.array_equal(one.b.grid.cells, two.b.grid.cells)
    assert one.overlap == two.overlap
    assert max(one.a.grid.cells.shape) <= 350 and max(one.b.grid.cells.shape) <= 350


def test_multi_partials_truth() -> None:
    world = g.warehouse(2, (20.0, 20.0))
    parts = g.multi_partials(world, 4, 250, seed=1, kind="crop")
    assert len(parts) == 4
    for grid, truth in parts:
        assert grid.cells.shape == (250, 250)
        h, w = world.cells.shape
        back = cv2.warpAffine(grid.cells.view(np.uint8), truth, (w, h), flags=cv2.INTER_NEAREST, borderValue=255).view(
            np.int8
        )
        k = back != -1
        assert k.sum() > 10000 and np.array_equal(back[k], world.cells[k])


@pytest.mark.skipif(not REAL_MAPS.is_dir(), reason="real maps not available")
def test_real_map_explored_pair_truth() -> None:
    full = load_map(REAL_MAPS / "nav2_depot" / "depot.yaml")
    base = g.base_pair(full, "explored", seed=0, max_side=400, min_overlap=0.3)
    n, agree = agreement(g.make_pair(base, 90.0))
    assert n > 1000 and agree == 1.0


@pytest.mark.parametrize("kind", g.BUILDING_KINDS)
def test_buildings_have_rows_of_equal_rooms(kind: str) -> None:
    grid = g.building(kind, seed=3)
    again = g.building(kind, seed=3)
    assert np.array_equal(grid.cells, again.cells)  # deterministic in the seed
    occ = grid.occupied_mask()
    assert 0.01 < occ.mean() < 0.2 and (grid.cells == 0).mean() > 0.6
    # repetition: the wall layout correlates strongly with itself shifted along the floor
    cols = occ.mean(axis=0)
    walls = np.flatnonzero(cols > 0.3)
    gaps = np.diff(walls[np.diff(walls, prepend=-10) > 1])
    same = max(int(np.count_nonzero(np.abs(gaps - w) <= 2)) for w in gaps)
    assert same >= 5  # at least five rooms of one width in a row


def open_plan_floor() -> GridMap:
    """A 30 x 30 m open-plan floor at 0.025 m/px: walls round it and a block of small rooms in
    one corner, the rest open floor (as pal_office_7th_floor is)."""
    n = 1200
    occ = np.zeros((n, n), np.uint8)
    cv2.rectangle(occ, (0, 0), (n - 1, n - 1), 1, 4)
    for x in range(40, 400, 80):
        cv2.line(occ, (x, 0), (x, 300), 1, 4)
    cv2.line(occ, (0, 300), (400, 300), 1, 4)
    return GridMap(cells=np.where(occ > 0, 100, 0).astype(np.int8), resolution=0.025)


def test_crops_of_an_open_plan_floor_hold_walls() -> None:
    # most 320 px windows of this floor are open floor; a crop of them is no robot's map (it
    # would be refused as "no walls"): the crop generator keeps to windows and crops with walls
    full = open_plan_floor()
    for seed in range(6):
        base = g.base_pair(full, "crop", seed=seed, max_side=320, min_overlap=0.3)
        for part in (base.a, base.b):
            assert int(np.count_nonzero(part.grid.cells == 100)) >= 200, seed


@pytest.mark.skipif(not REAL_MAPS.is_dir(), reason="real maps not available")
def test_real_open_plan_office_crops_hold_walls() -> None:
    # pal_office_7th_floor's crop-scale pair was an 5 x 7 m window of carpet (4 occupied cells)
    from fleetmesh.mapmerge import evaluate as ev

    src = ev.real_sources(REAL_MAPS, ["pal_office_7th_floor"])[0]
    sweep = next(s for s in ev.full_sweeps() if s.name == "crop-scale")
    case = ev.build_case(src, sweep, 0, 0, g.LidarConfig())
    for grid in (case.a, case.b):
        assert int(np.count_nonzero(grid.cells == 100)) >= 500


@pytest.mark.parametrize("kind", g.BUILDING_KINDS)
def test_generated_floors_are_not_point_symmetric_but_the_regular_one_is(kind: str) -> None:
    for seed in range(3):
        real = g.building(kind, seed)
        assert not np.array_equal(real.cells, real.cells[::-1, ::-1]), seed
        textbook = g.building(kind, seed, regular=True)
        assert np.array_equal(textbook.cells, textbook.cells[::-1, ::-1]), seed


def test_an_exactly_point_symmetric_hotel_is_refused() -> None:
    # the middle of the textbook floor, and the middle again (shifted) turned half a turn: the
    # true alignment and the unturned one fit every wall alike; no merger can tell them apart
    from fleetmesh.mapmerge import estimate_pair

    cells = g.building("hotel", 0, regular=True).cells
    q = cells.shape[1] // 4
    a = GridMap(cells[:, q : 3 * q].copy(), 0.05)
    b = GridMap(np.ascontiguousarray(cells[::-1, ::-1][:, q - 40 : 3 * q - 40]), 0.05)
    est = estimate_pair(a, b, detector="akaze", threads=1)
    assert not est.accepted and est.reason.startswith("ambiguous"), est.reason


def test_a_generated_hotel_crop_pair_is_merged() -> None:
    # the evaluation's crop-rotation pair of a generated hotel: its rooms are a row of equals
    # but the floor is not point-symmetric (a wider room, off-centre cores), so the half-turned
    # twin contradicts walls and the merge is found (the old, symmetric hotel was refused)
    from fleetmesh.mapmerge import estimate_pair
    from fleetmesh.mapmerge import evaluate as ev

    src = next(s for s in ev.synthetic_sources(0, 0, 1) if s.building == "hotel")
    sweep = next(s for s in ev.full_sweeps() if s.name == "crop-rotation")
    case = ev.build_case(src, sweep, sweep.values.index(90.0), 0, g.LidarConfig())
    est = estimate_pair(case.a, case.b, detector="akaze", threads=1)
    assert est.accepted, est.reason
    assert ev.is_correct(*ev.transform_error(est.transform, case.truth, ev.eval_points(case.b)))
