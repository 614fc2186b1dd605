"""Final refinement of an accepted pair transform, and the check that it is placed within tolerance.

Verification (:mod:`~fleetmesh.mapmerge.verify`) and the rival search
(:mod:`~fleetmesh.mapmerge.ambiguity`) ask whether an alignment is right *at all*; neither
asks whether it is right to a few pixels. An overlap that pins b down only weakly (a stretch
of corridor, one room seen from its door) lets the chamfer refinement settle a little turned
or slid: every wall in the overlap still agrees within the verification's tolerance, while
the far side of b lands several pixels off. :func:`settle` therefore

1. refines the transform once more, fine (truncation from 2 px down to 1 px, more steps), by
   Gauss-Newton on a's distance field with Cauchy weights, on b's walls that land where a has
   observed (:mod:`~fleetmesh.mapmerge.refine`);
2. probes the basin it settled in: from the normal matrix ``J^T W J`` of that alignment it
   takes the three principal directions of the pose (rotation about the overlap's centre,
   scaled by b's extent, and the two translations) and displaces the pose along each, both
   ways, until b's known cells move by :data:`MAX_TOL_PX` at worst; the refinement is
   restarted from each of these six poses (one back within a third of the tolerance stops
   there: :data:`RETURN_MEAN_PX`, it cannot end outside it);
3. a restart that settles elsewhere (b's known cells more than :data:`MEAN_TOL_PX` px away on
   average or :data:`MAX_TOL_PX` px at worst: outside the tolerance the merge promises) is a
   *local rival*, verified like any hypothesis. The alignments are compared as the rival
   search compares them (:func:`~fleetmesh.mapmerge.ambiguity.indistinguishable`): by wall
   contradicted, in metres, and each rival at its own best fit
   (:func:`~fleetmesh.mapmerge.ambiguity.polished`, every restart that verifies): a restart is
   refined briefly, on a sample of b's walls, and one that stopped short of its optimum would
   otherwise be told apart by the walls its imprecision contradicts, or be left outside the
   tolerance of a basin it would rejoin, not by the maps. A rival that contradicts at least
   :data:`~fleetmesh.mapmerge.ambiguity.MIN_CONTRADICTION_M` less wall is the better
   alignment and is taken (the refinement had stopped in the wrong basin); one that the walls
   cannot tell apart from the best means the overlap does not fix b within tolerance, and the
   merge is REFUSED with that reason: a merge placed several pixels off puts a robot against
   the wrong side of a door.

The tolerances are the accuracy the merge promises (the evaluation's success criterion,
``fleetmesh.mapmerge.evaluate.MEAN_TOL`` / ``MAX_TOL``), not tuned values: the probe asks
whether the data can tell the placed alignment from every alignment just outside them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge.ambiguity import MIN_CONTRADICTION_M, contradiction_gap_m, indistinguishable, polished
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.match import apply
from fleetmesh.mapmerge.refine import ChamferField, refine_transform
from fleetmesh.mapmerge.verify import Verification, verify_pair

__all__ = ["IMPRECISE", "MAX_TOL_PX", "MEAN_TOL_PX", "Settled", "displacement", "known_points", "settle"]

#: A placement within this mean displacement of b's known cells (px of a) is "the same".
MEAN_TOL_PX = 3.0
#: ... and within this displacement at worst.
MAX_TOL_PX = 8.0
#: How the reason of a refused (imprecise) pair starts.
IMPRECISE = "imprecise"
#: A restart is refined on at most this many of b's walls, for this many steps: it only has to
#: show which basin it falls into (the final pass uses them all).
PROBE_POINTS = 1500
PROBE_STEPS = 15
#: A restart that is back within this mean (and at worst this) displacement of the settled
#: alignment after this many steps is not refined further: a third of the tolerance
#: (:data:`MEAN_TOL_PX`, :data:`MAX_TOL_PX`) it would have to leave to be a rival, where a
#: restart on :data:`PROBE_POINTS` of b's walls levels off (a fraction of a px off the
#: alignment refined on all of them).
RETURN_MEAN_PX = MEAN_TOL_PX / 3.0
RETURN_MAX_PX = MAX_TOL_PX / 3.0
RETURN_MIN_STEPS = 2
#: Known cells of b sampled to measure displacements (plus the convex hull, where they peak).
KNOWN_SAMPLES = 2000


@dataclass
class Settled:
    """The outcome of :func:`settle`: the final transform and its verification, or a refusal."""

    transform: np.ndarray
    verification: Verification
    ok: bool
    reason: str
    #: restarts that settled outside the tolerance of the final alignment (verified or not),
    #: each judged at its own best fit
    local_rivals: int = 0


def known_points(grid: GridMap) -> np.ndarray:
    """Up to :data:`KNOWN_SAMPLES` known cells (x, y) of ``grid``, evenly subsampled, plus their convex hull."""
    ys, xs = np.nonzero(grid.known_mask())
    if xs.size == 0:
        return np.array([[0.0, 0.0], [grid.width - 1.0, grid.height - 1.0]])
    step = max(1, len(xs) // KNOWN_SAMPLES)
    # the hull of every known cell costs more than the rest of the check; each row's first and
    # last known cell hold it
    first = np.r_[True, ys[1:] != ys[:-1]]
    last = np.r_[ys[1:] != ys[:-1], True]
    edge = first | last
    pts = np.column_stack([np.r_[xs[::step], xs[edge]], np.r_[ys[::step], ys[edge]]]).astype(np.float32)
    hull = cv2.convexHull(pts).reshape(-1, 2)
    return np.concatenate([pts[: len(xs[::step])], hull]).astype(np.float64)


def displacement(m1: np.ndarray, m2: np.ndarray, pts: np.ndarray) -> tuple[float, float]:
    """(mean, max) distance (px) between ``pts`` mapped by ``m1`` and by ``m2``."""
    d = np.linalg.norm(apply(m1, pts) - apply(m2, pts), axis=1)
    return float(d.mean()), float(d.max())


def _within(m1: np.ndarray, m2: np.ndarray, pts: np.ndarray) -> bool:
    mean, worst = displacement(m1, m2, pts)
    return mean <= MEAN_TOL_PX and worst <= MAX_TOL_PX


def _nudge(m: np.ndarray, centre: np.ndarray, radius: float, step: np.ndarray) -> np.ndarray:
    """``m`` followed by a turn of ``step[0] / radius`` about ``centre`` and a shift ``step[1:]`` (px of a)."""
    c, s = np.cos(step[0] / radius), np.sin(step[0] / radius)
    turn = np.array(
        [
            [c, -s, centre[0] - c * centre[0] + s * centre[1] + step[1]],
            [s, c, centre[1] - s * centre[0] - c * centre[1] + step[2]],
        ]
    )
    return np.column_stack([turn[:, :2] @ m[:, :2], turn[:, :2] @ m[:, 2] + turn[:, 2]])


def _probes(field: ChamferField, points_b: np.ndarray, known_b: np.ndarray, m: np.ndarray) -> list[np.ndarray]:
    """Six poses around ``m``: each principal direction of the pose's normal matrix, both ways,
    scaled so that b's known cells move by :data:`MAX_TOL_PX` at worst."""
    p = apply(m, points_b)
    d = field.sample(p)
    use = field.observed(p) & (d < 2.0)
    if use.sum() < 30:
        return []
    q = p[use]
    gx, gy = field.gradient(q)
    centre = q.mean(axis=0)
    k = apply(m, known_b)
    radius = max(1.0, float(np.linalg.norm(k - centre, axis=1).max()))
    # d(point)/d(u) for a rotation u * radius about the centre: (-(y - cy), x - cx) / radius
    rot = (gx * -(q[:, 1] - centre[1]) + gy * (q[:, 0] - centre[0])) / radius
    jac = np.column_stack([rot, gx, gy])
    wgt = 1.0 / (1.0 + (d[use] / 2.0) ** 2)
    _, vecs = np.linalg.eigh(jac.T @ (jac * wgt[:, None]))
    out = []
    for v in vecs.T:
        for sign in (1.0, -1.0):
            worst = displacement(m, _nudge(m, centre, radius, sign * v), known_b)[1]
            if worst > 1e-9:  # the displacement is linear in the step to first order: scale it to MAX_TOL_PX
                out.append(_nudge(m, centre, radius, sign * v * (MAX_TOL_PX / worst)))
    return out


def _fine(
    field: ChamferField,
    points_b: np.ndarray,
    m: np.ndarray,
    scale: float | None,
    start: float,
    steps: int = 30,
    settled: Callable[[int, np.ndarray], bool] | None = None,
) -> np.ndarray:
    refined, _, _ = refine_transform(
        field, points_b, m, scale=scale, start_tolerance=start, end_tolerance=1.0, iterations=steps, settled=settled
    )
    return refined


def _came_back(best: np.ndarray, known_b: np.ndarray) -> tuple[Callable[[int, np.ndarray], bool], list[bool]]:
    """A ``settled`` test for a restart from a probe around ``best``, and the flag it sets: the
    restart has come back well inside the tolerance of ``best`` (:data:`RETURN_MEAN_PX`,
    :data:`RETURN_MAX_PX`), so it ends within it (its remaining steps, at a tolerance shrinking to
    1 px, move it by a fraction of a pixel, not the px it would need to leave) and is not a
    rival: the rest of its refinement would not be read."""
    flag: list[bool] = []

    def test(step: int, m: np.ndarray) -> bool:
        if step < RETURN_MIN_STEPS:
            return False
        mean, worst = displacement(m, best, known_b)
        if mean <= RETURN_MEAN_PX and worst <= RETURN_MAX_PX:
            flag.append(True)
            return True
        return False

    return test, flag


def settle(
    a: GridMap,
    b: GridMap,
    field_a: ChamferField,
    points_b: np.ndarray,
    transform: np.ndarray,
    verification: Verification,
    *,
    scale: float | None,
) -> Settled:
    """Refine an accepted b -> a transform finely and check it is placed within tolerance
    (module docstring). ``scale`` holds the refinement's scale (rigid) or None."""
    known_b = known_points(b)
    best = _fine(field_a, points_b, transform, scale, 2.0)
    best_v = verify_pair(a, b, best)
    if not best_v.ok:  # the fine pass left the verified basin: keep the verified transform
        best, best_v = np.asarray(transform, np.float64).copy(), verification
    rivals: list[tuple[np.ndarray, Verification]] = []
    few = points_b[np.linspace(0, len(points_b) - 1, min(len(points_b), PROBE_POINTS)).astype(np.int64)]
    for start in _probes(field_a, points_b, known_b, best):
        back, came_back = _came_back(best, known_b)
        m = _fine(field_a, few, start, scale, 4.0, PROBE_STEPS, back)
        if came_back or _within(m, best, known_b) or any(_within(m, r, known_b) for r, _ in rivals):
            continue
        rivals.append((m, verify_pair(a, b, m)))
    # each judged at its own best fit, as the best was refined (ambiguity.polished): neither told
    # apart by the contradictions of its shorter refinement nor kept outside the tolerance by it
    rivals = [polished(a, b, field_a, points_b, r, best_v, scale=scale, same=None, observed_only=True) for r in rivals]
    # a local rival that contradicts clearly less wall is the better alignment: take it
    for m, v in rivals:
        if v.ok and contradiction_gap_m(v, best_v) >= MIN_CONTRADICTION_M:
            best, best_v = m, v
    for m, v in rivals:
        if _within(m, best, known_b):
            continue
        if indistinguishable(best_v, v):
            mean, worst = displacement(best, m, known_b)
            return Settled(
                best,
                best_v,
                False,
                f"{IMPRECISE}: the overlap does not fix b within {MEAN_TOL_PX:g} px mean / {MAX_TOL_PX:g} px "
                f"at worst: an alignment {mean:.1f} px away on average ({worst:.1f} px at worst) fits about "
                f"as well (it contradicts {contradiction_gap_m(best_v, v):.1f} m of wall more; "
                f"{MIN_CONTRADICTION_M:g} m needed to tell them apart)",
                _outside(rivals, best, known_b),
            )
    return Settled(best, best_v, True, "verified", _outside(rivals, best, known_b))


def _outside(rivals: list[tuple[np.ndarray, Verification]], best: np.ndarray, known_b: np.ndarray) -> int:
    return sum(not _within(m, best, known_b) for m, _ in rivals)
