"""Free-scale pairs the features cannot align (scales.py): the walls are searched at candidate
scales around the wall-thickness ratio; a pose that verifies at two scales refuses the pair."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np

from fleetmesh.mapmerge import GridMap, estimate_pair
from fleetmesh.mapmerge.evaluate import build_case, full_sweeps, synthetic_sources, transform_error
from fleetmesh.mapmerge.features import wall_thickness
from fleetmesh.mapmerge.generate import LidarConfig
from fleetmesh.mapmerge.match import apply, similarity_params
from fleetmesh.mapmerge.pair import estimate_from_features
from fleetmesh.mapmerge.refine import occupied_points
from fleetmesh.mapmerge.scales import SPREAD, scale_candidates, two_scales
from fleetmesh.mapmerge.verify import verify_pair


def enlarged(cells: np.ndarray, k: float) -> np.ndarray:
    h, w = cells.shape
    out = cv2.resize(cells.view(np.uint8), (round(w * k), round(h * k)), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(out.view(np.int8))


def test_the_candidates_bracket_the_scale_of_an_enlarged_map(synth: SimpleNamespace) -> None:
    a = GridMap(synth.sparse_room(), 0.05)
    for k in (2.0, 4.0, 5.0):
        b = GridMap(enlarged(synth.sparse_room(), k), 0.05)
        cands = scale_candidates(wall_thickness(a), wall_thickness(b))
        assert abs(np.log(cands[0] * k)) < np.log(SPREAD), (k, cands)  # the prior first
        assert min(abs(np.log(c * k)) for c in cands) < np.log(1.06), (k, cands)


def test_the_thickness_of_speckle_grows_with_the_scale() -> None:
    # a coarse grey-level lidar map (willow_garage at 0.1 m/px) shows its structure as lone
    # occupied cells and short runs; enlarged k times they become k x k blocks, and the
    # thickness prior must grow k times too (it did not: lone cells had no perimeter)
    rng = np.random.default_rng(4)
    cells = np.zeros((200, 200), np.int8)
    ys, xs = rng.integers(5, 195, 300), rng.integers(5, 195, 300)
    cells[ys, xs] = 100
    cells[100, 20:180] = 100  # and one thin wall
    a = GridMap(cells, 0.1)
    for k in (2.0, 3.0, 5.0):
        ratio = wall_thickness(GridMap(enlarged(cells, k), 0.1)) / wall_thickness(a)
        assert abs(np.log(ratio / k)) < np.log(1.25), (k, ratio)


def test_a_room_enlarged_4x_without_features_is_merged_by_the_search_at_a_candidate_scale(
    synth: SimpleNamespace,
) -> None:
    a = GridMap(synth.sparse_room(), 0.05)
    b = GridMap(enlarged(synth.sparse_room(), 4.0), 0.05)
    truth = np.array([[0.25, 0.0, -0.375], [0.0, 0.25, -0.375]])  # b px centres -> a px centres
    cands = scale_candidates(wall_thickness(a), wall_thickness(b))
    est = estimate_from_features(a, b, synth.no_features(), synth.no_features(), scale="free", search_scales=cands)
    assert est.accepted, est.reason
    assert "candidate scale" in est.reason
    assert est.transform is not None
    pts = occupied_points(b)
    assert float(np.linalg.norm(apply(est.transform, pts) - apply(truth, pts), axis=1).mean()) < 1.5
    assert abs(similarity_params(est.transform)[3] - 0.25) < 0.01


def test_a_crop_and_its_4x_enlarged_copy_merge_in_free_mode() -> None:
    # the evaluation's crop-scale case at 4x on a generated warehouse: its features do not match
    # at any one detection scale (refused before), its walls fit at the candidate scales
    sweep = next(s for s in full_sweeps() if s.name == "crop-scale")
    src = synthetic_sources(1)[0]
    case = build_case(src, sweep, sweep.values.index(4.0), 0, LidarConfig())
    est = estimate_pair(case.a, case.b, detector="akaze", scale="free", threads=1)
    assert est.accepted, est.reason
    mean_err, max_err = transform_error(est.transform, case.truth, occupied_points(case.b))
    assert mean_err < 3.0 and max_err < 8.0, (mean_err, max_err)


#: The spacing ratio of the nested corners below: a scale by it maps each corner on the next.
NEST = 1.4


def nested_corners(side: int, first: int) -> np.ndarray:
    """Corners nested at offsets 8 * NEST**k px from the top left (k from ``first`` on),
    their arms running to the edge and as thick as they are far (a third of a step), unknown
    inside corner ``first``: self-similar, so the walls fit a copy scaled by ``NEST`` about
    the top left as well as the copy itself."""
    y, x = np.mgrid[0:side, 0:side] + 0.5
    k = np.log(np.minimum(x, y) / 8.0) / np.log(NEST)
    cells = np.where(k - np.floor(k) < 0.3, 100, 0).astype(np.int8)
    cells[k < first - 0.15] = -1
    return cells


def test_a_pair_whose_walls_fit_at_two_scales_is_refused(synth: SimpleNamespace) -> None:
    a = GridMap(nested_corners(240, 0), 0.05)
    b = GridMap(nested_corners(110, 1), 0.05)
    for s in (1.0, NEST):  # b fits a at both scales (about the top left corner of the pixels)
        v = verify_pair(a, b, np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5]]))
        assert v.ok and (v.acceptance or 0.0) > 0.99, v
    est = estimate_from_features(
        a, b, synth.no_features(), synth.no_features(), scale="free", search_scales=(1.0, NEST)
    )
    assert not est.accepted
    assert est.reason.startswith("ambiguous") and "two scales" in est.reason, est.reason


def test_two_scales_needs_a_real_difference() -> None:
    assert two_scales([], 0.1) is None
    assert two_scales([0.25, 0.26], 0.1) is None
    assert two_scales([0.25, 0.31, 0.26], 0.1) == (0.25, 0.31)
