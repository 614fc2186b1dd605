"""Evaluation of the map merger against ground truth and against baselines.

``fleetmesh map evaluate`` (and ``bench/mapmerge.py``) generate pairs of partial maps with a
known transform (see :mod:`fleetmesh.mapmerge.generate`), run our merger with every detector
and the baselines (:mod:`fleetmesh.mapmerge.baselines`) on each pair, and write
``results.csv`` (one row per case and method), ``summary.md`` (tables) and PNG plots.

Sweeps, led by partial maps made by simulated lidar exploration (crops overstate):

* ``explored-random``: random rotation 0-360 deg and scale 1-2x; the scaled map declares its
  true (finer) resolution and we merge with ``scale="auto"``.
* ``explored-random-free``: the same but the resolution is not declared (``scale="free"``).
* ``explored-low``: like ``explored-random`` but the two robots share only a narrow strip
  (overlap 2-20 %): where wrong merges of symmetric floors hide; refusing is right there.
* ``explored-rotation`` / ``crop-rotation``: the report's rotation sweep, 0-180 deg by 15.
* ``explored-scale`` / ``crop-scale``: the report's scale sweep, 1.0-5.0 by 0.5, with the
  declared resolution unchanged (``scale="free"``).

A merge is a *success* when it is reported merged and the cells of ``b`` carried by the
estimate land within :data:`MEAN_TOL` px of where the truth puts them on average and
:data:`MAX_TOL` px at worst.  A pair reported "not merged" is a failure but not a wrong
transform; a transform reported merged and outside tolerance is a *wrong* result.
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing as mp
import os
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from fleetmesh.mapmerge import baselines
from fleetmesh.mapmerge.accuracy import MAX_TOL_PX, MEAN_TOL_PX
from fleetmesh.mapmerge.generate import (
    BUILDING_KINDS,
    BasePair,
    Kind,
    LidarConfig,
    PairCase,
    apply,
    base_pair,
    building,
    make_pair,
    multi_partials,
    warehouse,
)
from fleetmesh.mapmerge.grid import GridMap

__all__ = [
    "CSV_COLUMNS",
    "MAX_TOL",
    "MEAN_TOL",
    "EvalConfig",
    "MapSource",
    "Sweep",
    "add_arguments",
    "default_maps_dir",
    "eval_points",
    "evaluate",
    "full_sweeps",
    "is_correct",
    "main",
    "quick_sweeps",
    "run",
    "time_four_maps",
    "transform_error",
]

#: Mean displacement (px, in ``a``'s pixels) a correct transform may have: the accuracy the
#: merger promises and checks (:mod:`fleetmesh.mapmerge.accuracy`).
MEAN_TOL = MEAN_TOL_PX
#: Largest displacement (px) a correct transform may have.
MAX_TOL = MAX_TOL_PX

METHODS: tuple[str, ...] = ("ours", "report", "mexplore", "mexplore-c0.3")
REPORT_ROTATIONS = tuple(float(r) for r in range(0, 181, 15))
REPORT_SCALES = tuple(1.0 + 0.5 * i for i in range(9))

CSV_COLUMNS: tuple[str, ...] = (
    "sweep",
    "kind",
    "building",
    "map",
    "case_id",
    "seed",
    "rotation_deg",
    "scale",
    "overlap",
    "iou",
    "size_a",
    "size_b",
    "method",
    "detector",
    "accepted",
    "correct",
    "success",
    "wrong",
    "mean_err",
    "max_err",
    "matches",
    "inliers",
    "confidence",
    "kp_a",
    "kp_b",
    "detect_s",
    "us_per_kp",
    "seconds",
    "reason",
)


# --------------------------------------------------------------------------------------------
# the success criterion


def eval_points(grid: GridMap, max_points: int = 20000) -> np.ndarray:
    """Pixel coordinates (x, y) of known cells of ``grid`` used to score a transform: an even
    subsample of at most ``max_points`` plus the convex hull (where errors peak)."""
    ys, xs = np.nonzero(grid.cells != -1)
    if xs.size == 0:
        h, w = grid.cells.shape
        return np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    hull = cv2.convexHull(pts).reshape(-1, 2)
    stride = max(1, pts.shape[0] // max_points)
    return np.concatenate([pts[::stride], hull]).astype(float)


def transform_error(estimate: np.ndarray | None, truth: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """(mean, max) distance in pixels between ``points`` mapped by ``estimate`` (2x3 affine or
    3x3 homography) and by ``truth``; (inf, inf) for a missing or non-finite estimate."""
    if estimate is None:
        return math.inf, math.inf
    est = np.asarray(estimate, float)
    if not np.all(np.isfinite(est)):
        return math.inf, math.inf
    with np.errstate(all="ignore"):
        d = np.hypot(*(apply(est, points) - apply(truth, points)).T)
    if d.size == 0 or not np.all(np.isfinite(d)):
        return math.inf, math.inf
    return float(d.mean()), float(d.max())


def is_correct(mean_err: float, max_err: float) -> bool:
    """Whether a transform's errors are within :data:`MEAN_TOL` / :data:`MAX_TOL`."""
    return mean_err <= MEAN_TOL and max_err <= MAX_TOL


# --------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class Sweep:
    """One family of cases, generated on every map.

    ``mode`` "random" draws ``pairs`` pairs per map with rotation uniform in ``rotation_range``
    and scale uniform in ``scale_range``; "rotation" / "scale" take one base pair per map and
    apply each of ``values`` to it (the report's protocol)."""

    name: str
    kind: Kind
    mode: Literal["random", "rotation", "scale"]
    values: tuple[float, ...] = ()
    pairs: int = 0
    rotation_range: tuple[float, float] = (0.0, 360.0)
    scale_range: tuple[float, float] = (1.0, 2.0)
    max_side: int | None = 900
    declare_true_resolution: bool = False
    scale_mode: str = "free"
    min_overlap: float = 0.3
    max_overlap: float = 1.0


def full_sweeps() -> tuple[Sweep, ...]:
    """The full protocol (about half an hour on 2 idle cores with every detector)."""
    return (
        Sweep(
            "explored-random",
            "explored",
            "random",
            pairs=6,
            max_side=500,
            declare_true_resolution=True,
            scale_mode="auto",
            min_overlap=0.2,
        ),
        Sweep("explored-random-free", "explored", "random", pairs=3, max_side=500, scale_mode="free", min_overlap=0.2),
        Sweep(
            "explored-low",
            "explored",
            "random",
            pairs=3,
            max_side=500,
            declare_true_resolution=True,
            scale_mode="auto",
            min_overlap=0.02,
            max_overlap=0.2,
        ),
        Sweep("explored-rotation", "explored", "rotation", REPORT_ROTATIONS, max_side=500),
        Sweep("explored-scale", "explored", "scale", REPORT_SCALES, max_side=320),
        Sweep("crop-rotation", "crop", "rotation", REPORT_ROTATIONS, max_side=500),
        Sweep("crop-scale", "crop", "scale", REPORT_SCALES, max_side=320),
    )


def quick_sweeps() -> tuple[Sweep, ...]:
    """A coarse protocol for a 1-2 minute run."""
    return (
        Sweep(
            "explored-random",
            "explored",
            "random",
            pairs=3,
            max_side=500,
            declare_true_resolution=True,
            scale_mode="auto",
            min_overlap=0.2,
        ),
        Sweep(
            "explored-low",
            "explored",
            "random",
            pairs=2,
            max_side=500,
            declare_true_resolution=True,
            scale_mode="auto",
            min_overlap=0.02,
            max_overlap=0.2,
        ),
        Sweep("explored-rotation", "explored", "rotation", (0.0, 60.0, 135.0, 180.0), max_side=500),
        Sweep("explored-scale", "explored", "scale", (1.0, 2.5, 4.0), max_side=350),
        Sweep("crop-rotation", "crop", "rotation", (0.0, 60.0, 135.0, 180.0), max_side=500),
        Sweep("crop-scale", "crop", "scale", (1.0, 2.5, 4.0), max_side=350),
    )


#: The kind of building each shared real map shows (for the per-kind tables).
REAL_KINDS: dict[str, str] = {
    "aws_small_warehouse_002": "warehouse",
    "aws_small_warehouse_005": "warehouse",
    "nav2_warehouse": "warehouse",
    "nav2_depot": "warehouse",
    "nav2_tb3_sandbox": "other",
    "willow_garage": "office",
    "pal_office_7th_floor": "office",
    "rail_ilab": "lab",
    "mit_building_31": "institutional",
    "mit_stata_basement": "institutional",
    "ucsd_atkinson_1f": "institutional",
    "ucsd_atkinson_6f": "institutional",
    "uos_rilo": "institutional",
    "uos_cic": "institutional",
    "utexas_gdc_3f": "institutional",
    "aws_bookstore": "retail",
    "aws_small_house": "house",
    "aws_hospital": "hospital",
}


@dataclass(frozen=True)
class MapSource:
    """A full map to cut cases from: a synthetic building (``building`` is "warehouse" or one
    of :data:`~fleetmesh.mapmerge.generate.BUILDING_KINDS`, drawn from ``seed``) or a map file."""

    name: str
    yaml_path: str | None = None
    seed: int = 0
    size_m: tuple[float, float] = (30.0, 40.0)
    building: str = "warehouse"

    @property
    def kind(self) -> str:
        """The building kind, for reports (real maps: :data:`REAL_KINDS`)."""
        if self.yaml_path is None:
            return self.building
        return REAL_KINDS.get(self.name, "other")

    def load(self) -> GridMap:
        """The full map."""
        return _load_source(self)


@lru_cache(maxsize=4)
def _load_source(src: MapSource) -> GridMap:
    if src.yaml_path is None:
        if src.building != "warehouse":
            return building(src.building, src.seed, src.size_m, name=src.name)
        return warehouse(src.seed, src.size_m, name=src.name)
    from fleetmesh.mapmerge.grid import load_map

    grid = load_map(src.yaml_path)
    grid.name = src.name
    return grid


@dataclass(frozen=True)
class EvalConfig:
    """What one evaluation run does."""

    out_dir: Path
    sources: tuple[MapSource, ...]
    sweeps: tuple[Sweep, ...]
    detectors: tuple[str, ...]
    methods: tuple[str, ...] = METHODS
    jobs: int = 2
    seed: int = 0
    lidar: LidarConfig = field(default_factory=LidarConfig)
    plots: bool = True


def default_maps_dir() -> Path:
    """``<repo>/../shared/datasets/maps``: from the working directory, else from this file."""
    here = Path.cwd() / ".." / "shared" / "datasets" / "maps"
    if here.is_dir():
        return here.resolve()
    repo = Path(__file__).resolve().parents[5]
    return (repo / ".." / "shared" / "datasets" / "maps").resolve()


def real_sources(maps_dir: Path | None, names: Sequence[str] | None = None) -> list[MapSource]:
    """One :class:`MapSource` per ``*/*.yaml`` under ``maps_dir`` (none when it is absent),
    optionally only the folders in ``names``."""
    if maps_dir is None or not maps_dir.is_dir():
        return []
    out = []
    for yml in sorted(maps_dir.glob("*/*.yaml")):
        folder = yml.parent.name
        if names and folder not in names:
            continue
        out.append(MapSource(folder, str(yml)))
    return out


def synthetic_sources(count: int, seed: int = 0, buildings: int = 0) -> list[MapSource]:
    """``count`` synthetic warehouses, alternating two sizes, and ``buildings`` buildings of
    every kind in :data:`~fleetmesh.mapmerge.generate.BUILDING_KINDS` (offices, hotels and
    hospitals with rows of equal rooms)."""
    sizes = ((30.0, 40.0), (36.0, 28.0))
    out = [MapSource(f"synthetic_{seed + i}", None, seed + i, sizes[i % 2]) for i in range(count)]
    floors = ((24.0, 48.0), (30.0, 36.0))
    for i in range(buildings):
        out += [MapSource(f"{k}_{seed + i}", None, seed + i, floors[i % 2], k) for k in BUILDING_KINDS]
    return out


# --------------------------------------------------------------------------------------------
# running one case


def _stable(*parts: Any) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode()) & 0x7FFFFFFF


def case_count(sweep: Sweep) -> int:
    """How many cases ``sweep`` makes on one map."""
    return sweep.pairs if sweep.mode == "random" else len(sweep.values)


@lru_cache(maxsize=8)
def _base(
    src: MapSource,
    kind: Kind,
    seed: int,
    max_side: int | None,
    lidar: LidarConfig,
    min_overlap: float,
) -> BasePair:
    return base_pair(src.load(), kind, seed, max_side, lidar, min_overlap)


def build_case(src: MapSource, sweep: Sweep, index: int, seed: int, lidar: LidarConfig) -> PairCase:
    """Case ``index`` of ``sweep`` on map ``src`` (deterministic in ``seed``).  Rotation and
    scale sweeps apply their values to one base pair per map (cached)."""
    if sweep.mode == "random":
        s = _stable(seed, src.name, sweep.name, index)
        rng = np.random.default_rng(s)
        pair = base_pair(
            src.load(), sweep.kind, s, sweep.max_side, lidar, sweep.min_overlap, max_overlap=sweep.max_overlap
        )
        rot = round(float(rng.uniform(*sweep.rotation_range)), 2)
        scale = round(float(rng.uniform(*sweep.scale_range)), 3)
        return make_pair(pair, rot, scale, sweep.name, sweep.declare_true_resolution)
    s = _stable(seed, src.name, sweep.kind, sweep.max_side)
    pair = _base(src, sweep.kind, s, sweep.max_side, lidar, sweep.min_overlap)
    v = sweep.values[index]
    rot, scale = (v, 1.0) if sweep.mode == "rotation" else (0.0, v)
    return make_pair(pair, rot, scale, sweep.name, sweep.declare_true_resolution)


def build_cases(src: MapSource, sweep: Sweep, seed: int, lidar: LidarConfig) -> list[PairCase]:
    """All cases of ``sweep`` on map ``src``."""
    return [build_case(src, sweep, i, seed, lidar) for i in range(case_count(sweep))]


@dataclass
class Outcome:
    """What one method returned on one case."""

    transform: np.ndarray | None
    accepted: bool
    matches: int = 0
    inliers: int = 0
    confidence: float = float("nan")
    keypoints: tuple[int, int] = (0, 0)
    detect_seconds: float = float("nan")
    seconds: float = float("nan")
    reason: str = ""


def _ours(case: PairCase, detector: str, scale_mode: str) -> Outcome:
    from fleetmesh.mapmerge import cache, estimate_pair

    cache.clear()  # cold: nothing reused from an earlier case (a of a sweep repeats)
    t0 = time.perf_counter()
    est = estimate_pair(case.a, case.b, detector=detector, scale=scale_mode, threads=1)  # one thread, as the baselines
    wall = time.perf_counter() - t0
    t = None if est.transform is None else np.asarray(est.transform, float)
    return Outcome(
        t,
        bool(est.accepted),
        int(est.matches),
        int(est.inliers),
        float(est.confidence),
        (int(est.keypoints[0]), int(est.keypoints[1])),
        float("nan"),
        wall,
        str(est.reason),
    )


def _from_baseline(r: baselines.BaselineEstimate) -> Outcome:
    return Outcome(
        r.transform,
        r.accepted,
        r.matches,
        r.inliers,
        r.confidence,
        r.keypoints,
        r.detect_seconds,
        r.seconds,
        r.reason,
    )


def method_runs(methods: Iterable[str], detectors: Sequence[str]) -> list[tuple[str, str]]:
    """(method, detector) combinations to run: ours and the report's stitcher with every
    detector, m-explore with AKAZE (its default)."""
    runs: list[tuple[str, str]] = []
    for m in methods:
        if m in ("ours", "report"):
            runs.extend((m, d) for d in detectors)
        elif m in ("mexplore", "mexplore-c0.3"):
            runs.append((m, "akaze"))
        else:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    return runs


def run_method(case: PairCase, method: str, detector: str, scale_mode: str) -> Outcome:
    """Run one method on one case; an exception becomes a "not merged" outcome.

    OpenCV's random generator is seeded from the case first: m-explore's matcher draws its
    RANSAC samples from it, so without the seed its outcome on a case would hang on how many
    numbers the methods run before it had drawn."""
    cv2.setRNGSeed(zlib.crc32(case.case_id.encode()) & 0x7FFFFFFF)
    t0 = time.perf_counter()
    try:
        if method == "ours":
            return _ours(case, detector, scale_mode)
        if method == "report":
            return _from_baseline(baselines.report_stitcher(case.a, case.b, detector))
        if method == "mexplore":
            return _from_baseline(baselines.mexplore(case.a, case.b, 1.0))
        if method == "mexplore-c0.3":
            return _from_baseline(baselines.mexplore(case.a, case.b, 0.3))
    except Exception as exc:  # a crash counts against the method, never aborts the run
        return Outcome(
            None,
            False,
            seconds=time.perf_counter() - t0,
            reason=f"error: {type(exc).__name__}: {exc}"[:300],
        )
    raise ValueError(f"unknown method {method!r}")


def score_case(case: PairCase, runs: Sequence[tuple[str, str]], scale_mode: str, building_kind: str = "") -> list[dict]:
    """Rows (see :data:`CSV_COLUMNS`) for every run on ``case``."""
    pts = eval_points(case.b)
    rows = []
    for method, detector in runs:
        out = run_method(case, method, detector, scale_mode)
        mean_err, max_err = transform_error(out.transform, case.truth, pts)
        correct = is_correct(mean_err, max_err)
        nkp = sum(out.keypoints)
        rows.append(
            {
                "sweep": case.sweep,
                "kind": case.kind,
                "building": building_kind,
                "map": case.map_name,
                "case_id": case.case_id,
                "seed": case.seed,
                "rotation_deg": case.rotation_deg,
                "scale": case.scale,
                "overlap": round(case.overlap, 4),
                "iou": round(case.iou, 4),
                "size_a": "x".join(map(str, case.a.cells.shape[::-1])),
                "size_b": "x".join(map(str, case.b.cells.shape[::-1])),
                "method": method,
                "detector": detector,
                "accepted": int(out.accepted),
                "correct": int(correct),
                "success": int(out.accepted and correct),
                "wrong": int(out.accepted and not correct),
                "mean_err": _num(mean_err),
                "max_err": _num(max_err),
                "matches": out.matches,
                "inliers": out.inliers,
                "confidence": _num(out.confidence),
                "kp_a": out.keypoints[0],
                "kp_b": out.keypoints[1],
                "detect_s": _num(out.detect_seconds),
                "us_per_kp": _num(1e6 * out.detect_seconds / nkp) if nkp else "",
                "seconds": _num(out.seconds),
                "reason": out.reason,
            }
        )
    return rows


def _num(x: float) -> float | str:
    if x is None or not math.isfinite(x):
        return ""
    return round(float(x), 4)


Task = tuple[MapSource, Sweep, int, int, LidarConfig, tuple[tuple[str, str], ...]]


def _task(args: Task) -> list[dict]:
    src, sweep, index, seed, lidar, runs = args
    return score_case(build_case(src, sweep, index, seed, lidar), runs, sweep.scale_mode, src.kind)


def _init_worker() -> None:
    cv2.setNumThreads(1)


def ours_available() -> str | None:
    """None when ``fleetmesh.mapmerge.estimate_pair`` imports, else the reason it does not."""
    try:
        from fleetmesh.mapmerge import estimate_pair  # noqa: F401
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def our_detectors() -> tuple[tuple[str, ...], str]:
    """(DETECTORS, DEFAULT_DETECTOR) of the merger, or the baseline list and "akaze"."""
    try:
        from fleetmesh.mapmerge import DEFAULT_DETECTOR, DETECTORS

        return tuple(DETECTORS), str(DEFAULT_DETECTOR)
    except Exception:
        return baselines.BASELINE_DETECTORS, "akaze"


def evaluate(cfg: EvalConfig, log: Callable[[str], None] = print) -> list[dict]:
    """Run every sweep on every map with every method; write the CSV, summary and plots into
    ``cfg.out_dir``; return the rows."""
    methods = cfg.methods
    if "ours" in methods and (why := ours_available()) is not None:
        log(f"warning: our merger does not import ({why}); evaluating baselines only")
        methods = tuple(m for m in methods if m != "ours")
    runs = tuple(method_runs(methods, cfg.detectors))
    tasks: list[Task] = [
        (src, sw, i, cfg.seed, cfg.lidar, runs)
        for sw in cfg.sweeps
        for src in cfg.sources
        for i in range(case_count(sw))
    ]
    rows: list[dict] = []
    t0 = time.perf_counter()
    every = max(1, len(tasks) // 40)
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    partial = cfg.out_dir / "results.partial.csv"  # rows as they come, for interrupted runs
    write_csv([], partial)

    def progress(i: int, part: list[dict]) -> None:
        with partial.open("a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS)).writerows(part)
        if i % every == 0 or i == len(tasks):
            first = part[0] if part else {}
            log(f"[{i}/{len(tasks)}] {first.get('case_id', '?')} ({time.perf_counter() - t0:.0f}s)")

    if cfg.jobs <= 1 or len(tasks) <= 1:
        _init_worker()
        for i, t in enumerate(tasks, 1):
            part = _task(t)
            rows.extend(part)
            progress(i, part)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(cfg.jobs, 2), initializer=_init_worker) as pool:
            for i, part in enumerate(pool.imap_unordered(_task, tasks), 1):
                rows.extend(part)
                progress(i, part)
    partial.unlink(missing_ok=True)
    report(rows, cfg.out_dir, [s.name for s in cfg.sweeps], describe(cfg), cfg.plots)
    return rows


def report(
    rows: list[dict],
    out_dir: Path,
    sweeps: Sequence[str],
    description: str = "",
    plots: bool = True,
) -> None:
    """Write ``results.csv`` (sorted), ``summary.md`` and the plots for ``rows``."""
    from fleetmesh.mapmerge import evalreport

    order = {s: i for i, s in enumerate(sweeps)}
    rows.sort(key=lambda r: (order.get(r["sweep"], 99), r["map"], r["case_id"], r["method"], r["detector"]))
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out_dir / "results.csv")
    _, default = our_detectors()
    text = evalreport.summary_markdown(rows, list(sweeps), default, description)
    (out_dir / "summary.md").write_text(text)
    if plots:
        evalreport.plots(rows, out_dir)


def read_csv(path: Path) -> list[dict]:
    """Rows of a ``results.csv`` (or ``results.partial.csv``) written by :func:`evaluate`."""
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def describe(cfg: EvalConfig) -> str:
    """One paragraph saying what was run."""
    sweeps = "; ".join(
        f"{s.name} ({s.kind}, "
        + (
            f"{s.pairs} pairs/map, rotation {s.rotation_range[0]:g}-{s.rotation_range[1]:g} deg, "
            f"scale {s.scale_range[0]:g}-{s.scale_range[1]:g}x"
            if s.mode == "random"
            else f"{s.mode} {', '.join(f'{v:g}' for v in s.values)}"
        )
        + f", scale={s.scale_mode}"
        + (", true resolution declared" if s.declare_true_resolution else "")
        + ")"
        for s in cfg.sweeps
    )
    return (
        f"Maps ({len(cfg.sources)}): {', '.join(s.name for s in cfg.sources)}. "
        f"Sweeps: {sweeps}. Detectors: {', '.join(cfg.detectors)}. Seed {cfg.seed}. "
        f"Success: reported merged and the known cells of b land within {MEAN_TOL:g} px of the "
        f"truth on average and {MAX_TOL:g} px at worst; 'wrong' = reported merged but outside "
        f"that; overlap = shared known cells / known cells of the smaller map."
    )


def write_csv(rows: Sequence[dict], path: Path) -> None:
    """Write ``rows`` with the :data:`CSV_COLUMNS` header."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        w.writerows(rows)


# --------------------------------------------------------------------------------------------
# timing: four maps of 2000 x 2000


def time_four_maps(
    side: int = 2000,
    seed: int = 0,
    repeats: int = 3,
    detector: str | None = None,
    kind: Kind = "explored",
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Time :func:`fleetmesh.mapmerge.merge` on four ``side`` x ``side`` partial maps of one
    synthetic warehouse (tiled with overlap, random quarter turns) with OpenCV on 2 threads.
    Returns the median and all timings plus the worst transform error of the result."""
    from fleetmesh.mapmerge import merge

    _, default = our_detectors()
    detector = detector or default
    cv2.setNumThreads(2)
    full_side = int(side * 1.6)
    res = 0.05
    t0 = time.perf_counter()
    full = warehouse(seed, (full_side * res, full_side * res), res, name="big")
    lidar = LidarConfig(pose_spacing_m=1.0, planning_cell_m=0.5, n_rays=360)
    parts = multi_partials(full, 4, side, seed, kind, lidar)
    log(f"generated 4 x {side}x{side} ({kind}) in {time.perf_counter() - t0:.1f}s")
    maps = [g for g, _ in parts]
    times = []
    result = None
    from fleetmesh.mapmerge import cache

    for _ in range(repeats):
        cache.clear()  # every repeat cold: a warm one only looks the pairs up
        t = time.perf_counter()
        result = merge(maps, detector=detector)
        times.append(time.perf_counter() - t)
    assert result is not None
    worst = 0.0
    merged = 0
    ref = next((i for i, t in enumerate(result.transforms) if t is not None), None)
    t_ref = result.transforms[ref] if ref is not None else None
    for i, (grid, truth) in enumerate(parts):
        t_i = result.transforms[i]
        if t_i is None or ref is None or t_ref is None:
            continue
        merged += 1
        # i -> ref via the merged frame, against the truth i -> full -> ref
        est = np.linalg.inv(_to3(t_ref)) @ _to3(t_i)
        true = np.linalg.inv(_to3(parts[ref][1])) @ _to3(truth)
        _, mx = transform_error(est[:2], true[:2], eval_points(grid, 5000))
        worst = max(worst, mx)
    return {
        "side": side,
        "kind": kind,
        "detector": detector,
        "median_s": float(np.median(times)),
        "times_s": times,
        "merged": merged,
        "worst_max_err_px": worst,
        "threads": cv2.getNumThreads(),
        "cpus": os.cpu_count(),
    }


def _to3(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, float)
    return t if t.shape == (3, 3) else np.vstack([t, [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``fleetmesh map evaluate`` and ``bench/mapmerge.py``."""
    parser.add_argument("--quick", action="store_true", help="few maps, coarse sweeps (about 1-2 minutes)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default: bench/results/mapmerge, or bench/results/mapmerge-quick "
        "with --quick, so that a quick run never replaces the full results)",
    )
    parser.add_argument(
        "--maps-dir",
        type=Path,
        default=None,
        help="real ROS maps (default: <repo>/../shared/datasets/maps; skipped when absent)",
    )
    parser.add_argument(
        "--real",
        default=None,
        help="comma-separated real map folders to use (default: all; quick: a small subset); 'none' for synthetic only",
    )
    parser.add_argument(
        "--synthetic", type=int, default=None, help="number of synthetic warehouses (default 3; quick 2)"
    )
    parser.add_argument(
        "--buildings",
        type=int,
        default=None,
        help="synthetic buildings of each kind (office, hotel, hospital; default 2; quick 1)",
    )
    parser.add_argument("--detectors", default=None, help="comma-separated detectors (default: all)")
    parser.add_argument(
        "--methods", default=",".join(METHODS), help=f"comma-separated methods (default: {','.join(METHODS)})"
    )
    parser.add_argument("--sweeps", default=None, help="comma-separated sweep names (default: all of the mode)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (max 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every generated case")
    parser.add_argument(
        "--timing", action=argparse.BooleanOptionalAction, default=False, help="also time merging four 2000x2000 maps"
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument(
        "--from-csv",
        type=Path,
        default=None,
        help="only re-render summary.md and plots from this results CSV "
        "(e.g. the results.partial.csv of an interrupted run)",
    )


QUICK_REAL = ("mit_building_31", "nav2_depot")


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """Build the :class:`EvalConfig` the options describe."""
    sweeps = quick_sweeps() if args.quick else full_sweeps()
    if args.sweeps:
        wanted = [s.strip() for s in args.sweeps.split(",") if s.strip()]
        known = {s.name: s for s in (*full_sweeps(), *quick_sweeps())}
        chosen = {s.name: s for s in sweeps}
        sweeps = tuple(chosen.get(n) or known[n] for n in wanted)
    maps_dir = args.maps_dir if args.maps_dir is not None else default_maps_dir()
    if args.real == "none":
        real: list[MapSource] = []
    else:
        names = args.real.split(",") if args.real else (QUICK_REAL if args.quick else None)
        real = real_sources(maps_dir, names)
    n_syn = args.synthetic if args.synthetic is not None else (2 if args.quick else 3)
    n_bld = args.buildings if args.buildings is not None else (1 if args.quick else 2)
    ours, _ = our_detectors()
    detectors = tuple(args.detectors.split(",")) if args.detectors else ours
    out = (
        args.out
        if args.out is not None
        else Path("bench/results/mapmerge-quick" if args.quick else "bench/results/mapmerge")
    )
    return EvalConfig(
        out_dir=out,
        sources=tuple(synthetic_sources(n_syn, args.seed, n_bld) + real),
        sweeps=sweeps,
        detectors=detectors,
        methods=tuple(m.strip() for m in args.methods.split(",") if m.strip()),
        jobs=max(1, min(2, args.jobs)),
        seed=args.seed,
        plots=not args.no_plots,
    )


def run(args: argparse.Namespace) -> int:
    """Entry point of ``fleetmesh map evaluate``: evaluate, print the summary, return 0."""
    cfg = config_from_args(args)
    t0 = time.perf_counter()
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if args.from_csv is not None:
        rows = read_csv(args.from_csv)
        names = list(dict.fromkeys([s.name for s in cfg.sweeps] + [r["sweep"] for r in rows]))
        text = f"{describe(cfg)} Rendered from {args.from_csv}."
        report(rows, cfg.out_dir, names, text, cfg.plots)
    else:
        log(f"maps: {', '.join(s.name for s in cfg.sources)}")
        rows = evaluate(cfg, log)
    text = (cfg.out_dir / "summary.md").read_text()
    if args.timing:
        if ours_available() is None:
            timing = time_four_maps(log=log)
            line = (
                f"\n## Timing\n\nmerge() of 4 explored maps of {timing['side']}x"
                f"{timing['side']} cells, detector {timing['detector']}, "
                f"{timing['threads']} OpenCV threads on {timing['cpus']} CPUs: "
                f"median {timing['median_s']:.2f} s over {len(timing['times_s'])} runs "
                f"({', '.join(f'{t:.2f}' for t in timing['times_s'])}); "
                f"{timing['merged']}/4 maps placed, worst error "
                f"{timing['worst_max_err_px']:.1f} px.\n"
            )
        else:
            line = "\n## Timing\n\nskipped: our merger does not import.\n"
        text += line
        (cfg.out_dir / "summary.md").write_text(text)
    print(text)
    log(f"{len(rows)} rows in {time.perf_counter() - t0:.0f}s -> {cfg.out_dir}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fleetmesh.mapmerge.evaluate`` / ``bench/mapmerge.py``."""
    parser = argparse.ArgumentParser(
        prog="fleetmesh map evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
