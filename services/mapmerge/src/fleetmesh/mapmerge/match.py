"""Descriptor matching and robust estimation of similarity / rigid transforms.

All transforms here are 2x3 float64 matrices mapping pixel coordinates of the
*moving* map ``b`` into pixel coordinates of the *fixed* map ``a``. Only
similarity transforms are ever estimated (rotation, uniform scale,
translation: :func:`cv2.estimateAffinePartial2D` with RANSAC), never
homographies: grids do not undergo perspective.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge.features import Features

__all__ = [
    "LOOSE_RATIO",
    "RATIO",
    "Hypothesis",
    "compose",
    "fit_rigid",
    "fit_similarity",
    "invert",
    "match_features",
    "mean_shift",
    "ransac_similarity",
    "similarity_params",
]

#: Lowe's ratio: keep a match when its distance is below RATIO x the second best.
RATIO = 0.8
#: The looser ratio of the merger's fallback attempts (their hypotheses are verified as strictly).
LOOSE_RATIO = 0.9


@dataclass
class Hypothesis:
    """One RANSAC outcome: the transform and which matches support it."""

    transform: np.ndarray
    inliers: np.ndarray  # bool mask over the matches


def match_features(fa: Features, fb: Features, ratio: float = RATIO) -> tuple[np.ndarray, np.ndarray]:
    """Match b's descriptors against a's with a k=2 ratio test, one-to-one.

    Returns:
        (pts_a, pts_b): (M, 2) arrays of matched full-resolution pixel positions,
        in a deterministic order.
    """
    if len(fa) < 2 or len(fb) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(fa.norm, crossCheck=False)
    knn = matcher.knnMatch(fb.descriptors, fa.descriptors, k=2)
    best: dict[int, tuple[float, int]] = {}
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance:
            prev = best.get(m.trainIdx)
            if prev is None or (m.distance, m.queryIdx) < prev:
                best[m.trainIdx] = (m.distance, m.queryIdx)
    if not best:
        return np.zeros((0, 2)), np.zeros((0, 2))
    ia = np.array(sorted(best), dtype=np.int64)
    ib = np.array([best[i][1] for i in ia], dtype=np.int64)
    return fa.points[ia].copy(), fb.points[ib].copy()


def ransac_similarity(
    pts_a: np.ndarray, pts_b: np.ndarray, threshold: float, *, seed: int = 12345
) -> Hypothesis | None:
    """RANSAC fit of a similarity b -> a; None when it cannot be estimated."""
    if len(pts_a) < 3:
        return None
    cv2.setRNGSeed(seed)
    m, mask = cv2.estimateAffinePartial2D(
        pts_b.astype(np.float32).reshape(-1, 1, 2),
        pts_a.astype(np.float32).reshape(-1, 1, 2),
        method=cv2.RANSAC,
        ransacReprojThreshold=float(threshold),
        maxIters=4000,
        confidence=0.999,
        refineIters=10,
    )
    if m is None or mask is None:
        return None
    inl = mask.ravel().astype(bool)
    if inl.sum() < 2:
        return None
    return Hypothesis(transform=m.astype(np.float64), inliers=inl)


def fit_similarity(src: np.ndarray, dst: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Least-squares similarity src -> dst (Umeyama); with ``scale`` given, a rigid fit at that scale."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    s0, d0 = src - mu_s, dst - mu_d
    cov = d0.T @ s0 / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.eye(2)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[1, 1] = -1
    r = u @ d @ vt
    if scale is None:
        var = (s0**2).sum() / len(src)
        scale = float((sv * np.diag(d)).sum() / var) if var > 0 else 1.0
    t = mu_d - scale * r @ mu_s
    return np.hstack([scale * r, t[:, None]])


def fit_rigid(src: np.ndarray, dst: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Least-squares rotation + translation src -> dst with the scale held at ``scale``."""
    return fit_similarity(src, dst, scale=scale)


def similarity_params(m: np.ndarray) -> tuple[float, float, float, float]:
    """(tx, ty, angle_rad, scale) of a 2x3 similarity."""
    a, b = float(m[0, 0]), float(m[1, 0])
    return float(m[0, 2]), float(m[1, 2]), math.atan2(b, a), math.hypot(a, b)


def to3(m: np.ndarray) -> np.ndarray:
    """2x3 -> 3x3 homogeneous."""
    return np.vstack([np.asarray(m, np.float64)[:2], [0.0, 0.0, 1.0]])


def compose(m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """The 2x3 transform applying ``m2`` first, then ``m1``."""
    return (to3(m1) @ to3(m2))[:2]


def invert(m: np.ndarray) -> np.ndarray:
    """Inverse of a 2x3 affine transform."""
    return np.linalg.inv(to3(m))[:2]


def apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 2x3 transform to (N, 2) points."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return pts @ m[:2, :2].T + m[:2, 2]


def mean_shift(m1: np.ndarray, m2: np.ndarray, pts: np.ndarray) -> float:
    """Mean distance between where ``m1`` and ``m2`` put the points ``pts``."""
    return float(np.linalg.norm(apply(m1, pts) - apply(m2, pts), axis=1).mean())
