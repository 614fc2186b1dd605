"""Synthetic warehouse maps with known ground truth, for the map-merging tests.

``world(seed)`` draws a warehouse (outer walls, rooms with doors, shelf rows,
pillars, clutter). ``explore(world, viewpoints)`` simulates a robot's lidar
exploration from a few viewpoints: cells along rays are free, the first hit
is occupied, and the range limit and occlusions leave a ragged frontier.
``view(...)`` crops, rotates and scales such a partial map and returns it with
its ground-truth 3x3 transform from the map's pixels into world-canvas pixels.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge.features import Features
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.pair import PairEstimate

RES = 0.05


@dataclass
class View:
    grid: GridMap
    gt: np.ndarray  # 3x3: map pixel -> world-canvas pixel


def world(seed: int = 0, size: tuple[int, int] = (420, 560), shelves: bool = True) -> np.ndarray:
    """A warehouse occupancy canvas: 1 occupied, 0 free, -1 outside the building (H, W)."""
    rng = np.random.default_rng(seed)
    h, w = size
    occ = np.zeros((h, w), np.uint8)
    m = 10
    cv2.rectangle(occ, (m, m), (w - m - 1, h - m - 1), 1, 3)
    # rooms along the top, of random widths, each with a door
    x = m
    while x < w - 120:
        rw = int(rng.integers(60, 120))
        cv2.line(occ, (x + rw, m), (x + rw, m + 90), 1, 3)
        door = int(x + rng.integers(10, rw - 30))
        cv2.line(occ, (x, m + 90), (door, m + 90), 1, 3)
        cv2.line(occ, (door + 22, m + 90), (x + rw, m + 90), 1, 3)
        # a desk or two inside
        for _ in range(int(rng.integers(1, 3))):
            bx, by = int(x + rng.integers(8, max(9, rw - 25))), int(m + rng.integers(10, 60))
            cv2.rectangle(occ, (bx, by), (bx + int(rng.integers(6, 18)), by + int(rng.integers(6, 18))), 1, -1)
        x += rw
    if shelves:
        y = m + 130
        while y < h - 70:
            xs = m + int(rng.integers(25, 50))
            while xs < w - 90:
                length = int(rng.integers(50, 140))
                cv2.rectangle(occ, (xs, y), (min(xs + length, w - 40), y + 10), 1, -1)
                xs += length + int(rng.integers(25, 45))
            y += int(rng.integers(45, 60))
    # pillars and clutter, irregular
    for _ in range(25):
        px, py = int(rng.integers(m + 5, w - m - 10)), int(rng.integers(m + 100, h - m - 10))
        r = int(rng.integers(2, 6))
        if rng.random() < 0.5:
            cv2.circle(occ, (px, py), r, 1, -1)
        else:
            cv2.rectangle(occ, (px, py), (px + 2 * r, py + r), 1, -1)
    canvas = occ.astype(np.int8)
    canvas[:m, :] = -1
    canvas[-m:, :] = -1
    canvas[:, :m] = -1
    canvas[:, -m:] = -1
    canvas[occ == 1] = 1
    return canvas


def explore(canvas: np.ndarray, viewpoints: list[tuple[int, int]], max_range: int = 110, rays: int = 720) -> np.ndarray:
    """Simulated lidar exploration: int8 cells (-1 unknown, 0 free, 100 occupied) in canvas frame."""
    h, w = canvas.shape
    out = np.full((h, w), -1, np.int8)
    angles = np.linspace(0, 2 * math.pi, rays, endpoint=False)
    steps = np.arange(0, max_range, 0.5)
    for vx, vy in viewpoints:
        xs = np.rint(vx + np.outer(np.cos(angles), steps)).astype(np.int64)
        ys = np.rint(vy + np.outer(np.sin(angles), steps)).astype(np.int64)
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        xs_c, ys_c = np.clip(xs, 0, w - 1), np.clip(ys, 0, h - 1)
        blocked = (canvas[ys_c, xs_c] != 0) | ~inside
        hit = np.where(blocked.any(axis=1), blocked.argmax(axis=1), len(steps))
        for k in range(rays):
            n = hit[k]
            fx, fy = xs_c[k, :n], ys_c[k, :n]
            out[fy, fx] = np.where(out[fy, fx] == 100, 100, 0)
            if n < len(steps) and inside[k, n] and canvas[ys_c[k, n], xs_c[k, n]] == 1:
                out[ys_c[k, n], xs_c[k, n]] = 100
    return out


def free_viewpoints(canvas: np.ndarray, box: tuple[int, int, int, int], n: int, seed: int) -> list[tuple[int, int]]:
    """n viewpoints in free space inside box (x0, y0, x1, y1), at least 4 cells from structure."""
    rng = np.random.default_rng(seed)
    free = (canvas == 0).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 3)
    x0, y0, x1, y1 = box
    ys, xs = np.nonzero(dist[y0:y1, x0:x1] >= 4)
    pick = rng.choice(len(xs), size=min(n, len(xs)), replace=False)
    return [(int(xs[i] + x0), int(ys[i] + y0)) for i in pick]


def view(cells: np.ndarray, angle_deg: float = 0.0, scale: float = 1.0, margin: int = 4, name: str = "") -> View:
    """Crop the known part of ``cells``, rotate by ``angle_deg`` (CCW in the image) and scale."""
    ys, xs = np.nonzero(cells >= 0)
    x0, y0 = max(xs.min() - margin, 0), max(ys.min() - margin, 0)
    x1, y1 = min(xs.max() + margin + 1, cells.shape[1]), min(ys.max() + margin + 1, cells.shape[0])
    crop = cells[y0:y1, x0:x1]
    t_crop = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], float)  # crop px -> canvas px
    h, w = crop.shape
    rot = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, scale)
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    moved = corners @ rot[:, :2].T + rot[:, 2]
    lo = np.floor(moved.min(axis=0)) - 2
    hi = np.ceil(moved.max(axis=0)) + 2
    rot[:, 2] -= lo
    size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    img = cv2.warpAffine(
        crop.view(np.uint8), rot, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=255
    ).view(np.int8)
    m = np.vstack([rot, [0, 0, 1]])  # crop px -> view px
    gt = t_crop @ np.linalg.inv(m)
    return View(GridMap(img.copy(), RES, name=name), gt)


def pair_gt(a: View, b: View) -> np.ndarray:
    """Ground-truth 2x3 transform from b's pixels into a's pixels."""
    return (np.linalg.inv(a.gt) @ b.gt)[:2]


def transform_error(est: np.ndarray, gt: np.ndarray, grid: GridMap) -> tuple[float, float]:
    """(mean, max) distance in px between est and gt images of grid's known cells."""
    ys, xs = np.nonzero(grid.cells >= 0)
    pts = np.column_stack([xs, ys]).astype(float)
    d = np.linalg.norm(pts @ est[:, :2].T + est[:, 2] - (pts @ gt[:, :2].T + gt[:, 2]), axis=1)
    return float(d.mean()), float(d.max())


def three_robots(seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """A warehouse and three overlapping explorations (left, middle, right)."""
    canvas = world(seed)
    h, w = canvas.shape
    boxes = [
        (10, 10, int(w * 0.45), h - 10),
        (int(w * 0.3), 10, int(w * 0.7), h - 10),
        (int(w * 0.55), 10, w - 10, h - 10),
    ]
    parts = [explore(canvas, free_viewpoints(canvas, box, 14, seed * 10 + i)) for i, box in enumerate(boxes)]
    return canvas, parts


def no_features() -> Features:
    """What a detector returns on a map without distinctive corners."""
    return Features(np.zeros((0, 2)), np.zeros((0, 61), np.uint8), cv2.NORM_HAMMING, 1.0, 0, 0)


def sparse_room() -> np.ndarray:
    """A walled room holding three boxes, placed without symmetry. 0 free, 100 wall."""
    occ = np.zeros((180, 240), np.uint8)
    cv2.rectangle(occ, (2, 2), (237, 177), 1, 3)
    cv2.rectangle(occ, (40, 30), (60, 45), 1, -1)
    cv2.rectangle(occ, (150, 100), (180, 110), 1, -1)
    cv2.rectangle(occ, (90, 125), (100, 150), 1, -1)
    return np.where(occ > 0, 100, 0).astype(np.int8)


@pytest.fixture(scope="session")
def synth() -> SimpleNamespace:
    """The generator functions, as one namespace."""
    return SimpleNamespace(
        world=world,
        explore=explore,
        free_viewpoints=free_viewpoints,
        view=view,
        pair_gt=pair_gt,
        transform_error=transform_error,
        three_robots=three_robots,
        View=View,
        RES=RES,
        no_features=no_features,
        sparse_room=sparse_room,
    )


@pytest.fixture(scope="session")
def robots() -> tuple[np.ndarray, list[np.ndarray]]:
    """Seed-0 warehouse with three partial explorations (session-cached)."""
    return three_robots(0)


REAL_MAPS = Path(__file__).resolve().parents[3] / ".." / "shared" / "datasets" / "maps"


@pytest.fixture
def real_maps() -> Path:
    """The shared real ROS maps folder; skips when absent."""
    if not REAL_MAPS.is_dir():
        pytest.skip(f"real maps not available at {REAL_MAPS}")
    return REAL_MAPS


@dataclass
class Attempt:
    """One attempt of the merger's ladder: its keyword options, working scales and outcome."""

    options: dict[str, object]
    si: float
    sj: float
    estimate: PairEstimate

    @property
    def coarse(self) -> bool:
        """Whether it is the coarse first attempt (features only, no wall search)."""
        return self.options.get("search_walls", True) is False


@pytest.fixture
def attempts(monkeypatch: pytest.MonkeyPatch) -> list[Attempt]:
    """Every attempt the merger makes from here on, in order, each run for real."""
    mm = importlib.import_module("fleetmesh.mapmerge.merge")  # the module, not the merge() the package exports
    made: list[Attempt] = []
    real = mm._Context.estimate

    def recording(self: object, i: int, j: int, si: float, sj: float, mode: str, **kw: object) -> PairEstimate:
        est = real(self, i, j, si, sj, mode, **kw)  # type: ignore[arg-type]
        made.append(Attempt(dict(kw), si, sj, PairEstimate(**vars(est))))
        return est

    monkeypatch.setattr(mm._Context, "estimate", recording)
    return made
