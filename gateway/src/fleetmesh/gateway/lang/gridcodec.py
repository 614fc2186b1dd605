"""Robots' maps, from a vendor document into an :class:`~fleetmesh.schemas.OccupancyGrid`.

Shared by every connector whose robots serve maps (the ``map:`` sections). A map
document is JSON; the ``fields`` mapping (the gateway's mapping language) picks
out of it::

    fields:
      data: map                                   # base64 PNG/PGM text, or a JSON array of cells
      resolution: resolution                      # metres per cell
      origin.x: origin_x                          # pose of the bottom-left cell's outer corner
      origin.y: origin_y
      origin.theta: {path: origin_theta, unit: deg}
      map_id: {path: guid, optional: true}        # when the document names its map
      stamp: {path: updated, optional: true}      # the map's own update stamp, if any
      width: {path: width, optional: true}        # checked against the image, or shapes a flat array
      height: {path: height, optional: true}

Images are read as ROS ``map_server``/nav2 read them (``image`` options: mode
trinary/scale/raw, negate, occupied_thresh, free_thresh); image row 0 is the
top of the map. A cell array holds ROS values (-1 unknown, 0 free, 100
occupied), flat (with width and height) or as a list of rows; ``rows`` says
whether its first row is the bottom (``bottom_up``, the ROS order) or the top.

Nothing a document holds raises anything but :class:`MapError`, whose
``category`` is the counter key of the rejection.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import warnings
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from PIL import Image
from pydantic import Field, field_validator, model_validator

from fleetmesh.gateway.configmodels import StrictModel
from fleetmesh.gateway.lang.mapping import (
    CompiledMapping,
    MappingError,
    MappingSpec,
    compile_mapping,
)
from fleetmesh.schemas import OccupancyGrid, Pose

__all__ = [
    "GRID_TARGETS",
    "GridDecoder",
    "GridFormat",
    "ImageOptions",
    "MapError",
    "image_cells",
]

GRID_TARGETS = frozenset(
    {"data", "resolution", "origin.x", "origin.y", "origin.theta", "map_id", "stamp", "width", "height"}
)
"""The fields a map's ``fields`` mapping may fill."""

MAX_PIXELS = 25_000_000
"""Default cap on a decoded map's cells (5000 x 5000)."""

# Our own cap (max_pixels) is checked on the image header before anything is decoded; Pillow's
# process-wide bomb warning would only repeat it for images we refuse anyway.
warnings.simplefilter("ignore", Image.DecompressionBombWarning)


class MapError(ValueError):
    """A map document that cannot become a grid; ``category`` is the rejection's counter key."""

    def __init__(self, category: str, message: str):
        super().__init__(message)
        self.category = category


class ImageOptions(StrictModel):
    """How image pixels become cells, as in a ROS ``map_server`` YAML."""

    mode: Literal["trinary", "scale", "raw"] = Field(
        "trinary",
        description="trinary: free/occupied/unknown; scale: grey levels between the thresholds "
        "become probabilities; raw: the grey value is the cell (above 100: unknown).",
    )
    negate: bool = Field(False, description="White is occupied instead of free.")
    occupied_thresh: float = Field(0.65, ge=0, le=1, description="Occupancy above this is occupied.")
    free_thresh: float = Field(
        0.196, ge=0, le=1, description="Occupancy below this is free (map_saver's 0.196 keeps its grey 205 unknown)."
    )

    @model_validator(mode="after")
    def _ordered(self) -> ImageOptions:
        if self.free_thresh > self.occupied_thresh:
            raise ValueError("free_thresh must not exceed occupied_thresh")
        return self


class GridFormat(StrictModel):
    """Where a map document holds its grid and how the grid is encoded (base of every ``map:`` section)."""

    fields: MappingSpec = Field(
        ...,
        description="Mapping of the map document: data, resolution, origin.x/y/theta, and optionally "
        "map_id, stamp, width, height.",
    )
    format: Literal["auto", "image", "cells"] = Field(
        "auto", description="image: base64 PNG or PGM; cells: a JSON array; auto: by the value's type."
    )
    rows: Literal["bottom_up", "top_down"] = Field(
        "bottom_up", description="Order of a cell array's rows: bottom_up (ROS) or top_down (image order)."
    )
    image: ImageOptions = Field(default_factory=ImageOptions, description="How image pixels become cells.")
    max_pixels: int = Field(MAX_PIXELS, ge=1, le=400_000_000, description="Larger maps are rejected, cells.")

    @field_validator("fields")
    @classmethod
    def _targets(cls, value: MappingSpec) -> MappingSpec:
        unknown = sorted(set(value.root) - GRID_TARGETS)
        if unknown:
            raise ValueError(f"unknown map field {unknown[0]!r}; known: {', '.join(sorted(GRID_TARGETS))}")
        for need in ("data", "resolution"):
            if need not in value.root:
                raise ValueError(f"the map's fields need {need!r}")
        return value


# --------------------------------------------------------------------------- images


def _pixels(img: Image.Image) -> np.ndarray:
    """The image as uint8 (H, W) or (H, W, C), channels as stored (grey, grey+alpha, RGB, RGBA)."""
    mode = img.mode
    if mode == "1":
        img, mode = img.convert("L"), "L"
    elif mode == "P":
        mode = "RGBA" if "transparency" in img.info else "RGB"
        img = img.convert(mode)
    if mode in ("L", "LA", "RGB", "RGBA"):
        return np.asarray(img, dtype=np.uint8)
    if mode.startswith("I"):  # 16-bit grey (PNG, PGM with maxval > 255): scaled to 8 bits as map_server's SDL
        wide = np.asarray(img).astype(np.int64)
        return (np.clip(wide, 0, 65535) * 255 // 65535).astype(np.uint8)
    raise MapError("map_image", f"unsupported image mode {mode}")


def image_cells(pixels: np.ndarray, opts: ImageOptions) -> np.ndarray:
    """int8 cells (image row order) of uint8 ``pixels``, as nav2's map_server reads an image.

    The colour channels only count (ROS 1 averaged alpha in too, which turns every opaque
    unknown pixel free: (3*205 + 255)/4 = 217.5); in ``scale`` mode a pixel that is not fully
    opaque and lies between the thresholds is unknown. The rule is evaluated once per possible
    channel sum (a lookup table), never on float images: a 6000x6000 map costs its int8 cells
    and a uint16 sum, not 600 MB of float64. mapmerge's map files are read by this too.
    """
    alpha = None
    if pixels.ndim == 2:
        total, colours = pixels, 1
    else:
        channels = pixels.shape[2]
        has_alpha = channels in (2, 4)
        colours = channels - 1 if has_alpha else channels
        total = pixels[:, :, 0].astype(np.uint16)
        for c in range(1, colours):
            total += pixels[:, :, c]
        alpha = pixels[:, :, channels - 1] if has_alpha else None
    avg = np.arange(255 * colours + 1, dtype=np.float64) / colours
    if opts.negate:
        avg = 255.0 - avg
    if opts.mode == "raw":
        raw = np.floor(avg).astype(np.int16)
        # values are used as they are; above 100 they are no occupancy: unknown (255 is -1 in ROS)
        return np.where(raw <= 100, raw, -1).astype(np.int8)[total]
    occ = (255.0 - avg) / 255.0
    lut = np.full(avg.shape, -1, dtype=np.int8)
    occupied = occ > opts.occupied_thresh
    free = occ < opts.free_thresh
    lut[occupied] = 100
    lut[free & ~occupied] = 0
    middle = ~occupied & ~free
    if opts.mode == "scale":
        span = opts.occupied_thresh - opts.free_thresh
        ratio = (occ - opts.free_thresh) / span if span > 0 else np.zeros_like(occ)
        lut[middle] = (1.0 + 98.0 * ratio[middle]).astype(np.int8)
    cells = lut[total]
    if opts.mode == "scale" and alpha is not None:
        cells[middle[total] & (alpha != 255)] = -1
    return cells


def _b64(text: str) -> bytes:
    if text.startswith("data:"):  # a data URI: data:image/png;base64,....
        text = text.partition(",")[2]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise MapError("map_base64", f"the map data is not base64: {exc}") from None


def _decode_image(text: str, opts: ImageOptions, max_pixels: int) -> np.ndarray:
    raw = _b64(text)
    try:
        with Image.open(io.BytesIO(raw), formats=("PNG", "PPM")) as img:
            w, h = img.size
            if w * h > max_pixels:
                raise MapError("map_too_large", f"a {w}x{h} image is over the {max_pixels}-cell limit")
            if w == 0 or h == 0:
                raise MapError("map_image", f"an empty {w}x{h} image")
            img.load()
            pixels = _pixels(img)
    except MapError:
        raise
    except Image.DecompressionBombError as exc:
        raise MapError("map_too_large", str(exc)) from None
    except Exception as exc:  # Pillow raises what its decoders raise (OSError, SyntaxError, ValueError...)
        raise MapError("map_image", f"not a PNG or PGM image: {type(exc).__name__}: {exc}"[:300]) from None
    return np.ascontiguousarray(np.flipud(image_cells(pixels, opts)))


def _decode_cells(data: list[Any], width: int | None, height: int | None, rows: str, max_pixels: int) -> np.ndarray:
    nested = bool(data) and isinstance(data[0], list)
    n = len(data) * (len(data[0]) if nested else 1)
    if n > max_pixels:
        raise MapError("map_too_large", f"{n} cells are over the {max_pixels}-cell limit")
    try:
        arr = np.array(data)
    except (ValueError, TypeError, OverflowError) as exc:
        raise MapError("map_cells", f"the cells are not a rectangular array of integers: {exc}"[:300]) from None
    if arr.dtype.kind not in "iu" or arr.size == 0:
        raise MapError(
            "map_cells", f"the cells must be integers -1..100 (got {arr.dtype.name} values)" if arr.size else "no cells"
        )
    if arr.ndim == 1:
        if width is None or height is None:
            raise MapError("map_size", "a flat cell array needs width and height")
        if arr.size != width * height:
            raise MapError("map_size", f"{arr.size} cells for a {width}x{height} grid")
        arr = arr.reshape(height, width)
    elif arr.ndim != 2:
        raise MapError("map_cells", f"the cells must be a flat array or a list of rows, not {arr.ndim}-D")
    if arr.min() < -1 or arr.max() > 100:
        raise MapError("map_cells", f"cell values must lie in -1..100 (got {arr.min()}..{arr.max()})")
    if rows == "top_down":
        arr = np.flipud(arr)
    return np.ascontiguousarray(arr.astype(np.int8))


# --------------------------------------------------------------------------- the decoder


def _number(fields: Mapping[str, Any], key: str, default: float | None = None) -> float:
    value = fields.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise MapError("map_fields", f"{key} must be a number, got {value!r}"[:200])
    try:
        number = float(value)
    except ValueError:
        raise MapError("map_fields", f"{key} must be a number, got {value!r}"[:200]) from None
    except OverflowError:  # an integer past the largest float
        number = math.inf
    if not math.isfinite(number):
        raise MapError("map_fields", f"{key} must be finite, got {value!r}"[:200])
    return number


def _size(fields: Mapping[str, Any], key: str) -> int | None:
    if fields.get(key) is None:
        return None
    value = _number(fields, key)
    if not value.is_integer() or value < 1:
        raise MapError("map_fields", f"{key} must be a positive whole number, got {fields[key]!r}"[:200])
    return int(value)


class GridDecoder:
    """A ``map:`` section's :class:`GridFormat`, compiled once: documents in, OccupancyGrids out."""

    def __init__(self, spec: GridFormat):
        self.spec = spec
        self._fields: CompiledMapping = compile_mapping(spec.fields)

    def fields(self, doc: Any, ctx: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The mapped fields of ``doc`` (still encoded); :class:`MapError` when they do not map."""
        try:
            out = self._fields(doc, ctx)
        except MappingError as exc:
            raise MapError("map_fields", str(exc)) from None
        except Exception as exc:  # a path into a value that no mapping expects
            raise MapError("map_fields", f"{type(exc).__name__}: {exc}"[:300]) from None
        origin = out.pop("origin", None) or {}
        for k in ("x", "y", "theta"):
            if k in origin:
                out[f"origin.{k}"] = origin[k]
        return out

    def decode(self, fields: Mapping[str, Any], *, map_id: str, robot_id: str, fleet: str) -> OccupancyGrid:
        """The grid the mapped ``fields`` describe; :class:`MapError` (with its category) when they don't."""
        spec = self.spec
        resolution = _number(fields, "resolution")
        if resolution <= 0:
            raise MapError("map_fields", f"resolution must be positive, got {fields['resolution']!r}")
        origin = Pose(
            x=_number(fields, "origin.x", 0.0),
            y=_number(fields, "origin.y", 0.0),
            theta=_number(fields, "origin.theta", 0.0),
        )
        width, height = _size(fields, "width"), _size(fields, "height")
        data = fields.get("data")
        kind = spec.format
        if kind == "auto":
            kind = "image" if isinstance(data, str) else "cells"
        if kind == "image":
            if not isinstance(data, str):
                raise MapError("map_image", f"the map data must be base64 text, got {type(data).__name__}")
            cells = _decode_image(data, spec.image, spec.max_pixels)
        else:
            if not isinstance(data, list):
                raise MapError("map_cells", f"the map data must be an array of cells, got {type(data).__name__}")
            cells = _decode_cells(data, width, height, spec.rows, spec.max_pixels)
        h, w = cells.shape
        if (width is not None and width != w) or (height is not None and height != h):
            raise MapError("map_size", f"the map says {width}x{height} cells but holds {w}x{h}")
        return OccupancyGrid.from_cells(
            cells.tobytes(),
            map_id=map_id[:200],
            robot_id=robot_id,
            fleet=fleet,
            resolution=resolution,
            origin=origin,
            width=w,
            height=h,
        )
