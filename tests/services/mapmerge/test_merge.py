"""Pair estimation, multi-map merging, fusion and the report, on generated warehouses."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import (
    DEFAULT_DETECTOR,
    DETECTORS,
    GridMap,
    MergeConfigError,
    MergeReport,
    estimate_pair,
    load_map,
    merge,
)
from fleetmesh.mapmerge.fuse import fuse
from fleetmesh.mapmerge.match import compose


def correct(synth: SimpleNamespace, est: np.ndarray, gt: np.ndarray, grid: GridMap) -> tuple[bool, float, float]:
    mean, worst = synth.transform_error(est, gt, grid)
    return mean <= 3.0 and worst <= 8.0, mean, worst


@pytest.fixture(scope="module")
def three(synth: SimpleNamespace, robots: tuple[np.ndarray, list[np.ndarray]]) -> list:
    _, parts = robots
    return [
        synth.view(parts[0], 0.0, name="left"),
        synth.view(parts[1], 37.0, name="middle"),
        synth.view(parts[2], 200.0, name="right"),
    ]


def merged_gt(synth: SimpleNamespace, views: list, result, k: int) -> np.ndarray:
    """Ground truth of transforms[k] given the estimated reference placement."""
    ref = result.report.reference
    t_ref = np.vstack([result.transforms[ref], [0, 0, 1]])
    return (t_ref @ np.linalg.inv(views[ref].gt) @ views[k].gt)[:2]


# ----------------------------------------------------------------------------- pairs


PAIR_CASES = [
    (seed, pair, angle, scale)
    for seed in (0, 1)
    for pair in ((0, 1), (1, 2))
    for angle, scale in ((0, 1.0), (90, 1.0), (37, 1.0), (200, 1.0), (15, 2.0))
]


def test_pairs_are_accurate_and_never_confidently_wrong(synth: SimpleNamespace) -> None:
    accepted, wrong, errors = 0, [], []
    cache: dict[int, list[np.ndarray]] = {}
    for seed, (i, j), angle, scale in PAIR_CASES:
        parts = cache.setdefault(seed, synth.three_robots(seed)[1])
        a, b = synth.view(parts[i]), synth.view(parts[j], angle, scale)
        est = estimate_pair(a.grid, b.grid, scale="free" if scale != 1.0 else "auto")
        assert est.keypoints[0] > 0 and est.matches >= est.inliers >= 0
        assert est.confidence == pytest.approx(est.inliers / (8 + 0.3 * est.matches))
        if est.accepted:
            accepted += 1
            assert est.transform is not None
            ok, mean, worst = correct(synth, est.transform, synth.pair_gt(a, b), b.grid)
            errors.append(mean)
            if not ok:
                wrong.append((seed, i, j, angle, scale, mean, worst))
            assert est.acceptance is not None and est.acceptance >= 0.95
    print(f"\npairs: {accepted}/{len(PAIR_CASES)} accepted, mean error {np.mean(errors):.2f} px, wrong {wrong}")
    assert not wrong
    assert accepted >= 0.75 * len(PAIR_CASES)


def test_estimate_pair_contract(synth: SimpleNamespace, three: list) -> None:
    a, b = three[0], three[1]
    est = estimate_pair(a.grid, b.grid, detector=DEFAULT_DETECTOR, scale="auto")
    assert est.accepted, est.reason
    assert est.transform is not None
    assert est.transform.shape == (2, 3)
    assert correct(synth, est.transform, synth.pair_gt(a, b), b.grid)[0]
    assert est.rigid and est.scale == pytest.approx(1.0)
    assert isinstance(est.keypoints, tuple) and est.seconds > 0
    assert est.acceptance is not None
    assert 0.95 <= est.acceptance <= 1.0


@pytest.mark.parametrize("detector", DETECTORS)
def test_every_detector_runs_and_is_never_wrong(synth: SimpleNamespace, three: list, detector: str) -> None:
    a, b = three[0], synth.view(three[1].grid.cells, 0.0)
    b.gt = three[1].gt @ b.gt
    est = estimate_pair(a.grid, b.grid, detector=detector)
    assert est.keypoints[0] > 0
    if est.accepted:
        assert est.transform is not None
        assert correct(synth, est.transform, synth.pair_gt(a, b), b.grid)[0]


def test_unknown_options_are_refused(three: list) -> None:
    with pytest.raises(MergeConfigError):
        estimate_pair(three[0].grid, three[1].grid, detector="surf")
    with pytest.raises(MergeConfigError):
        merge([three[0].grid], scale="sometimes")
    with pytest.raises(MergeConfigError):
        merge([three[0].grid], rule="average")
    with pytest.raises(MergeConfigError):
        merge([])


def test_fixed_scale_rejects_a_scaled_map_that_free_scale_accepts(synth: SimpleNamespace, robots) -> None:
    _, parts = robots
    a, b = synth.view(parts[0]), synth.view(parts[1], 20.0, 1.6)  # same declared resolution, image scaled
    fixed = estimate_pair(a.grid, b.grid, scale="fixed")
    assert not fixed.accepted
    free = estimate_pair(a.grid, b.grid, scale="free")
    assert free.accepted, free.reason
    assert free.scale == pytest.approx(1 / 1.6, rel=0.02)
    assert free.transform is not None
    assert correct(synth, free.transform, synth.pair_gt(a, b), b.grid)[0]


@pytest.mark.parametrize("factor", [3.0, 4.5])
def test_scale_search_finds_a_large_unknown_scale(synth: SimpleNamespace, robots, factor: float) -> None:
    # the structure image is not scale-invariant: beyond ~2x only the scale search matches
    _, parts = robots
    a, b = synth.view(parts[0]), synth.view(parts[1], 0.0, factor)  # same declared resolution, image scaled
    est = estimate_pair(a.grid, b.grid, scale="free")
    assert est.accepted, est.reason
    assert est.scale == pytest.approx(1 / factor, rel=0.02)
    assert est.transform is not None
    assert correct(synth, est.transform, synth.pair_gt(a, b), b.grid)[0]


def test_wall_thickness_grows_with_the_image_scale(synth: SimpleNamespace, robots) -> None:
    from fleetmesh.mapmerge.features import wall_thickness

    _, parts = robots
    one, three = synth.view(parts[0]).grid, synth.view(parts[0], 0.0, 3.0).grid
    assert wall_thickness(three) / wall_thickness(one) == pytest.approx(3.0, rel=0.35)


def test_resolutions_are_trusted_when_they_differ(synth: SimpleNamespace, robots) -> None:
    _, parts = robots
    a, b = synth.view(parts[0]), synth.view(parts[1], 30.0, 0.5)
    b.grid = GridMap(b.grid.cells, synth.RES * 2, name="coarse")  # declared: twice as coarse, as it is
    est = estimate_pair(a.grid, b.grid, scale="fixed")
    assert est.accepted, est.reason
    assert est.rigid and est.scale == pytest.approx(2.0)
    assert est.transform is not None
    assert correct(synth, est.transform, synth.pair_gt(a, b), b.grid)[0]


# ----------------------------------------------------------------------------- merging


def test_three_robots_merge_accurately(synth: SimpleNamespace, three: list) -> None:
    result = merge([v.grid for v in three])
    assert result.left_out == [] and result.report.left_out == []
    errs = []
    for k, v in enumerate(three):
        t_k = result.transforms[k]
        assert t_k is not None
        ok, mean, worst = correct(synth, t_k, merged_gt(synth, three, result, k), v.grid)
        errs.append((round(mean, 2), round(worst, 2)))
        assert ok, (k, mean, worst)
    print(f"\nthree-robot merge errors (mean, max px): {errs}; {result.report.seconds:.2f} s")
    assert sum(p.used for p in result.report.pairs) >= 2
    merged = result.merged
    assert merged is not None
    # the fused map holds every input's known cells: unknown never overwrote known
    for k, v in enumerate(three):
        ys, xs = np.nonzero(v.grid.known_mask())
        t_k = result.transforms[k]
        assert t_k is not None
        pts = np.column_stack([xs, ys]).astype(float) @ t_k[:, :2].T + t_k[:, 2]
        px = np.rint(pts).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < merged.width) & (px[:, 1] >= 0) & (px[:, 1] < merged.height)
        assert inside.mean() > 0.99
        assert (merged.cells[px[inside, 1], px[inside, 0]] >= 0).mean() > 0.99
    assert merged.known_cells() > max(v.grid.known_cells() for v in three)


def test_merge_is_independent_of_input_order(three: list) -> None:
    grids = [v.grid for v in three]
    base = merge(grids)
    assert base.merged is not None
    for perm in ([2, 0, 1], [1, 2, 0]):
        other = merge([grids[p] for p in perm])
        assert other.merged is not None
        assert np.array_equal(other.merged.cells, base.merged.cells)
        assert other.merged.origin == pytest.approx(base.merged.origin)
        for new_index, old_index in enumerate(perm):
            t_new, t_old = other.transforms[new_index], base.transforms[old_index]
            assert t_new is not None and t_old is not None
            assert np.allclose(t_new, t_old, atol=1e-9)


def test_world_frame_of_the_report(three: list) -> None:
    grids = [
        GridMap(v.grid.cells, v.grid.resolution, (1.0 + k, -2.0, 0.1 * k), name=v.grid.name)
        for k, v in enumerate(three)
    ]
    result = merge(grids)
    report = result.report
    doc = json.loads(json.dumps(report.model_dump(mode="json")))
    assert MergeReport.model_validate(doc) == report
    ref = report.reference
    assert ref is not None
    place = report.maps[ref]
    assert place.world_transform is not None
    assert place.reference and place.world_transform.scale == pytest.approx(1.0)
    assert (place.world_transform.x, place.world_transform.y, place.world_transform.yaw) == pytest.approx(
        (0, 0, 0), abs=1e-9
    )
    # a reference pixel keeps its world position in the merged map
    p = np.array([[10.0, 20.0]])
    t_ref = result.transforms[ref]
    assert t_ref is not None
    merged = result.merged
    assert merged is not None
    q = p @ t_ref[:, :2].T + t_ref[:, 2]
    assert merged.pixel_to_world(q) == pytest.approx(grids[ref].pixel_to_world(p))
    # every input's world transform carries its own world coordinates where the merged map has them
    for k, g in enumerate(grids):
        w = report.maps[k].world_transform
        assert w is not None
        c, s = math.cos(w.yaw) * w.scale, math.sin(w.yaw) * w.scale
        world_in = g.pixel_to_world(p)
        world_out = world_in @ np.array([[c, -s], [s, c]]).T + [w.x, w.y]
        t_k = result.transforms[k]
        assert t_k is not None
        q = p @ t_k[:, :2].T + t_k[:, 2]
        assert world_out == pytest.approx(merged.pixel_to_world(q))
    assert report.merged is not None
    assert report.merged.width == merged.width
    assert [m.index for m in report.maps] == [0, 1, 2]


def test_a_map_that_matches_nothing_is_left_out_with_a_reason(synth: SimpleNamespace, three: list) -> None:
    other_world = synth.world(seed=99, shelves=False)
    stranger = synth.explore(other_world, synth.free_viewpoints(other_world, (10, 10, 300, 400), 8, 5))
    stranger_view = synth.view(stranger, 45.0, name="stranger")
    result = merge([three[0].grid, stranger_view.grid, three[1].grid])
    assert result.left_out == [1]
    assert result.transforms[1] is None and result.transforms[0] is not None and result.transforms[2] is not None
    (left,) = result.report.left_out
    assert left.index == 1 and left.name == "stranger"
    assert "matched no other map" in left.reason
    assert not result.report.maps[1].merged


def test_disconnected_groups_merge_the_largest_and_report_the_rest(synth: SimpleNamespace, three: list) -> None:
    other_world = synth.world(seed=42)
    h, w = other_world.shape
    p1 = synth.explore(other_world, synth.free_viewpoints(other_world, (10, 10, w // 2, h - 10), 12, 1))
    p2 = synth.explore(other_world, synth.free_viewpoints(other_world, (w // 3, 10, w - 10, h - 10), 12, 2))
    grids = [
        three[0].grid,
        three[1].grid,
        three[2].grid,
        synth.view(p1, name="o1").grid,
        synth.view(p2, 90, name="o2").grid,
    ]
    result = merge(grids)
    assert result.left_out == [3, 4]
    reasons = {lo.index: lo.reason for lo in result.report.left_out}
    assert all(("does not connect" in r) or ("matched no other map" in r) for r in reasons.values())


def test_repetitive_warehouse_is_not_merged_confidently_wrong(synth: SimpleNamespace) -> None:
    # identical shelf rows at a fixed pitch: many alignments look alike
    canvas = np.zeros((400, 900), np.int8)
    cv2.rectangle(canvas, (0, 0), (899, 399), 1, 3)
    for y in range(40, 360, 50):
        for x in range(40, 860, 100):
            cv2.rectangle(canvas, (x, y), (x + 70, y + 10), 1, -1)
    canvas[canvas == 1] = 1
    wrong = 0
    for k, (x0, x1) in enumerate([((30, 460), (330, 870)), ((30, 400), (520, 870))]):
        pa = synth.explore(canvas, synth.free_viewpoints(canvas, (x0[0], 20, x0[1], 380), 14, 10 + k))
        pb = synth.explore(canvas, synth.free_viewpoints(canvas, (x1[0], 20, x1[1], 380), 14, 20 + k))
        a, b = synth.view(pa), synth.view(pb, 90.0)
        est = estimate_pair(a.grid, b.grid)
        if est.accepted:
            assert est.transform is not None
            if not correct(synth, est.transform, synth.pair_gt(a, b), b.grid)[0]:
                wrong += 1
    assert wrong == 0


def test_single_map_merges_to_itself(three: list) -> None:
    g = GridMap(three[0].grid.cells, 0.05, (3.0, 4.0, 0.5), name="only")
    result = merge([g])
    assert result.left_out == []
    t0 = result.transforms[0]
    assert t0 is not None
    x0, y0 = -t0[0, 2], -t0[1, 2]
    ys, xs = np.nonzero(g.known_mask())
    assert (x0, y0) == (xs.min(), ys.min())
    crop = g.cells[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    merged = result.merged
    assert merged is not None
    assert np.array_equal(merged.cells, crop)
    p = np.array([[xs.min() + 5.0, ys.min() + 7.0]])
    assert merged.pixel_to_world(p - [x0, y0]) == pytest.approx(g.pixel_to_world(p))


# ----------------------------------------------------------------------------- fusion


def test_fusion_rules() -> None:
    a = np.array([[0, 100, -1, 0, 40]], np.int8)
    b = np.array([[100, 0, 0, -1, -1]], np.int8)
    c = np.array([[0, 0, -1, -1, -1]], np.int8)
    ident = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    grids = [GridMap(x, 1.0) for x in (a, b, c)]
    # max: occupied wins; unknown never overwrites known; probabilities survive
    assert fuse(grids[:2], [ident, ident], (5, 1), "max").tolist() == [[100, 100, 0, 0, 40]]
    # vote: two free beat one occupied, ties go to occupied
    assert fuse(grids, [ident] * 3, (5, 1), "vote").tolist() == [[0, 0, 0, 0, 40]]
    assert fuse(grids[:2], [ident, ident], (5, 1), "vote").tolist() == [[100, 100, 0, 0, 40]]
    # outside a warped map is unknown, never occupied (no black borders)
    shifted = fuse(
        [GridMap(np.zeros((4, 4), np.int8), 1.0)], [compose(ident, np.array([[1.0, 0, 2], [0, 1.0, 0]]))], (8, 4)
    )
    assert (shifted[:, :2] == -1).all() and (shifted[:, 2:6] == 0).all() and (shifted[:, 6:] == -1).all()


def test_fusion_keeps_thin_walls_of_a_finer_map() -> None:
    fine = np.zeros((40, 40), np.int8)
    fine[:, 17] = 100
    m = np.array([[0.25, 0.0, 0.0], [0.0, 0.25, 0.0]])
    out = fuse([GridMap(fine, 0.01)], [m], (10, 10))
    assert (out == 100).any(axis=1).all()


# ----------------------------------------------------------------------------- real maps


@pytest.mark.parametrize(
    ("folder", "name", "angle"),
    [("willow_garage", "willow-2010-02-18-0.10", 25.0), ("nav2_warehouse", "warehouse", 120.0)],
)
def test_real_map_pieces_merge(synth: SimpleNamespace, real_maps: Path, folder: str, name: str, angle: float) -> None:
    grid = load_map(real_maps / folder / f"{name}.yaml")
    w = grid.width
    a = synth.View(GridMap(grid.cells[:, : int(w * 0.62)].copy(), grid.resolution, name="left"), np.eye(3))
    shift = np.array([[1, 0, int(w * 0.38)], [0, 1, 0], [0, 0, 1]], float)
    b0 = synth.view(grid.cells[:, int(w * 0.38) :].copy(), angle, margin=0)
    b = synth.View(GridMap(b0.grid.cells, grid.resolution, name="right"), shift @ b0.gt)
    est = estimate_pair(a.grid, b.grid)
    assert est.accepted, est.reason
    assert est.transform is not None
    ok, mean, worst = correct(synth, est.transform, synth.pair_gt(a, b), b.grid)
    print(f"\n{folder} halves at {angle} deg: mean {mean:.2f} px, max {worst:.2f} px")
    assert ok


# ----------------------------------------------------------------------------- fallback attempts


def test_dense_detection_finds_more_keypoints(
    synth: SimpleNamespace, robots: tuple[np.ndarray, list[np.ndarray]]
) -> None:
    from fleetmesh.mapmerge.features import detect_features

    grid = synth.view(robots[1][0], 0.0).grid
    normal = detect_features(grid, "akaze")
    dense = detect_features(grid, "akaze", dense=True)
    assert len(dense) > len(normal) > 0


@pytest.mark.parametrize("mode", ["fixed", "free"])
def test_dense_fallback_rescues_a_pair_with_too_few_normal_features(
    synth: SimpleNamespace, three: list, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    # normal detection all but blind: only the dense fallback attempt (verified as strictly) can merge
    from fleetmesh.mapmerge import features

    real = features._make_detector

    def blind(name: str, max_keypoints: int, dense: bool = False) -> cv2.Feature2D:
        return real(name, max_keypoints, dense) if dense else cv2.AKAZE_create(threshold=0.5)  # type: ignore[attr-defined]  # opencv's stubs miss the detector factories

    monkeypatch.setattr(features, "_make_detector", blind)
    a, b = three[0], three[1]
    est = estimate_pair(a.grid, b.grid, scale=mode)
    assert est.accepted, est.reason
    assert est.transform is not None
    ok, mean, worst = correct(synth, est.transform, synth.pair_gt(a, b), b.grid)
    assert ok, (mean, worst)


def test_tiny_maps_get_no_upsampled_or_dense_fallbacks() -> None:
    import importlib

    mm = importlib.import_module("fleetmesh.mapmerge.merge")
    small = GridMap(np.zeros((60, 60), np.int8), 0.05)  # 3600 known cells
    big = GridMap(np.zeros((300, 300), np.int8), 0.05)
    for maps, zoomed in (([small, small], False), ([big, big], True)):
        ctx = mm._Context(maps, "akaze", 100, 1)
        cands = mm._ladder_scales(ctx, 0, 1, 1.0, [1.0, 2.2], [(1.0, 1.0)])
        assert any(si > 1.0 for si, _ in cands) == zoomed
