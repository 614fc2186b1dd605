"""Occupancy grids: the in-memory model, ROS ``map_server`` files and the bus message.

:class:`GridMap` stores cells in the IMAGE convention (row 0 is the top row, the
highest y, exactly as in the PGM/PNG file); the bus's
:class:`~fleetmesh.schemas.OccupancyGrid` uses the ROS convention (row 0 is the
lowest y) and :func:`to_occupancy_grid` / :func:`from_occupancy_grid` flip rows.

Pixel coordinates used throughout the package are OpenCV's: ``x`` is the column,
``y`` the row, and integer coordinates are cell *centres*. The world position
of pixel ``(x, y)`` of a map ``H`` rows high is::

    local = ((x + 0.5) * resolution, (H - y - 0.5) * resolution)
    world = origin_xy + R(origin_yaw) @ local

i.e. ``origin`` is the pose of the outer corner of the bottom-left cell, and the
grid is rotated by ``origin_yaw`` about it (the ``nav_msgs/OccupancyGrid``
semantics; ``map_server`` puts the YAML's yaw there).
"""

from __future__ import annotations

import hashlib
import math
import os
import stat
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml
from PIL import Image

from fleetmesh.gateway.sdk import ImageOptions, image_cells
from fleetmesh.mapmerge.errors import InvalidMapError, MapFileError

__all__ = [
    "FREE",
    "FREE_MAX",
    "OCCUPIED",
    "OCCUPIED_MIN",
    "UNKNOWN",
    "GridMap",
    "coarsened",
    "from_occupancy_grid",
    "image_path_of",
    "load_map",
    "map_image",
    "save_map",
    "to_occupancy_grid",
]

UNKNOWN = -1
FREE = 0
OCCUPIED = 100
#: Cells at or above this value count as occupied (map_saver's default 0.65).
OCCUPIED_MIN = 65
#: Cells at or below this value (and >= 0) count as free (map_saver's default 0.25).
FREE_MAX = 25

_MODES = ("trinary", "scale", "raw")

#: Cell sizes an input map may declare (m per cell; :func:`declared_fault`). Merging maps of
#: different sizes resamples the finer one to the coarser: at 1e-9 m that asked OpenCV for
#: petabytes, at 1000 m it never finished.
MIN_RESOLUTION = 1e-3
MAX_RESOLUTION = 10.0
#: How far from 0 an input map's origin may lie (m), and its yaw (rad): beyond, the report's
#: world poses overflowed to inf and nan.
MAX_ORIGIN_M = 1e7
MAX_ORIGIN_YAW = 1e3

_SAVE_THRESHOLDS = (0.65, 0.196)
"""(occupied, free) thresholds written with saved maps (map_saver's)."""


@dataclass(eq=False)
class GridMap:
    """An occupancy grid in the image convention.

    Attributes:
        cells: int8 array of shape (H, W); row 0 is the TOP row (max y), as in the
            PGM. -1 unknown, 0 free, 100 occupied, 1..99 occupancy probability in
            percent.
        resolution: metres per cell.
        origin: (x, y, yaw) of the bottom-left cell's outer corner, as map_server.
        name: a label (file stem, robot id...); not part of the content hash.
    """

    cells: np.ndarray
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""
    _hash: str | None = field(default=None, init=False, repr=False, compare=False)
    _known: int | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        cells = np.asarray(self.cells)
        if cells.ndim != 2 or cells.shape[0] == 0 or cells.shape[1] == 0:
            raise InvalidMapError(f"map {self.name!r}: cells must be a non-empty 2-D array, got shape {cells.shape}")
        if cells.dtype != np.int8:
            if not np.issubdtype(cells.dtype, np.integer):
                raise InvalidMapError(f"map {self.name!r}: cells must be integers, got {cells.dtype}")
            if cells.min() < -1 or cells.max() > 100:
                raise InvalidMapError(f"map {self.name!r}: cell values must lie in -1..100")
            cells = cells.astype(np.int8)
        elif cells.min() < -1 or cells.max() > 100:
            raise InvalidMapError(f"map {self.name!r}: cell values must lie in -1..100")
        self.cells = np.ascontiguousarray(cells)
        res = float(self.resolution)
        if not math.isfinite(res) or res <= 0:
            raise InvalidMapError(f"map {self.name!r}: resolution must be a positive number, got {self.resolution!r}")
        self.resolution = res
        if len(self.origin) != 3 or not all(math.isfinite(float(v)) for v in self.origin):
            raise InvalidMapError(f"map {self.name!r}: origin must be three finite numbers (x, y, yaw)")
        self.origin = (float(self.origin[0]), float(self.origin[1]), float(self.origin[2]))

    @property
    def height(self) -> int:
        """Rows (cells along y)."""
        return int(self.cells.shape[0])

    @property
    def width(self) -> int:
        """Columns (cells along x)."""
        return int(self.cells.shape[1])

    def occupied_mask(self) -> np.ndarray:
        """Boolean mask of cells that count as occupied (value >= 65)."""
        return self.cells >= OCCUPIED_MIN

    def free_mask(self) -> np.ndarray:
        """Boolean mask of cells that count as free (0 <= value <= 25)."""
        return (self.cells >= 0) & (self.cells <= FREE_MAX)

    def known_mask(self) -> np.ndarray:
        """Boolean mask of cells that are not unknown (-1)."""
        return self.cells >= 0

    def known_cells(self) -> int:
        """How many cells are known (counted once: cells are not changed after construction)."""
        if self._known is None:
            self._known = int(self.cells.size - np.count_nonzero(self.cells.view(np.uint8) == 255))
        return self._known

    def content_hash(self) -> str:
        """SHA-1 of the cells, shape and resolution (not name or origin)."""
        if self._hash is None:
            h = hashlib.sha1()
            h.update(f"{self.cells.shape}|{self.resolution!r}|".encode())
            h.update(self.cells.tobytes())
            self._hash = h.hexdigest()
        return self._hash

    def world_from_pixel(self) -> np.ndarray:
        """The 3x3 affine matrix taking pixel coords (x=col, y=row) to world metres."""
        r = self.resolution
        local = np.array([[r, 0.0, 0.5 * r], [0.0, -r, (self.height - 0.5) * r], [0.0, 0.0, 1.0]])
        x, y, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])
        return world @ local

    def pixel_to_world(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 2) pixel coordinates (x=col, y=row) to (N, 2) world coordinates."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        m = self.world_from_pixel()
        return pts @ m[:2, :2].T + m[:2, 2]

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 2) world coordinates to (N, 2) pixel coordinates (x=col, y=row)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        m = np.linalg.inv(self.world_from_pixel())
        return pts @ m[:2, :2].T + m[:2, 2]


def declared_fault(grid: GridMap) -> str | None:
    """Why ``grid``'s declared resolution or origin is outside what merging takes
    (:data:`MIN_RESOLUTION` .. :data:`MAX_RESOLUTION`, :data:`MAX_ORIGIN_M`, :data:`MAX_ORIGIN_YAW`),
    or None. (A GridMap itself only needs them finite: the merger's coarse grids go far coarser.)"""
    if not MIN_RESOLUTION <= grid.resolution <= MAX_RESOLUTION:
        return f"its resolution, {grid.resolution:g} m per cell, is outside {MIN_RESOLUTION:g}..{MAX_RESOLUTION:g}"
    x, y, yaw = grid.origin
    if max(abs(x), abs(y)) > MAX_ORIGIN_M or abs(yaw) > MAX_ORIGIN_YAW:
        return f"its origin {x:g}, {y:g}, {yaw:g} is beyond {MAX_ORIGIN_M:g} m of 0 or {MAX_ORIGIN_YAW:g} rad"
    return None


# --------------------------------------------------------------------------- files


def _yaml_float(doc: dict[str, Any], key: str, default: float | None, path: Path) -> float:
    if key not in doc:
        if default is None:
            raise MapFileError(path, f"missing required key {key!r}")
        return default
    try:
        value = float(doc[key])
    except (TypeError, ValueError, OverflowError):
        raise MapFileError(path, f"{key!r} must be a number, got {repr(doc[key])[:60]}") from None
    if not math.isfinite(value):
        raise MapFileError(path, f"{key!r} must be finite, got {doc[key]!r}")
    return value


#: The largest map image :func:`load_map` decodes, in cells (10000 x 10000: a pair of 6000 x 6000
#: maps merges at about 0.65 GB); checked on the image's header, before anything is decoded.
MAX_IMAGE_CELLS = 100_000_000
#: ... and the largest image file it reads (four bytes per cell of the largest image: RGBA,
#: uncompressed), and the largest map YAML (a map's YAML is a few hundred bytes).
MAX_IMAGE_BYTES = 4 * MAX_IMAGE_CELLS
MAX_YAML_BYTES = 1 << 20


def _check_image_size(path: Path) -> None:
    """Refuse an image over :data:`MAX_IMAGE_CELLS` from its header (Pillow reads only that);
    a format Pillow does not know is left to OpenCV (whose own pixel cap then applies)."""
    limit = f"the {MAX_IMAGE_CELLS:,}-cell limit"
    try:
        with warnings.catch_warnings():  # Pillow's bomb warning: ours is the bound that applies
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                width, height = img.size
    except Image.DecompressionBombError as exc:  # Pillow's own bound, far above ours
        raise MapFileError(path, f"the image is over {limit} ({exc})") from None
    except Exception:  # not a format Pillow knows, or not an image at all: cv2.imdecode decides
        return
    if width * height > MAX_IMAGE_CELLS:
        raise MapFileError(path, f"the {width}x{height} image is over {limit}")


def _regular_file(path: Path, what: str, max_bytes: int) -> None:
    """Refuse ``path`` unless it is a regular file of at most ``max_bytes``: a directory, a device
    (``/dev/zero`` reads forever) or a FIFO (blocks until a writer comes) is never a map's file."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise MapFileError(path, f"{what} not found") from None
    except OSError as exc:
        raise MapFileError(path, f"cannot read the {what}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise MapFileError(path, f"the {what} is not a regular file")
    if st.st_size > max_bytes:
        raise MapFileError(path, f"the {what} is {st.st_size:,} bytes, over the {max_bytes:,}-byte limit")


def _yaml_text(path: Path) -> str:
    """A map YAML's text, or :class:`MapFileError` saying why it cannot be read."""
    _regular_file(path, "map YAML", MAX_YAML_BYTES)
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFileError(path, f"cannot read map YAML: {exc}") from None


def _read_image(path: Path) -> np.ndarray:
    _regular_file(path, "image file", MAX_IMAGE_BYTES)
    _check_image_size(path)
    data = np.fromfile(str(path), dtype=np.uint8)
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except cv2.error as exc:  # e.g. a header OpenCV refuses (its pixel cap), a truncated stream
        raise MapFileError(path, f"not a readable image: {str(exc).strip().splitlines()[-1][:200]}") from None
    if img is None:
        raise MapFileError(path, "not a readable image (PGM, PNG or another format OpenCV reads)")
    if img.dtype == np.uint16:
        img = (img.astype(np.uint32) * 255 // 65535).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise MapFileError(path, f"unsupported image depth {img.dtype}")
    return img


def image_path_of(yaml_path: str | Path, image: str | None = None) -> Path:
    """The image file a map YAML names (``image`` relative to the YAML's folder).

    With ``image`` None the YAML is read for it; a YAML that cannot be read gives
    the path of an image beside it named after the YAML (``<stem>.pgm``).
    """
    path = Path(yaml_path)
    if image is None:
        try:
            doc = yaml.safe_load(_yaml_text(path))
            image = doc.get("image") if isinstance(doc, dict) else None
        except (MapFileError, yaml.YAMLError):
            image = None
        if not isinstance(image, str) or not image or "\0" in image:
            return path.with_suffix(".pgm") if path.name else path
    image_path = Path(image)
    return image_path if image_path.is_absolute() else path.parent / image_path


def load_map(yaml_path: str | Path) -> GridMap:
    """Load a ROS ``map_server`` map (YAML beside a PGM/PNG image).

    Follows the YAML as map_server does: ``image`` (relative to the YAML),
    ``resolution``, ``origin`` (x, y, yaw), ``negate``, ``occupied_thresh``,
    ``free_thresh`` and ``mode`` (trinary, scale or raw; default trinary).
    Colour images are averaged over their colour channels (alpha is not averaged
    in, as in nav2), and in scale mode a pixel that is not fully opaque is unknown.
    Thresholds outside 0..1, or ``occupied_thresh`` not above ``free_thresh``, are
    refused. Raw mode takes the grey value as the
    cell (values above 100 become unknown). Scale mode maps grey levels between the
    thresholds to ``1 + 98 * ratio`` (ROS 1's rule).

    Raises:
        MapFileError: the YAML or its image is missing or malformed (the message
            names the file).
    """
    path = Path(yaml_path)
    text = _yaml_text(path)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MapFileError(path, f"invalid YAML: {' '.join(str(exc).split())}") from None  # on one line
    if not isinstance(doc, dict):
        raise MapFileError(path, "a map YAML must be a mapping with at least image, resolution and origin")
    image = doc.get("image")
    if not isinstance(image, str) or not image:
        raise MapFileError(path, "missing required key 'image'")
    if "\0" in image:
        raise MapFileError(path, "'image' holds a NUL byte: no file has such a name")
    resolution = _yaml_float(doc, "resolution", None, path)
    if resolution <= 0:
        raise MapFileError(path, f"'resolution' must be positive, got {resolution}")
    origin = doc.get("origin")
    if not isinstance(origin, list | tuple) or len(origin) not in (2, 3):
        raise MapFileError(path, f"'origin' must be [x, y, yaw], got {origin!r}")
    try:
        ox, oy = float(origin[0]), float(origin[1])
        oyaw = float(origin[2]) if len(origin) == 3 else 0.0
    except (TypeError, ValueError, OverflowError):
        raise MapFileError(path, f"'origin' must hold numbers, got {repr(origin)[:80]}") from None
    if not all(math.isfinite(v) for v in (ox, oy, oyaw)):
        raise MapFileError(path, f"'origin' must hold finite numbers, got {repr(origin)[:80]}")
    occupied_thresh = _yaml_float(doc, "occupied_thresh", 0.65, path)
    free_thresh = _yaml_float(doc, "free_thresh", 0.196, path)
    if not (0.0 <= free_thresh <= 1.0 and 0.0 <= occupied_thresh <= 1.0):
        raise MapFileError(
            path, f"'free_thresh' and 'occupied_thresh' must lie in 0..1, got {free_thresh} and {occupied_thresh}"
        )
    if occupied_thresh <= free_thresh:
        # map_server would read every pixel as occupied or free with no unknown in between (or
        # both at once): a swapped pair, never a map anyone meant
        raise MapFileError(
            path, f"'occupied_thresh' ({occupied_thresh}) must be greater than 'free_thresh' ({free_thresh})"
        )
    mode = str(doc.get("mode", "trinary")).strip().lower()
    if mode not in _MODES:
        raise MapFileError(path, f"'mode' must be one of {', '.join(_MODES)}, got {doc.get('mode')!r}")
    negate_raw = doc.get("negate", 0)
    if isinstance(negate_raw, bool):
        negate = negate_raw
    elif isinstance(negate_raw, int | float):
        negate = bool(negate_raw)
    elif isinstance(negate_raw, str) and negate_raw.strip().lower() in ("0", "1", "true", "false"):
        negate = negate_raw.strip().lower() in ("1", "true")
    else:
        raise MapFileError(path, f"'negate' must be 0 or 1, got {negate_raw!r}")

    img = _read_image(image_path_of(path, image))
    opts = ImageOptions.model_validate(
        {"mode": mode, "negate": negate, "occupied_thresh": occupied_thresh, "free_thresh": free_thresh}
    )  # (checked above, with the file named)
    cells = image_cells(img, opts)
    grid = GridMap(cells=cells, resolution=resolution, origin=(ox, oy, oyaw), name=path.stem)
    if (fault := declared_fault(grid)) is not None:
        raise MapFileError(path, fault)
    return grid


def coarsened(grid: GridMap, resolution: float) -> tuple[GridMap, np.ndarray]:
    """``grid`` resampled to the coarser ``resolution``, and the 2x3 pixel transform into it.

    Every coarse cell takes the most telling value of the fine cells it covers
    (occupied over any probability over free over unknown), so one-cell walls
    survive. The transform maps pixel coords (x, y) of ``grid`` to pixel coords of
    the result: ``x' = (x + 0.5) / k - 0.5`` with ``k = resolution / grid.resolution``.
    The origin is moved so every coarse cell keeps its world position. A
    ``resolution`` not coarser than the grid's returns the grid itself.
    """
    k = float(resolution) / grid.resolution
    if not math.isfinite(k) or k <= 1.0 + 1e-9:
        return grid, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    h, w = grid.height, grid.width
    hc, wc = max(1, math.ceil(h / k)), max(1, math.ceil(w / k))
    n = math.ceil(k)
    code = (grid.cells.astype(np.int16) + 1).astype(np.uint8)  # 0 unknown, 1 free .. 101 occupied
    padded = cv2.copyMakeBorder(code, 0, n, 0, n, cv2.BORDER_CONSTANT, value=0)
    # max over the n x n window whose top-left corner is the sampled cell
    big = cv2.dilate(padded, np.ones((n, n), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    ys = np.floor(np.arange(hc) * k).astype(np.int64)
    xs = np.floor(np.arange(wc) * k).astype(np.int64)
    cells = (big[np.ix_(ys, xs)].astype(np.int16) - 1).astype(np.int8)
    ox, oy, yaw = grid.origin
    drop = (hc * k - h) * grid.resolution  # the coarse grid reaches this far below the fine one
    origin = (ox + math.sin(yaw) * drop, oy - math.cos(yaw) * drop, yaw)
    out = GridMap(cells=cells, resolution=float(resolution), origin=origin, name=grid.name)
    to = np.array([[1.0 / k, 0.0, 0.5 / k - 0.5], [0.0, 1.0 / k, 0.5 / k - 0.5]])
    return out, to


def map_image(grid: GridMap, mode: Literal["trinary", "scale"] = "trinary") -> np.ndarray:
    """The map_server image of ``grid`` (row 0 at the top, as written to disk).

    Trinary mode: 254 free (<= 25), 0 occupied (>= 65) and 205 otherwise, with
    thresholds 0.65/0.196 (map_saver's); one channel. Scale mode keeps
    probabilities as grey levels and marks unknown cells transparent (BGRA).
    """
    occupied_thresh, free_thresh = _SAVE_THRESHOLDS
    cells = grid.cells
    if mode == "trinary":
        img: np.ndarray = np.full(cells.shape, 205, dtype=np.uint8)
        img[(cells >= 0) & (cells <= FREE_MAX)] = 254
        img[cells >= OCCUPIED_MIN] = 0
    elif mode == "scale":
        occ = np.where(
            cells < 0,
            (occupied_thresh + free_thresh) / 2.0,  # mid grey and transparent: unknown to map_server
            np.where(
                cells == 0,
                0.0,
                np.where(
                    cells >= 100,
                    1.0,
                    free_thresh + (cells.astype(np.float64) - 1.0) / 98.0 * (occupied_thresh - free_thresh),
                ),
            ),
        )
        grey = np.clip(np.rint(255.0 - occ * 255.0), 0, 255).astype(np.uint8)
        # grey levels at the exact thresholds would round to the wrong side; nudge them inwards
        mid = cells != 0
        lo = math.floor(255.0 - occupied_thresh * 255.0) + 1
        hi = math.ceil(255.0 - free_thresh * 255.0) - 1
        mid &= cells < 100
        grey[mid] = np.clip(grey[mid], lo, hi)
        alpha = np.where(cells < 0, 0, 255).astype(np.uint8)
        img = cv2.merge([grey, grey, grey, alpha])
    else:
        raise InvalidMapError(f"mode must be 'trinary' or 'scale', got {mode!r}")
    return img


def save_map(
    grid: GridMap,
    yaml_path: str | Path,
    image_format: Literal["pgm", "png"] = "pgm",
    mode: Literal["trinary", "scale"] = "trinary",
) -> Path:
    """Write ``grid`` as a map_server map: ``yaml_path`` plus an image beside it.

    The image is named after the YAML (``<stem>.pgm`` or ``<stem>.png``); see
    :func:`map_image` for the grey levels. Returns the YAML's path. Both files are written
    beside their targets first and then renamed over them, so a full disk or any other failure
    leaves no half-written map and an earlier map whole; a target that exists as something other
    than a regular file (``/dev/full``, a folder) is refused, never replaced.
    """
    path = Path(yaml_path)
    if image_format not in ("pgm", "png"):
        raise InvalidMapError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    if mode == "scale" and image_format != "png":
        raise InvalidMapError("scale mode needs an alpha channel for unknown cells: use image_format='png'")
    occupied_thresh, free_thresh = _SAVE_THRESHOLDS
    img = map_image(grid, mode)
    image_path = path.with_suffix(f".{image_format}")
    for target in (path, image_path):
        if target.exists() and not target.is_file():
            raise MapFileError(target, "exists and is not a regular file: not replaced")
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(f".{image_format}", img)
    if not ok:
        raise MapFileError(image_path, "OpenCV could not encode the image")
    x, y, yaw = grid.origin
    doc = {
        "image": image_path.name,
        "mode": mode,
        "resolution": float(grid.resolution),
        "origin": [float(x), float(y), float(yaw)],
        "negate": 0,
        "occupied_thresh": occupied_thresh,
        "free_thresh": free_thresh,
    }
    staged = [(image_path, buf.tobytes()), (path, yaml.safe_dump(doc, sort_keys=False).encode("utf-8"))]
    temps = [target.with_name(f".{target.name}.{os.getpid()}.tmp") for target, _ in staged]
    try:
        for tmp, (_, data) in zip(temps, staged, strict=True):
            tmp.write_bytes(data)
        for tmp, (target, _) in zip(temps, staged, strict=True):
            os.replace(tmp, target)
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
    return path


# --------------------------------------------------------------------------- bus


def to_occupancy_grid(
    grid: GridMap, map_id: str | None = None, robot_id: str | None = None, fleet: str | None = None
) -> Any:
    """Convert to a bus :class:`fleetmesh.schemas.OccupancyGrid` (rows flipped to ROS order).

    ``map_id`` defaults to the grid's name (or ``"map"``).
    """
    from fleetmesh.schemas import OccupancyGrid, Pose

    ros = np.ascontiguousarray(np.flipud(grid.cells))
    x, y, yaw = grid.origin
    return OccupancyGrid.from_cells(
        ros.tobytes(),
        map_id=map_id or grid.name or "map",
        robot_id=robot_id,
        fleet=fleet,
        resolution=grid.resolution,
        origin=Pose(x=x, y=y, theta=yaw),
        width=grid.width,
        height=grid.height,
    )


def from_occupancy_grid(msg: Any) -> GridMap:
    """Convert a bus :class:`fleetmesh.schemas.OccupancyGrid` to a :class:`GridMap`.

    Raises:
        InvalidMapError: the message's data does not decode to width x height cells.
    """
    try:
        raw = msg.cells()
    except ValueError as exc:  # it names the grid
        raise InvalidMapError(str(exc)) from exc
    if msg.width == 0 or msg.height == 0:
        raise InvalidMapError(f"occupancy grid {msg.map_id!r} is empty")
    cells = np.frombuffer(raw, dtype=np.int8).reshape(msg.height, msg.width)
    cells = np.ascontiguousarray(np.flipud(cells))
    cells = np.where((cells < -1), np.int8(-1), cells).astype(np.int8)  # ROS treats any negative as unknown
    cells = np.minimum(cells, np.int8(100))
    origin = (msg.origin.x, msg.origin.y, msg.origin.theta)
    return GridMap(cells=cells, resolution=msg.resolution, origin=origin, name=msg.map_id)
