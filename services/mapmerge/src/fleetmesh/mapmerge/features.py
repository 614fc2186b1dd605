"""Feature representation and detection for occupancy grids.

Raw map images reward the frontier between known and unknown space, which
differs from robot to robot, so features are detected on a *structure image*
built from occupied cells only (walls, shelves): a truncated distance field
around them, with unknown rendered exactly like free space. Keypoints whose descriptor window is crossed
by the known/unknown frontier (free cells next to unknown ones, the image
border counting as unknown) are rejected, as are keypoints that sit almost
entirely in unknown space.

Detection runs at a *working scale* (``work_scale`` < 1 for speed; small maps
may be upsampled, up to :data:`MAX_WORK_SCALE`);
keypoint positions are returned in full-resolution pixel coordinates of the map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fleetmesh.mapmerge import cache
from fleetmesh.mapmerge.errors import MergeConfigError
from fleetmesh.mapmerge.grid import GridMap

__all__ = [
    "DENSE_THRESHOLD",
    "DETECTORS",
    "MAX_KEYPOINTS",
    "Detection",
    "Features",
    "detect_features",
    "frontier_image",
    "structure_image",
    "wall_thickness",
    "working_size",
]

#: Detector names accepted everywhere a ``detector`` is asked for.
DETECTORS: tuple[str, ...] = ("akaze", "brisk", "kaze", "orb", "sift")
#: Keypoints kept per map (the strongest responses).
MAX_KEYPOINTS = 2500
#: A keypoint is rejected when frontier cells in its window exceed this share of the window's side.
FRONTIER_MAX = 0.6
#: A keypoint is rejected when more than this fraction of its window is unknown.
UNKNOWN_MAX = 0.9
#: Range (working px) of the distance field the structure image renders.
FIELD_RANGE = 25.0
#: AKAZE / KAZE response threshold of the dense fallback detection (the normal one is 0.0005).
DENSE_THRESHOLD = 0.0001
#: Octaves of KAZE's scale space (OpenCV's default is 4). Unlike AKAZE, KAZE does not downsample
#: between octaves: every octave costs a full-resolution nonlinear diffusion, and the coarsest finds
#: few keypoints on a structure image whose field spans only :data:`FIELD_RANGE` px. Three octaves
#: keep 96 % of the keypoints at 71 % of the time (40 structure images of the explored evaluation)
#: and the merger's KAZE fallback wins the same pairs; two (89 % at 40 %) lost a crop-scale merge.
KAZE_OCTAVES = 3
#: Largest working scale (small maps may be detected upsampled).
MAX_WORK_SCALE = 2.0

_BINARY = {"akaze", "brisk", "orb"}
#: Detectors whose descriptors come from the scale space detection built (described in the same pass).
_SCALE_SPACE = {"akaze", "kaze"}


@dataclass
class Features:
    """Keypoints and descriptors of one map at one working scale.

    Attributes:
        points: (N, 2) float64 keypoint positions in FULL-resolution pixel
            coordinates (x=col, y=row) of the map.
        descriptors: (N, D) descriptors (uint8 for binary detectors, float32 otherwise).
        norm: the OpenCV norm to compare descriptors with.
        work_scale: the scale the map was detected at (working px per map px).
        detected: keypoints the detector found before filtering.
        rejected: keypoints dropped for sitting on the frontier or in unknown space.
    """

    points: np.ndarray
    descriptors: np.ndarray
    norm: int
    work_scale: float
    detected: int
    rejected: int

    def __len__(self) -> int:
        return int(self.points.shape[0])


def check_detector(detector: str) -> str:
    """Normalise a detector name; raise :class:`MergeConfigError` for an unknown one."""
    name = str(detector).strip().lower()
    if name not in DETECTORS:
        raise MergeConfigError(f"unknown detector {detector!r}; choose one of {', '.join(DETECTORS)}")
    return name


def _make_detector(name: str, max_keypoints: int, dense: bool = False) -> cv2.Feature2D:
    # dense: lower response thresholds (several times the keypoints), for the fallback attempts
    if name == "sift":
        return cv2.SIFT_create(nfeatures=max_keypoints * 2, contrastThreshold=0.01 if dense else 0.02)
    if name == "orb":
        return cv2.ORB_create(nfeatures=max_keypoints * 2, scaleFactor=1.2, nlevels=8, fastThreshold=5 if dense else 10)
    if name == "brisk":
        return cv2.BRISK_create(thresh=10 if dense else 20, octaves=4)
    if name == "akaze":
        return cv2.AKAZE_create(threshold=DENSE_THRESHOLD if dense else 0.0005)
    if name == "kaze":
        return cv2.KAZE_create(threshold=DENSE_THRESHOLD if dense else 0.0005, nOctaves=KAZE_OCTAVES)
    raise MergeConfigError(f"unknown detector {name!r}")  # pragma: no cover - checked before


def working_size(grid: GridMap, work_scale: float) -> tuple[int, int]:
    """(width, height) of the working image for ``work_scale``."""
    w = max(16, round(grid.width * work_scale))
    h = max(16, round(grid.height * work_scale))
    return w, h


def structure_image(grid: GridMap, work_scale: float = 1.0) -> np.ndarray:
    """The image features are detected on: a truncated distance field of occupied structure.

    Occupied cells are area-averaged to the working size (a one-cell wall
    survives downscaling), then each pixel gets ``1 - min(d, D) / D`` where ``d``
    is its distance to the nearest wall and ``D`` is :data:`FIELD_RANGE` working
    pixels, lightly blurred. Free and unknown cells render alike, so the
    known/unknown frontier leaves no trace; the field gives descriptors texture
    that encodes the layout of nearby walls rather than only their corners.
    """
    size = working_size(grid, work_scale)
    occ = _coverage(grid.occupied_mask(), size)
    if size != (grid.width, grid.height):
        boost = max(1.0, grid.width / size[0], grid.height / size[1])
        occ = np.minimum(occ * boost, 1.0)
    walls = np.where(occ > 0.3, 0, 255).astype(np.uint8)
    dist = cv2.distanceTransform(walls, cv2.DIST_L2, 5)
    field = 1.0 - np.minimum(dist, FIELD_RANGE) / FIELD_RANGE
    img = cv2.GaussianBlur(field, (0, 0), 1.0)
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def _coverage(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The fraction of each working pixel ``mask`` covers (float32 at ``size``).

    Area-averaged from a uint8 image (1/255 steps), so a 6000x6000 map costs 36 MB here,
    not the 144 MB of a float32 copy at full size.
    """
    u8: np.ndarray = mask.view(np.uint8) * np.uint8(255)
    if size != (mask.shape[1], mask.shape[0]):
        u8 = cv2.resize(u8, size, interpolation=cv2.INTER_AREA)
    return u8.astype(np.float32) / 255.0


def wall_thickness(grid: GridMap) -> float:
    """Mean thickness (px) of the occupied structure: twice its area over its perimeter.

    A wall of thickness t and length L has area t*L and a perimeter of about 2*L, so
    the ratio grows linearly with the image's scale; used as a prior on the relative
    scale of two maps (it is only a prior: clutter and grey levels bias it).
    """
    occ = grid.occupied_mask().astype(np.uint8)
    area = int(np.count_nonzero(occ))
    if area == 0:
        return 1.0
    contours, hierarchy = cv2.findContours(occ, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    # a contour runs through the centres of the boundary cells; the outline of an outer one lies
    # half a cell further out, longer by pi (without it a lone cell has no perimeter at all and
    # a map of speckle, willow_garage at 0.1 m/px, looks as thick at 1x as at 5x)
    perimeter = sum(
        cv2.arcLength(c, True) + (math.pi if h[3] < 0 else 0.0) for c, h in zip(contours, hierarchy[0], strict=True)
    )
    return max(2.0 * area / max(perimeter, 1.0), 0.5)


def frontier_image(grid: GridMap, work_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(frontier, unknown) uint8 0/1 masks at the working size.

    ``frontier`` marks free cells next to unknown ones (the image border counts
    as unknown); ``unknown`` marks cells that are mostly unknown.
    """
    size = working_size(grid, work_scale)
    unknown = _coverage(grid.cells < 0, size)
    free = _coverage(grid.free_mask(), size)
    unk = (unknown > 0.5).astype(np.uint8)
    fr = (free >= 0.5).astype(np.uint8)
    padded = cv2.copyMakeBorder(unk, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=1)
    near_unknown: np.ndarray = cv2.dilate(padded, np.ones((3, 3), np.uint8))[1:-1, 1:-1]
    frontier = (fr & near_unknown).astype(np.uint8)
    return frontier, unk


def _window_counts(integral: np.ndarray, pts: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = integral.shape[0] - 1, integral.shape[1] - 1
    x0 = np.clip(np.rint(pts[:, 0] - half), 0, w).astype(np.int64)
    x1 = np.clip(np.rint(pts[:, 0] + half) + 1, 0, w).astype(np.int64)
    y0 = np.clip(np.rint(pts[:, 1] - half), 0, h).astype(np.int64)
    y1 = np.clip(np.rint(pts[:, 1] + half) + 1, 0, h).astype(np.int64)
    count = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    area = np.maximum((x1 - x0) * (y1 - y0), 1)
    return count.astype(np.float64), area.astype(np.float64)


@dataclass
class Detection:
    """Everything a scale-space detector found on one structure image, as arrays.

    ``points`` are working-image px; the descriptors row-align with them.
    """

    points: np.ndarray
    sizes: np.ndarray
    responses: np.ndarray  # float32, as the detector compares them to its threshold
    descriptors: np.ndarray


def _settings(det: cv2.Feature2D) -> tuple[object, ...]:
    """Every parameter of an AKAZE / KAZE detector except its response threshold."""
    getters = sorted(g for g in dir(det) if g.startswith("get") and g not in ("getThreshold", "getDefaultName"))
    return tuple((g, getattr(det, g)()) for g in getters)


def _scale_space_detection(
    grid: GridMap, name: str, work_scale: float, max_keypoints: int, det: cv2.Feature2D
) -> Detection:
    """AKAZE / KAZE keypoints of ``grid`` at the *dense* threshold, built once per map and scale.

    Their detection is a response threshold on a scale space that does not depend on it:
    the keypoints at a higher threshold are exactly those of the dense detection whose
    response exceeds it (checked on 36 structure images of the evaluation: same positions,
    sizes and descriptors), and the dense pass costs about 7 % more than the normal one. So
    a map is detected once, at the lower threshold, and the normal and the dense features
    (the merger's fallback) are both cut from it: the fallback needs no second scale space.
    ``det`` is the detector asked for; one whose other settings differ from the dense one's,
    or whose threshold is lower, is run as it is.
    """
    weak = _make_detector(name, max_keypoints, dense=True)
    shared = _settings(weak) == _settings(det) and weak.getThreshold() <= det.getThreshold()
    use = weak if shared else det

    def run() -> Detection:
        # describing in the detection pass: compute() would build the scale space again
        found, desc = use.detectAndCompute(structure_image(grid, work_scale), None)
        return Detection(
            points=np.array([k.pt for k in found], dtype=np.float64).reshape(-1, 2),
            sizes=np.array([k.size for k in found], dtype=np.float64),
            responses=np.array([k.response for k in found], dtype=np.float32),
            descriptors=desc if desc is not None else np.zeros((0, 64), np.uint8),
        )

    if not shared:
        return run()
    key = (grid.content_hash(), work_scale, name, _settings(weak), float(weak.getThreshold()))
    result: Detection = cache.DETECTIONS.get_or_make(key, run)
    return result


def detect_features(
    grid: GridMap,
    detector: str,
    *,
    work_scale: float = 1.0,
    max_keypoints: int = MAX_KEYPOINTS,
    dense: bool = False,
) -> Features:
    """Detect and describe keypoints of ``grid`` on its structure image.

    Args:
        grid: the map.
        detector: one of :data:`DETECTORS`.
        work_scale: working px per map px (< 1 downsamples for speed; up to
            :data:`MAX_WORK_SCALE` upsamples a small map for more keypoints).
        max_keypoints: keep at most this many keypoints (strongest first).
        dense: detect with lower response thresholds (many more, weaker keypoints: the
            merger's fallback for small or sparse maps).

    Returns:
        :class:`Features` with positions in full-resolution pixel coordinates.
    """
    name = check_detector(detector)
    work_scale = float(min(max(work_scale, 1e-3), MAX_WORK_SCALE))
    det = _make_detector(name, max_keypoints, dense)
    size = working_size(grid, work_scale)
    kps: Sequence[cv2.KeyPoint] = []
    all_desc = None
    if name in _SCALE_SPACE:
        raw = _scale_space_detection(grid, name, work_scale, max_keypoints, det)
        keep_raw = np.flatnonzero(raw.responses > np.float32(det.getThreshold()))
        pts_all, sizes_all, resp_all = raw.points[keep_raw], raw.sizes[keep_raw], raw.responses[keep_raw]
        all_desc = raw.descriptors[keep_raw]
    else:
        img = structure_image(grid, work_scale)
        kps = list(det.detect(img, None))
        pts_all = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        sizes_all = np.array([k.size for k in kps], dtype=np.float64)
        resp_all = np.array([k.response for k in kps], dtype=np.float64)
    detected = len(pts_all)
    norm = cv2.NORM_HAMMING if name in _BINARY else cv2.NORM_L2
    empty = Features(
        points=np.zeros((0, 2)),
        descriptors=np.zeros((0, 32), np.uint8),
        norm=norm,
        work_scale=work_scale,
        detected=detected,
        rejected=0,
    )
    if detected == 0:
        return empty
    pts, sizes = pts_all, sizes_all
    frontier, unknown = frontier_image(grid, work_scale)
    half = np.clip(0.75 * sizes, 5.0, 40.0)
    f_count, _ = _window_counts(cv2.integral(frontier), pts, half)
    u_count, area = _window_counts(cv2.integral(unknown), pts, half)
    keep = (f_count <= FRONTIER_MAX * (2 * half + 1)) & (u_count <= UNKNOWN_MAX * area)
    rejected = int(np.count_nonzero(~keep))
    idx = np.flatnonzero(keep)
    order = idx[np.lexsort((pts[idx, 1], pts[idx, 0], -resp_all[idx]))][:max_keypoints]
    if len(order) == 0:
        empty.rejected = rejected
        return empty
    if all_desc is not None:
        desc, work_pts = all_desc[order], pts[order]
    else:
        kept, desc = det.compute(img, [kps[i] for i in order])
        work_pts = np.array([k.pt for k in kept], dtype=np.float64).reshape(-1, 2)
    if desc is None or len(work_pts) == 0:
        empty.rejected = rejected
        return empty
    sx = size[0] / grid.width
    sy = size[1] / grid.height
    full = np.empty_like(work_pts)
    full[:, 0] = (work_pts[:, 0] + 0.5) / sx - 0.5
    full[:, 1] = (work_pts[:, 1] + 0.5) / sy - 0.5
    return Features(
        points=full,
        descriptors=desc,
        norm=norm,
        work_scale=work_scale,
        detected=detected,
        rejected=rejected,
    )
