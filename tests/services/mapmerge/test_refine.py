"""The chamfer field's gradient: the 3x3 Sobel derivative of the bilinearly sampled distance."""

from __future__ import annotations

import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, refine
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
