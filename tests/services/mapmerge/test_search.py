"""The correlative search's fast paths give exactly the values of the plain ones they replace,
and its coarse-first rotation search finds the poses (and the twins) the exhaustive one finds."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fleetmesh.mapmerge import search
from fleetmesh.mapmerge.ambiguity import correlation, layers, spectrum, wall_layers
from fleetmesh.mapmerge.generate import building, rotate_scale
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.match import apply, similarity_params
from fleetmesh.mapmerge.refine import chamfer_field, occupied_points
from fleetmesh.mapmerge.scales import SPREAD, scale_candidates
from fleetmesh.mapmerge.search import (
    _angles_to_score,
    _dft_into,
    correlative_hypotheses,
    searched_candidates,
)

#: every cell value a map holds: unknown, free, the grey band between, occupied
CELL = st.sampled_from([-1, 0, 10, 25, 26, 50, 64, 65, 80, 100])


@settings(max_examples=60, deadline=None)
@given(arrays(np.int8, st.tuples(st.integers(1, 40), st.integers(1, 40)), elements=CELL))
def test_the_wall_layers_are_the_grids_masks(cells: np.ndarray) -> None:
    grid = GridMap(cells, 0.05)
    occ, near, free = wall_layers(cells.view(np.uint8))
    assert occ.dtype == near.dtype == free.dtype == np.uint8
    assert np.array_equal(occ.astype(bool), grid.occupied_mask())
    walls = grid.occupied_mask().view(np.uint8)
    assert np.array_equal(near, cv2.dilate(walls, np.ones((3, 3), np.uint8)))
    assert np.array_equal(free.astype(bool), grid.free_mask() & (near == 0))
    assert all(np.array_equal(x.astype(np.float32), y) for x, y in zip((occ, near, free), layers(grid), strict=True))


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


def _shift(m1: np.ndarray, m2: np.ndarray, pts: np.ndarray) -> float:
    return float(np.linalg.norm(apply(m1, pts) - apply(m2, pts), axis=1).mean())


def _office_pair(angle: float, scale: float = 1.0) -> tuple[GridMap, GridMap, np.ndarray, np.ndarray]:
    """a: a generated office floor's left part; b: its right part turned and scaled; the true
    b -> a px transform and b's wall points."""
    floor = building("office", 4, (20.0, 30.0))
    cells = floor.cells
    w = cells.shape[1]
    a = GridMap(cells[:, : 2 * w // 3].copy(), 0.05)
    part = cells[:, w // 3 :].copy()
    turned, fwd = rotate_scale(part, angle, scale)
    b = GridMap(turned, 0.05)
    # b px -> part px -> a px (part's x is a's x - w // 3)
    inv = cv2.invertAffineTransform(fwd)
    truth = inv + np.array([[0.0, 0.0, w // 3], [0.0, 0.0, 0.0]])
    ys, xs = np.nonzero(b.cells >= 65)
    return a, b, truth, np.column_stack([xs, ys]).astype(np.float64)[::7]


@pytest.mark.parametrize(("angle", "scale"), [(37.0, 1.0), (150.0, 1.0), (250.0, 1.6)])
def test_the_coarse_first_search_finds_the_pose_of_the_exhaustive_one(
    monkeypatch: pytest.MonkeyPatch, angle: float, scale: float
) -> None:
    a, b, truth, pts = _office_pair(angle, scale)
    s = 1.0 / scale  # b -> a px
    assert max(a.width, a.height) >= search.COARSE_MIN_SIDE  # the coarse-first path is taken
    assert len(_angles_to_score(a, b, s)) < 360.0 / search.ROTATION_STEP_DEG  # not every angle at full resolution
    fast = correlative_hypotheses(a, b, s)
    monkeypatch.setattr(search, "COARSE_MIN_SIDE", 10**9)  # every angle at full resolution
    slow = correlative_hypotheses(a, b, s)
    tol = 2.0 * max(a.width, a.height) / search.SEARCH_SIDE + 4.0  # the refinement's start tolerance
    assert _shift(slow[0], truth, pts) < tol  # the exhaustive search finds the truth first
    assert _shift(fast[0], slow[0], pts) < 1e-6  # and so does the coarse-first one, the very same pose
    # every pose the exhaustive search ranks in its first half is proposed by the coarse-first one
    for m in slow[: len(slow) // 2]:
        assert min(_shift(m, f, pts) for f in fast) < 1e-6


def test_the_coarse_first_search_still_proposes_the_twin_of_a_symmetric_floor() -> None:
    # a point-symmetric corridor of equal rooms: the true half turn and the identity shift both
    # fit every wall; the rival check can only refuse the pair if both are proposed
    occ = np.zeros((260, 620), np.uint8)
    cv2.rectangle(occ, (5, 5), (614, 254), 1, 3)
    for y in (110, 150):
        cv2.line(occ, (5, y), (614, y), 1, 3)
    for k in range(9):
        x = 10 + k * 75
        cv2.line(occ, (x, 5), (x, 110), 1, 3)
        cv2.line(occ, (x, 150), (x, 254), 1, 3)
    floor = np.where(occ > 0, 100, 0).astype(np.int8)
    a = GridMap(floor[:, 60:560].copy(), 0.05)
    b = GridMap(np.ascontiguousarray(floor[:, 100:600][::-1, ::-1]), 0.05)
    assert max(a.width, a.height) >= search.COARSE_MIN_SIDE
    turns = {round(np.degrees(similarity_params(m)[2])) % 360 for m in correlative_hypotheses(a, b, 1.0)}
    assert any(abs((t - 180 + 180) % 360 - 180) <= 8 for t in turns), turns  # the truth
    assert any(abs((t + 180) % 360 - 180) <= 8 for t in turns), turns  # its twin


def test_the_searched_poses_at_candidate_scales_stay_on_the_ladder() -> None:
    # a free-scale pair the features cannot align: the search's refinements that shrink b onto a
    # few walls (they fit them all) are failed starts, neither a pose found nor a rival
    a, b, truth, pts = _office_pair(120.0, 1.6)
    scales = scale_candidates(1.0, 1.6)
    found, rivals = searched_candidates(a, b, chamfer_field(a), occupied_points(b), scales, rigid=False)
    assert found and min(_shift(m, truth, pts) for m, _, _, _ in found) < 3.0
    lo, hi = min(scales) / SPREAD, max(scales) * SPREAD
    for m, _ in rivals:
        assert lo <= similarity_params(m)[3] <= hi
    # one refinement per optimum: no two poses returned are the same
    poses = [m for m, *_ in found] + [m for m, _ in rivals]
    for i, m in enumerate(poses):
        assert all(_shift(m, other, pts) > 0.5 for other in poses[:i])


@pytest.mark.parametrize(("angle", "scale", "held"), [(37.0, 1.0, search.HELD_SCORES), (200.0, 1.3, 1)])
def test_looking_for_peaks_best_angle_first_keeps_the_poses_of_looking_at_every_angle(
    monkeypatch: pytest.MonkeyPatch, angle: float, scale: float, held: int
) -> None:
    # the search stops looking for peaks once the kept poses cannot change: the poses are those
    # of the plain way, every angle's peaks gathered and the best kept
    a, b, _, _ = _office_pair(angle, scale)
    s = 1.0 / scale
    angles = _angles_to_score(a, b, s)
    scorer = search._Scorer(a, b, s)
    every = [(p, i, r) for i, d in enumerate(angles) for r, p in enumerate(search._local_peaks(scorer.score(d), d))]
    plain = [scorer.pose(d, y, x) for _, d, y, x in search._suppressed(every)]
    monkeypatch.setattr(search, "HELD_SCORES", held)  # 1: the score images of most angles made again
    lazy = correlative_hypotheses(a, b, s)
    assert len(lazy) == len(plain) == search.MAX_POSES
    assert all(np.array_equal(m1, m2) for m1, m2 in zip(lazy, plain, strict=True))


def test_an_angle_scored_again_after_others_has_the_very_same_scores() -> None:
    # the scorer's buffer is shared by every angle: scoring one again after others gives the
    # same image (the peak search scores again the angles whose images it did not hold)
    a, b, _, _ = _office_pair(150.0, 1.0)
    scorer = search._Scorer(a, b, 1.0)
    first = scorer.score(40.0).copy()
    for deg in (0.0, 132.0, 300.0):
        scorer.score(deg)
    assert np.array_equal(scorer.score(40.0), first)
