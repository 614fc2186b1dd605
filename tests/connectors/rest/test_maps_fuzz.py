"""Property-based fuzzing of the map decoding every ``map:`` section uses (fleetmesh.gateway.lang.gridcodec):
any document, any bytes inside its base64, mutated PNGs and PGMs, any cell arrays. Each either becomes a
grid whose cells are valid, or is one MapError with a known category; nothing else is raised. And what a
robot encodes (map_saver's grey levels as PNG or PGM, or cell arrays in either row order) decodes exactly.

``--hypothesis-profile=slow`` runs 10,000 inputs per property (see this folder's conftest)."""

from __future__ import annotations

import base64
import io
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from fleetmesh.gateway.lang.gridcodec import GridDecoder, GridFormat, MapError
from fleetmesh.gateway.testing import hostile_json, hostile_scalars

CATEGORIES = {"map_fields", "map_base64", "map_image", "map_too_large", "map_size", "map_cells"}
FIELDS = {
    "data": "map",
    "resolution": "resolution",
    "origin.x": {"path": "origin_x", "optional": True},
    "origin.y": {"path": "origin_y", "optional": True},
    "origin.theta": {"path": "origin_theta", "optional": True},
    "width": {"path": "width", "optional": True},
    "height": {"path": "height", "optional": True},
    "map_id": {"path": "guid", "optional": True},
}


def _image(cells: np.ndarray, fmt: str, mode: str = "L") -> bytes:
    """``cells`` (ROS order) as map_saver writes them: 254 free, 0 occupied, 205 unknown; row 0 the top."""
    img = np.full(cells.shape, 205, np.uint8)
    img[cells == 0] = 254
    img[cells == 100] = 0
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(np.flipud(img))).convert(mode).save(out, fmt)
    return out.getvalue()


cell_grids = st.tuples(st.integers(1, 24), st.integers(1, 24), st.integers(0, 2**32 - 1)).map(
    lambda t: np.random.default_rng(t[2]).choice(np.array([-1, 0, 100], np.int8), size=(t[0], t[1]))
)
valid_images = st.tuples(cell_grids, st.sampled_from(["PNG", "PPM"])).map(lambda t: _image(*t))


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid image with some bytes changed, cut short, or grown."""
    raw = bytearray(draw(valid_images))
    for _ in range(draw(st.integers(0, 6))):
        i = draw(st.integers(0, len(raw) - 1))
        raw[i] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        raw = raw[: draw(st.integers(0, len(raw)))]
    return bytes(raw) + draw(st.binary(max_size=8))


scalars = hostile_scalars()
json_values = hostile_json(scalars, max_leaves=25)
b64 = st.one_of(valid_images, mutated(), st.binary(max_size=300)).map(lambda b: base64.b64encode(b).decode())
map_data = st.one_of(
    b64,
    b64.map(lambda t: "data:image/png;base64," + t),
    st.text(max_size=40),
    json_values,
    st.lists(st.integers(-3, 130), max_size=80),
    st.lists(st.lists(st.integers(-1, 100), max_size=6), max_size=6),
    st.lists(st.lists(st.lists(st.integers(-1, 100), max_size=2), max_size=2), max_size=2),
)
documents = st.one_of(
    json_values,
    st.fixed_dictionaries(
        {"map": map_data, "resolution": scalars},
        optional={
            "origin_x": scalars,
            "origin_y": scalars,
            "origin_theta": scalars,
            "width": scalars,
            "height": scalars,
            "guid": scalars,
        },
    ),
)
formats = st.builds(
    lambda fmt, rows, mode, negate, max_pixels: GridFormat.model_validate(
        {
            "fields": FIELDS,
            "format": fmt,
            "rows": rows,
            "image": {"mode": mode, "negate": negate},
            "max_pixels": max_pixels,
        }
    ),
    st.sampled_from(["auto", "image", "cells"]),
    st.sampled_from(["bottom_up", "top_down"]),
    st.sampled_from(["trinary", "scale", "raw"]),
    st.booleans(),
    st.sampled_from([50, 400, 10_000]),
)


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(doc=documents, spec=formats)
def test_any_document_is_a_valid_grid_or_one_map_error(doc: Any, spec: GridFormat) -> None:
    decoder = GridDecoder(spec)
    try:
        grid = decoder.decode(decoder.fields(doc), map_id="m", robot_id="r", fleet="f")
    except MapError as exc:
        assert exc.category in CATEGORIES, exc.category
        return
    cells = np.frombuffer(grid.cells(), np.int8)
    assert cells.size == grid.width * grid.height <= spec.max_pixels
    assert cells.min() >= -1 and cells.max() <= 100
    assert grid.resolution > 0 and all(np.isfinite([grid.origin.x, grid.origin.y, grid.origin.theta]))


@pytest.mark.parametrize("key", ["resolution", "origin_x", "width"])
def test_an_integer_past_the_largest_float_is_a_field_error(key: str) -> None:
    decoder = GridDecoder(GridFormat.model_validate({"fields": FIELDS}))
    doc = {"map": "", "resolution": 0.05, "width": 1, "height": 1, key: 10**400}
    with pytest.raises(MapError, match="must be finite") as err:
        decoder.decode(decoder.fields(doc), map_id="m", robot_id="r", fleet="f")
    assert err.value.category == "map_fields"


@settings(deadline=None)
@given(
    cells=cell_grids,
    fmt_mode=st.sampled_from(
        [("PNG", "L"), ("PNG", "RGB"), ("PNG", "LA"), ("PNG", "RGBA"), ("PPM", "L"), ("PPM", "RGB")]
    ),
)
def test_map_saver_images_decode_exactly(cells: np.ndarray, fmt_mode: tuple[str, str]) -> None:
    """Grey, colour, and opaque grey+alpha or RGBA images alike: alpha is not averaged in (as nav2 reads
    them; the ROS 1 rule turned an opaque unknown 205 free)."""
    fmt, mode = fmt_mode
    decoder = GridDecoder(GridFormat.model_validate({"fields": FIELDS}))
    doc = {
        "map": base64.b64encode(_image(cells, fmt, mode)).decode(),
        "resolution": 0.05,
        "width": cells.shape[1],
        "height": cells.shape[0],
    }
    grid = decoder.decode(decoder.fields(doc), map_id="m", robot_id="r", fleet="f")
    assert (grid.width, grid.height) == (cells.shape[1], cells.shape[0])
    assert np.array_equal(np.frombuffer(grid.cells(), np.int8).reshape(cells.shape), cells)


@settings(deadline=None)
@given(cells=cell_grids)
def test_scale_mode_reads_transparent_pixels_as_unknown(cells: np.ndarray) -> None:
    grey = np.select([cells == 100, cells == 0], [0, 254], 160).astype(np.uint8)  # unknown: mid grey, transparent
    alpha = np.where(cells == -1, 0, 255).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(np.flipud(np.dstack([grey, grey, grey, alpha]))), "RGBA").save(out, "PNG")
    decoder = GridDecoder(GridFormat.model_validate({"fields": FIELDS, "image": {"mode": "scale"}}))
    grid = decoder.decode(
        decoder.fields({"map": base64.b64encode(out.getvalue()).decode(), "resolution": 1}),
        map_id="m",
        robot_id="r",
        fleet="f",
    )
    got = np.frombuffer(grid.cells(), np.int8).reshape(cells.shape)
    # map_server's scale mode (map_saver's scale output): a transparent mid-grey pixel is unknown
    assert np.array_equal(got, cells)


@settings(deadline=None)
@given(cells=cell_grids, rows=st.sampled_from(["bottom_up", "top_down"]), flat=st.booleans())
def test_cell_arrays_decode_exactly_in_either_row_order(cells: np.ndarray, rows: str, flat: bool) -> None:
    decoder = GridDecoder(GridFormat.model_validate({"fields": FIELDS, "rows": rows}))
    sent = cells if rows == "bottom_up" else np.flipud(cells)
    doc = {
        "map": sent.ravel().tolist() if flat else sent.tolist(),
        "resolution": 0.1,
        "width": cells.shape[1],
        "height": cells.shape[0],
    }
    grid = decoder.decode(decoder.fields(doc), map_id="m", robot_id="r", fleet="f")
    assert np.array_equal(np.frombuffer(grid.cells(), np.int8).reshape(cells.shape), cells)
