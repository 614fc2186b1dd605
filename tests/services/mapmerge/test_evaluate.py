"""The evaluation: success criterion, baselines and a tiny end-to-end run."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import baselines, evaluate, generate

REAL_MAPS = Path(__file__).resolve().parents[3] / ".." / "shared" / "datasets" / "maps"


@pytest.fixture(scope="module")
def case() -> generate.PairCase:
    full = generate.warehouse(1)
    base = generate.base_pair(full, "crop", seed=2)
    return generate.make_pair(base, 0.0, 1.0, sweep="test")


def shifted(t: np.ndarray, dx: float, dy: float = 0.0) -> np.ndarray:
    out = np.asarray(t, float).copy()
    out[:, 2] += (dx, dy)
    return out


def test_success_criterion_on_hand_made_transforms(case: generate.PairCase) -> None:
    pts = evaluate.eval_points(case.b)
    exact = evaluate.transform_error(case.truth, case.truth, pts)
    assert exact == (0.0, 0.0)
    off2 = evaluate.transform_error(shifted(case.truth, 2.0), case.truth, pts)
    assert off2 == pytest.approx((2.0, 2.0))
    assert evaluate.is_correct(*off2)
    off10 = evaluate.transform_error(shifted(case.truth, 6.0, 8.0), case.truth, pts)
    assert off10 == pytest.approx((10.0, 10.0))
    assert not evaluate.is_correct(*off10)
    assert evaluate.transform_error(None, case.truth, pts) == (np.inf, np.inf)
    assert not evaluate.is_correct(*evaluate.transform_error(None, case.truth, pts))


def test_small_rotation_fails_on_the_far_cells(case: generate.PairCase) -> None:
    # 2 degrees about a's origin: tiny near the corner, over 8 px across a 400+ px map
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0, 0, 1]]) @ generate.to3(case.truth)
    mean_err, max_err = evaluate.transform_error(rot[:2], case.truth, evaluate.eval_points(case.b))
    assert max_err > evaluate.MAX_TOL
    assert not evaluate.is_correct(mean_err, max_err)


def test_homography_is_scored_like_its_affine(case: generate.PairCase) -> None:
    pts = evaluate.eval_points(case.b)
    h = generate.to3(shifted(case.truth, 1.0)) * 3.0  # the same projective map, scaled
    assert evaluate.transform_error(h, case.truth, pts) == pytest.approx((1.0, 1.0))


def test_eval_points_cover_known_cells_and_hull(case: generate.PairCase) -> None:
    pts = evaluate.eval_points(case.b, max_points=500)
    xs, ys = pts[:, 0].astype(int), pts[:, 1].astype(int)
    assert np.all(case.b.cells[ys, xs] != -1)
    known_y, known_x = np.nonzero(case.b.cells != -1)
    assert xs.max() == known_x.max() and ys.max() == known_y.max()


def test_baselines_run_and_merge_an_easy_crop(case: generate.PairCase) -> None:
    pts = evaluate.eval_points(case.b)
    for det in baselines.BASELINE_DETECTORS:
        r = baselines.report_stitcher(case.a, case.b, det)
        assert r.keypoints[0] > 0 and r.keypoints[1] > 0
        assert r.seconds >= r.detect_seconds > 0
        assert r.transform is None or r.transform.shape == (3, 3)
    sift = baselines.report_stitcher(case.a, case.b, "sift")
    assert sift.accepted and evaluate.is_correct(*evaluate.transform_error(sift.transform, case.truth, pts))
    m = baselines.mexplore(case.a, case.b, confidence=1.0)
    assert m.accepted and m.transform is not None and m.transform.shape == (2, 3)
    assert evaluate.is_correct(*evaluate.transform_error(m.transform, case.truth, pts))
    assert m.confidence == pytest.approx(m.inliers / (8 + 0.3 * m.matches), rel=1e-3)


def test_a_baseline_outcome_does_not_hang_on_what_ran_before() -> None:
    # m-explore's matcher draws its RANSAC samples from OpenCV's generator (on this turned and
    # scaled crop, calls in a row give different transforms): run_method seeds it from the case,
    # so neither an earlier call nor the numbers another method drew can change the outcome
    turned = generate.make_pair(generate.base_pair(generate.warehouse(1), "crop", seed=2), 37.0, 1.4, sweep="test")
    runs = []
    for state in (1, 2, 7, 1000):
        cv2.setRNGSeed(state)  # whatever the generator's state before the call
        out = evaluate.run_method(turned, "mexplore-c0.3", "akaze", "free")
        runs.append((out.accepted, out.inliers, None if out.transform is None else out.transform.tobytes()))
    assert len(set(runs)) == 1


def test_mexplore_refuses_unrelated_maps() -> None:
    a = generate.crop(generate.warehouse(1), (0, 0, 300, 300)).grid
    b = generate.crop(generate.warehouse(7), (300, 500, 600, 800)).grid
    r = baselines.mexplore(a, b, confidence=1.0)
    assert not r.accepted and r.transform is None


def test_tiny_evaluation_writes_csv_markdown_and_plots(tmp_path: Path) -> None:
    sweeps = (
        evaluate.Sweep(
            "explored-random",
            "explored",
            "random",
            pairs=1,
            max_side=300,
            declare_true_resolution=True,
            scale_mode="auto",
        ),
        evaluate.Sweep("crop-rotation", "crop", "rotation", (0.0, 90.0), max_side=300),
    )
    methods = ("ours", "report", "mexplore") if evaluate.ours_available() is None else ("report", "mexplore")
    cfg = evaluate.EvalConfig(
        out_dir=tmp_path,
        sources=(evaluate.MapSource("synthetic_0", None, 0, (20.0, 24.0)),),
        sweeps=sweeps,
        detectors=("orb", "akaze"),
        methods=methods,
        jobs=1,
    )
    rows = evaluate.evaluate(cfg, log=lambda _: None)
    runs = evaluate.method_runs(methods, cfg.detectors)
    assert len(rows) == 3 * len(runs)  # 1 random case + 2 rotations
    with (tmp_path / "results.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == evaluate.CSV_COLUMNS
        written = list(reader)
    assert len(written) == len(rows)
    assert {r["sweep"] for r in written} == {"explored-random", "crop-rotation"}
    assert {(r["method"], r["detector"]) for r in written} == set(runs)
    for r in written:
        assert int(r["success"]) == int(r["accepted"]) * int(r["correct"])
        assert int(r["wrong"]) == int(r["accepted"]) * (1 - int(r["correct"]))
    assert {float(r["rotation_deg"]) for r in written if r["sweep"] == "crop-rotation"} == {0.0, 90.0}
    md = (tmp_path / "summary.md").read_text()
    assert "## Success rate per sweep" in md
    assert "| explored-random |" in md and "| crop-rotation |" in md
    assert "### explored-random: success by overlap" in md
    for png in ("success_rotation.png", "success_overlap.png", "success_by_sweep.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert not (tmp_path / "results.partial.csv").exists()
    # the summary can be re-rendered from the CSV alone
    again = tmp_path / "again"
    assert (
        evaluate.main(
            ["--from-csv", str(tmp_path / "results.csv"), "--out", str(again), "--real", "none", "--no-plots"]
        )
        == 0
    )
    assert "| crop-rotation |" in (again / "summary.md").read_text()


def test_cli_options_build_a_config(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    args = parser.parse_args(["--quick", "--real", "none", "--out", str(tmp_path), "--detectors", "orb", "--jobs", "8"])
    cfg = evaluate.config_from_args(args)
    assert cfg.jobs == 2  # never more than two cores
    assert cfg.detectors == ("orb",)
    assert all(s.yaml_path is None for s in cfg.sources) and len(cfg.sources) == 2 + 3  # + office, hotel, hospital
    assert {s.kind for s in cfg.sources} == {"warehouse", "office", "hotel", "hospital"}
    assert cfg.sweeps[0].kind == "explored"  # explored maps lead
    full = evaluate.config_from_args(parser.parse_args(["--real", "none"]))
    # a quick run never replaces the committed full results
    assert full.out_dir == Path("bench/results/mapmerge")
    assert evaluate.config_from_args(parser.parse_args(["--quick", "--real", "none"])).out_dir == Path(
        "bench/results/mapmerge-quick"
    )
    rot = next(s for s in full.sweeps if s.name == "crop-rotation")
    scale = next(s for s in full.sweeps if s.name == "crop-scale")
    assert rot.values == tuple(float(v) for v in range(0, 181, 15))
    assert scale.values == (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)


def test_run_through_the_cli_entry_point(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = evaluate.main(
        [
            "--real",
            "none",
            "--synthetic",
            "1",
            "--buildings",
            "0",
            "--sweeps",
            "crop-rotation",
            "--detectors",
            "orb",
            "--methods",
            "report",
            "--out",
            str(tmp_path),
            "--no-plots",
            "--jobs",
            "1",
        ]
    )
    assert rc == 0
    assert "| crop-rotation | 13 |" in capsys.readouterr().out
    assert (tmp_path / "results.csv").exists()


@pytest.mark.skipif(not REAL_MAPS.is_dir(), reason="real maps not available")
def test_real_maps_are_found_not_copied() -> None:
    sources = evaluate.real_sources(REAL_MAPS.resolve())
    assert len(sources) >= 5
    assert all(s.yaml_path is not None and Path(s.yaml_path).is_file() for s in sources)
    cases = evaluate.build_cases(
        next(s for s in sources if s.name == "nav2_depot"),
        evaluate.Sweep("crop-scale", "crop", "scale", (1.0, 2.0), max_side=300),
        0,
        generate.LidarConfig(),
    )
    assert [c.scale for c in cases] == [1.0, 2.0]
