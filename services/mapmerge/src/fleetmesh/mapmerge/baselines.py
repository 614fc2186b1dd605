"""Baseline map mergers, reimplemented from their published descriptions.

* :func:`report_stitcher`: the FYP report's "Pair-Map Stitcher" (section 6.1): detect and
  describe on the raw map image, 2-nearest-neighbour matching, Lowe's ratio test at 0.7, and a
  RANSAC homography from more than four good matches.  It has no acceptance test: any
  homography it finds is a "merge".
* :func:`mexplore`: ROS m-explore's ``map_merge`` pipeline
  (``combine_grids/merging_pipeline.cpp``): AKAZE features on the grid viewed as bytes
  (unknown 255, free 0, occupied 100), ``AffineBestOf2NearestMatcher``,
  ``leaveBiggestComponent`` with the confidence threshold (default 1.0), then
  ``AffineBasedEstimator`` and ``BundleAdjusterAffinePartial``.  Pairwise confidence is
  OpenCV's inliers / (8 + 0.3 * matches).

Both return a :class:`BaselineEstimate` whose ``transform`` maps pixel coordinates
(x = column, y = row) of ``b`` into pixel coordinates of ``a``, like
:func:`fleetmesh.mapmerge.estimate_pair`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge.grid import FREE_MAX, OCCUPIED_MIN, GridMap

__all__ = [
    "BASELINE_DETECTORS",
    "BaselineEstimate",
    "make_detector",
    "map_image",
    "mexplore",
    "report_stitcher",
]

#: Detectors the report compared (the handcrafted ones OpenCV ships).
BASELINE_DETECTORS: tuple[str, ...] = ("akaze", "brisk", "kaze", "orb", "sift")


@dataclass
class BaselineEstimate:
    """Outcome of one baseline on one pair of maps."""

    transform: np.ndarray | None
    accepted: bool
    matches: int
    inliers: int
    confidence: float
    keypoints: tuple[int, int]
    detect_seconds: float
    seconds: float
    reason: str = ""


def make_detector(name: str) -> cv2.Feature2D:
    """An OpenCV feature detector-descriptor with its default parameters."""
    factories = {
        "akaze": cv2.AKAZE_create,
        "brisk": cv2.BRISK_create,
        "kaze": cv2.KAZE_create,
        "orb": cv2.ORB_create,
        "sift": cv2.SIFT_create,
    }
    try:
        return factories[name]()
    except KeyError:
        raise ValueError(f"unknown detector {name!r}; choose from {sorted(factories)}") from None


def _norm(name: str) -> int:
    """Descriptor distance: Hamming for binary descriptors, L2 for float ones."""
    return cv2.NORM_HAMMING if name in ("akaze", "brisk", "orb") else cv2.NORM_L2


def map_image(grid: GridMap) -> np.ndarray:
    """The map as ``map_saver`` writes it (trinary PGM): occupied 0, unknown 205, free 254."""
    img = np.full(grid.cells.shape, 205, np.uint8)
    img[(grid.cells >= 0) & (grid.cells <= FREE_MAX)] = 254
    img[grid.cells >= OCCUPIED_MIN] = 0
    return img


def report_stitcher(
    a: GridMap,
    b: GridMap,
    detector: str = "sift",
    ratio: float = 0.7,
    reproj_threshold: float = 4.0,
) -> BaselineEstimate:
    """The report's pair stitcher: map ``b`` into the plane of ``a`` with a homography."""
    start = time.perf_counter()
    det = make_detector(detector)
    img_a, img_b = map_image(a), map_image(b)
    t0 = time.perf_counter()
    kp_a, des_a = det.detectAndCompute(img_a, None)
    kp_b, des_b = det.detectAndCompute(img_b, None)
    detect = time.perf_counter() - t0
    kps = (len(kp_a), len(kp_b))

    def result(t: np.ndarray | None, m: int, inl: int, reason: str) -> BaselineEstimate:
        return BaselineEstimate(t, t is not None, m, inl, 0.0, kps, detect, time.perf_counter() - start, reason)

    if des_a is None or des_b is None or len(kp_a) < 2 or len(kp_b) < 2:
        return result(None, 0, 0, "too few keypoints")
    knn = cv2.BFMatcher(_norm(detector)).knnMatch(des_b, des_a, k=2)
    good = [p[0] for p in knn if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) <= 4:
        return result(None, len(good), 0, "four or fewer good matches")
    pts_b = np.array([kp_b[m.queryIdx].pt for m in good], np.float32)
    pts_a = np.array([kp_a[m.trainIdx].pt for m in good], np.float32)
    h, mask = cv2.findHomography(pts_b, pts_a, cv2.RANSAC, reproj_threshold)
    if h is None:
        return result(None, len(good), 0, "no homography")
    return result(h, len(good), int(mask.sum()), "homography")


def mexplore(
    a: GridMap,
    b: GridMap,
    confidence: float = 1.0,
) -> BaselineEstimate:
    """ROS m-explore ``map_merge`` on two grids (feature type AKAZE)."""
    start = time.perf_counter()
    imgs = [a.cells.view(np.uint8), b.cells.view(np.uint8)]  # -1 -> 255, as m-explore's view
    finder = cv2.AKAZE_create()
    t0 = time.perf_counter()
    feats = [cv2.detail.computeImageFeatures2(finder, img) for img in imgs]
    detect = time.perf_counter() - t0
    kps = (len(feats[0].keypoints), len(feats[1].keypoints))
    for i, f in enumerate(feats):
        f.img_idx = i
    matcher = cv2.detail_AffineBestOf2NearestMatcher(False, False, 0.3, 6)
    pairwise = matcher.apply2(feats)
    matcher.collectGarbage()
    pm = pairwise[1]  # (0, 1)
    n_matches, n_inliers, conf = len(pm.matches), int(pm.num_inliers), float(pm.confidence)

    def result(t: np.ndarray | None, reason: str) -> BaselineEstimate:
        return BaselineEstimate(
            t,
            t is not None,
            n_matches,
            n_inliers,
            conf,
            kps,
            detect,
            time.perf_counter() - start,
            reason,
        )

    good = cv2.detail.leaveBiggestComponent(feats, pairwise, float(confidence))
    if len(np.asarray(good).ravel()) < 2:
        return result(None, "confidence below threshold")
    ok, cameras = cv2.detail_AffineBasedEstimator().apply(feats, pairwise, None)
    if not ok:
        return result(None, "estimator failed")
    for cam in cameras:
        cam.R = cam.R.astype(np.float32)
    adjuster = cv2.detail_BundleAdjusterAffinePartial()
    adjuster.setConfThresh(float(confidence))
    ok, cameras = adjuster.apply(feats, pairwise, cameras)
    if not ok:
        return result(None, "bundle adjustment failed")
    # m-explore's GridWarper warps image i by inv(R_i) into the merged frame, so
    # b -> a is R_a @ inv(R_b).
    r_a = np.asarray(cameras[0].R, float)
    r_b = np.asarray(cameras[1].R, float)
    t = r_a @ np.linalg.inv(r_b)
    if not np.all(np.isfinite(t)):
        return result(None, "non-finite transform")
    return result(t[:2].copy(), "merged")
