"""The merger's KAZE fallback (``"free"`` mode only): detected on fewer octaves for speed, it
still wins the pairs that only it wins; where the scale is known it does not run."""

from __future__ import annotations

import importlib
from pathlib import Path

import cv2
import pytest

from fleetmesh.mapmerge import estimate_pair, features
from fleetmesh.mapmerge import evaluate as ev
from fleetmesh.mapmerge import generate as g

from .conftest import Attempt

mm = importlib.import_module("fleetmesh.mapmerge.merge")  # the module, not the merge() the package exports

REAL_MAPS = Path(__file__).resolve().parents[3] / ".." / "shared" / "datasets" / "maps"


def _crop_scale_case() -> ev.PairCase:
    # a crop pair of a generated hotel (seed 1) at 1x, its scale estimated ("free"): the wall
    # search finds poses at two scales, the dense AKAZE attempts too few inliers, KAZE merges it
    src = next(s for s in ev.synthetic_sources(0, 1, 1) if s.building == "hotel")
    sweep = next(s for s in ev.full_sweeps() if s.name == "crop-scale")
    return ev.build_case(src, sweep, sweep.values.index(1.0), 1, g.LidarConfig())


def test_the_kaze_fallback_detects_fewer_octaves() -> None:
    det = features._make_detector("kaze", features.MAX_KEYPOINTS)
    assert det.getNOctaves() == features.KAZE_OCTAVES < cv2.KAZE_create().getNOctaves()  # type: ignore[attr-defined]


def test_the_cheaper_kaze_keeps_most_keypoints_of_a_structure_image() -> None:
    grid = g.building("office", 0)
    img = features.structure_image(grid, 0.5)
    full = cv2.KAZE_create(threshold=features.DENSE_THRESHOLD).detect(img, None)  # type: ignore[attr-defined]
    cheap = features._make_detector("kaze", features.MAX_KEYPOINTS, dense=True).detect(img, None)
    assert len(cheap) >= 0.8 * len(full) > 0
    # the octaves kept are the fine ones: their keypoints are found at the same places
    fine = {(round(k.pt[0]), round(k.pt[1])) for k in full if k.octave < features.KAZE_OCTAVES}
    got = {(round(k.pt[0]), round(k.pt[1])) for k in cheap}
    assert len(fine & got) >= 0.9 * len(fine)


def test_a_pair_only_the_kaze_fallback_wins_is_still_merged(monkeypatch: pytest.MonkeyPatch) -> None:
    case = _crop_scale_case()
    est = estimate_pair(case.a, case.b, detector="akaze", scale="free", threads=1)
    assert est.accepted, est.reason
    assert ev.is_correct(*ev.transform_error(est.transform, case.truth, ev.eval_points(case.b)))
    # without the second detector the AKAZE attempts alone do not merge it: KAZE is what won it
    monkeypatch.setattr(mm, "SECOND_DETECTOR", "akaze")
    without = estimate_pair(case.a, case.b, detector="akaze", scale="free", threads=1)
    assert not without.accepted, without.reason


def test_no_kaze_attempt_where_the_scale_is_known(attempts: list[Attempt]) -> None:
    # an explored pair of UCSD Atkinson 1F on a narrow shared strip ("auto"): every AKAZE attempt
    # fails; KAZE, which once merged it, is not tried (it cost ~0.2 s on most failing pairs)
    src = ev.real_sources(REAL_MAPS, ["ucsd_atkinson_1f"])[0]
    sweep = next(s for s in ev.full_sweeps() if s.name == "explored-low")
    case = ev.build_case(src, sweep, 0, 0, g.LidarConfig())
    est = estimate_pair(case.a, case.b, detector="akaze", threads=1)
    assert not est.accepted, est.reason
    detectors = [a.options.get("detector") for a in attempts]
    assert len(detectors) >= 2 and not any(detectors), detectors


def test_a_crop_scale_pair_the_kaze_attempt_reaches_is_still_merged() -> None:
    # the evaluation's crop-scale pair of nav2_warehouse at 1.5x: its KAZE attempt on two octaves
    # (not three) ends it as ambiguous, a merge lost; on three it is merged correctly
    src = ev.real_sources(REAL_MAPS, ["nav2_warehouse"])[0]
    sweep = next(s for s in ev.full_sweeps() if s.name == "crop-scale")
    case = ev.build_case(src, sweep, sweep.values.index(1.5), 0, g.LidarConfig())
    est = estimate_pair(case.a, case.b, detector="akaze", scale=sweep.scale_mode, threads=1)
    assert est.accepted, est.reason
    assert ev.is_correct(*ev.transform_error(est.transform, case.truth, ev.eval_points(case.b)))
