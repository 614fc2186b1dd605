"""The correlative search's fast paths give exactly the values of the plain ones they replace."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fleetmesh.mapmerge.ambiguity import correlation, layers, spectrum
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.search import _dft_into, _moving_layers, correlative_hypotheses

#: every cell value a map holds: unknown, free, the grey band between, occupied
CELL = st.sampled_from([-1, 0, 10, 25, 26, 50, 64, 65, 80, 100])


@settings(max_examples=60, deadline=None)
@given(arrays(np.int8, st.tuples(st.integers(1, 40), st.integers(1, 40)), elements=CELL))
def test_the_moving_layers_are_those_of_layers(cells: np.ndarray) -> None:
    occ, _, free = layers(GridMap(cells, 0.05))
    fast_occ, fast_free = _moving_layers(cells.view(np.uint8))
    assert fast_occ.dtype == np.uint8 and fast_free.dtype == np.uint8
    assert np.array_equal(fast_occ.astype(np.float32), occ)
    assert np.array_equal(fast_free.astype(np.float32), free)


def test_a_reused_buffer_gives_the_spectrum_of_a_fresh_one() -> None:
    rng = np.random.default_rng(3)
    shape = (60, 72)
    pad = np.zeros(shape, np.float32)
    for _ in range(3):  # each image overwrites the corner the last one filled
        img = (rng.random((41, 41)) > 0.7).astype(np.uint8)
        assert np.array_equal(_dft_into(pad, img), spectrum(img.astype(np.float32), shape))


def test_the_correlation_of_weighted_terms_is_the_scaled_sum() -> None:
    rng = np.random.default_rng(5)
    shape = (32, 40)
    imgs = [(rng.random((20, 25)) > 0.6).astype(np.float32) for _ in range(6)]
    spectra = [spectrum(x, shape) for x in imgs]
    for weights in ((1.0, -1.0, 1.0), (-1.0, 1.0, 0.5), (0.5, -1.0, -1.0)):
        terms = [(spectra[2 * k], spectra[2 * k + 1], w) for k, w in enumerate(weights)]
        got = correlation(terms)
        # the plain way: scale every product, then add
        total = np.zeros_like(spectra[0])
        for fa, fb, w in terms:
            total = total + cv2.mulSpectrums(fa, fb, 0, conjB=True) * np.float32(w)
        want = cv2.idft(total, flags=cv2.DFT_SCALE | cv2.DFT_REAL_OUTPUT)
        assert np.array_equal(got, want)


def test_the_search_still_finds_a_quarter_turned_room() -> None:
    cells = np.zeros((120, 160), np.int8)
    cells[:, :2] = cells[:, -2:] = cells[:2, :] = cells[-2:, :] = 100
    cells[30:34, 20:90] = 100  # a wall that breaks the room's symmetry
    cells[70:110, 120:124] = 100
    a = GridMap(cells, 0.05)
    b = GridMap(np.ascontiguousarray(np.rot90(cells)), 0.05)
    poses = correlative_hypotheses(a, b, 1.0)
    # b = rot90(a): b's pixel (x, y) is a's pixel (w - 1 - y, x)
    truth = np.array([[0.0, -1.0, cells.shape[1] - 1.0], [1.0, 0.0, 0.0]])
    pts = np.array([[0.0, 0.0], [119.0, 0.0], [0.0, 159.0], [119.0, 159.0]])
    errs = [np.abs(pts @ (m[:, :2] - truth[:, :2]).T + (m[:, 2] - truth[:, 2])).max() for m in poses]
    assert min(errs) < 8.0
