"""The chamfer field's gradient: the 3x3 Sobel derivative of the bilinearly sampled distance."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.mapmerge import GridMap, refine
from fleetmesh.mapmerge.match import apply
from fleetmesh.mapmerge.refine import chamfer_field


def _reference(field: refine.ChamferField, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The definition, one neighbour at a time: d(x+1, y+o) - d(x-1, y+o) weighted 1, 2, 1 (/8)."""

    def d(dx: int, dy: int) -> np.ndarray:
        return field.sample(pts + np.array([dx, dy], float))

    w = {-1: 1.0, 0: 2.0, 1: 1.0}
    gx = sum(w[o] * (d(1, o) - d(-1, o)) for o in (-1, 0, 1)) / 8.0
    gy = sum(w[o] * (d(o, 1) - d(o, -1)) for o in (-1, 0, 1)) / 8.0
    return np.asarray(gx), np.asarray(gy)


@pytest.mark.parametrize("n", [1, 4000, refine._REMAP_MAX + 5])
def test_gradient_is_the_sobel_derivative_of_the_sampled_distance(n: int) -> None:
    rng = np.random.default_rng(n)
    cells = np.zeros((300, 400), np.int8)
    cells[rng.random(cells.shape) < 0.01] = 100
    cells[:, :40] = -1  # unknown cells carry the observed bit: the gradient must not see it
    cells[50:250, 200] = 100
    field = chamfer_field(GridMap(cells, 0.05))
    pts = rng.uniform([-5.0, -5.0], [405.0, 305.0], (n, 2))  # outside the map too (replicated border)
    gx, gy = field.gradient(pts)
    rx, ry = _reference(field, pts)
    np.testing.assert_allclose(gx, rx, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gy, ry, rtol=0, atol=1e-9)
    assert n == 1 or (np.abs(gx).max() > 0.1 and np.abs(gy).max() > 0.1)  # slopes, not a flat field


def test_gradient_of_no_points_is_empty() -> None:
    field = chamfer_field(GridMap(np.full((20, 20), 100, np.int8), 0.05))
    gx, gy = field.gradient(np.zeros((0, 2)))
    assert gx.shape == gy.shape == (0,)


def _reference_refine(
    field: refine.ChamferField,
    points_b: np.ndarray,
    transform: np.ndarray,
    *,
    scale: float | None,
    start_tolerance: float = 6.0,
    end_tolerance: float = 2.0,
    iterations: int = 20,
    observed_only: bool = True,
) -> tuple[np.ndarray, float, int]:
    """refine_transform as it was written before it was made faster: the public sample, gradient
    and observed calls, step by step. The fast one must give the same bits (a pair's verdict can
    hang on the last one: the refinements feed verifications whose warps round)."""
    h, w = field.dist.shape[:2]
    m = np.asarray(transform, np.float64).copy()
    theta = math.atan2(m[1, 0], m[0, 0])
    s = math.hypot(m[0, 0], m[1, 0]) if scale is None else float(scale)
    tx, ty = m[0, 2], m[1, 2]
    x, y = points_b[:, 0], points_b[:, 1]

    def build() -> np.ndarray:
        c, sn = s * math.cos(theta), s * math.sin(theta)
        return np.array([[c, -sn, tx], [sn, c, ty]])

    for it in range(iterations):
        tol = start_tolerance + (end_tolerance - start_tolerance) * min(1.0, it / max(1, iterations // 2))
        p = apply(build(), points_b)
        inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
        if inside.sum() < 30:
            break
        d = field.sample(p)
        use = inside & (d < tol) & (field.observed(p) if observed_only else True)
        if use.sum() < 30:
            break
        gx, gy = _reference(field, p[use])
        r = d[use]
        xu, yu = x[use], y[use]
        c, sn = s * math.cos(theta), s * math.sin(theta)
        cols = [gx * (-sn * xu - c * yu) + gy * (c * xu - sn * yu), gx, gy]
        if scale is None:
            cols.append(
                gx * (math.cos(theta) * xu - math.sin(theta) * yu) + gy * (math.sin(theta) * xu + math.cos(theta) * yu)
            )
        jac = np.column_stack(cols)
        wgt = 1.0 / (1.0 + (r / tol) ** 2)
        jtj = jac.T @ (jac * wgt[:, None]) + 1e-6 * np.eye(jac.shape[1])
        delta = -np.linalg.solve(jtj, jac.T @ (wgt * r))
        theta += delta[0]
        tx += delta[1]
        ty += delta[2]
        if scale is None:
            s = max(1e-3, s + delta[3])
        if abs(delta[0]) < 1e-6 and abs(delta[1]) < 1e-3 and abs(delta[2]) < 1e-3 and it > iterations // 2:
            break
    refined = build()
    p = apply(refined, points_b)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    seen = field.observed(p) if observed_only else inside
    d = field.sample(p[seen]) if seen.any() else np.zeros(0)
    close = d[d < end_tolerance]
    if len(close) < 30:
        return np.asarray(transform, np.float64).copy(), float("nan"), len(close)
    return refined, float(np.sqrt(np.mean(close**2))), len(close)


def _rooms() -> np.ndarray:
    """Unequal rooms and boxes, a strip of unknown (the observed bit) and noise walls."""
    occ = np.zeros((260, 340), np.uint8)
    cv2.rectangle(occ, (5, 5), (334, 254), 1, 2)
    cv2.line(occ, (120, 5), (120, 160), 1, 2)
    cv2.line(occ, (220, 100), (220, 254), 1, 2)
    cv2.rectangle(occ, (40, 40), (70, 60), 1, -1)
    cv2.circle(occ, (280, 190), 12, 1, -1)
    cells = np.where(occ > 0, 100, 0).astype(np.int8)
    cells[:, 300:] = -1
    return cells


_FIELD = chamfer_field(GridMap(_rooms(), 0.05))
_POINTS = refine.occupied_points(GridMap(_rooms(), 0.05))


@settings(max_examples=60, deadline=None)
@given(
    deg=st.floats(-20.0, 20.0),
    dx=st.floats(-15.0, 15.0),
    dy=st.floats(-15.0, 15.0),
    scale=st.sampled_from([None, 1.0, 0.97]),
    stretch=st.floats(0.9, 1.1),
    observed_only=st.booleans(),
    schedule=st.sampled_from([(6.0, 2.0, 20), (2.0, 1.0, 30), (4.0, 1.0, 15), (5.0, 2.0, 10)]),
    subsample=st.sampled_from([1, 3]),
)
def test_refine_transform_gives_the_bits_of_the_reference(
    deg: float,
    dx: float,
    dy: float,
    scale: float | None,
    stretch: float,
    observed_only: bool,
    schedule: tuple[float, float, int],
    subsample: int,
) -> None:
    c, s = math.cos(math.radians(deg)) * stretch, math.sin(math.radians(deg)) * stretch
    start = np.array([[c, -s, dx + 10.0], [s, c, dy - 5.0]])
    pts = _POINTS[::subsample]
    begin, end, steps = schedule
    fast, ref = (
        run(
            _FIELD,
            pts,
            start,
            scale=scale,
            observed_only=observed_only,
            start_tolerance=begin,
            end_tolerance=end,
            iterations=steps,
        )
        for run in (refine.refine_transform, _reference_refine)
    )
    assert np.array_equal(fast[0], ref[0])
    assert fast[2] == ref[2]
    assert (math.isnan(fast[1]) and math.isnan(ref[1])) or fast[1] == ref[1]


def test_refinement_reaches_the_true_pose_from_a_nudged_one() -> None:
    # the reference comparison above would pass for two equally broken refinements
    start = np.array([[math.cos(0.04), -math.sin(0.04), 3.0], [math.sin(0.04), math.cos(0.04), -2.5]])
    m, rms, used = refine.refine_transform(_FIELD, _POINTS, start, scale=1.0, start_tolerance=8.0, end_tolerance=1.0)
    assert np.abs(m - np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])).max() < 0.05
    assert rms < 0.5 and used > 500
