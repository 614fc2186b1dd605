"""The map_server loader (load_map) under hostile input: any YAML document and any image bytes give a
valid GridMap or a MapFileError naming the file, never another exception."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from hypothesis import example, given
from hypothesis import strategies as st

from fleetmesh.mapmerge import MapFileError, load_map
from fleetmesh.mapmerge.grid import MAX_ORIGIN_M, MAX_RESOLUTION, MIN_RESOLUTION

numbers = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(-(10**30), 10**30)
    | st.sampled_from([0.05, 0.1, 0.001, 10.0, 1e-9, 1e9, -0.05, 0, True, False, 10**400, -(10**400)])
)
scalars = numbers | st.none() | st.text(max_size=12) | st.sampled_from(["0.65", "trinary", "scale", "raw", "x\0y"])
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8,
)
# each field valid about half the time, so that both outcomes are reached
documents = st.fixed_dictionaries(
    {
        "image": st.sampled_from(["m.pgm", "m.png"])
        | st.sampled_from(["missing.pgm", "", "m.yaml", "/dev/zero", ".", "a\0b.png"])
        | values,
        "resolution": st.just(0.05) | numbers | values,
        "origin": st.just([0.0, 0.0, 0.0]) | st.lists(numbers, min_size=0, max_size=4) | values,
    },
    optional={
        "negate": st.sampled_from([0, 1, "0", "1", "true", 2, -1, None]) | values,
        "occupied_thresh": st.just(0.65) | numbers,
        "free_thresh": st.just(0.196) | numbers,
        "mode": st.sampled_from(["trinary", "scale", "raw", "Trinary", "other"]) | values,
    },
)
images = st.sampled_from(["grey", "rgba", "u16", "truncated", "noise"])


def _write_image(folder: Path, kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    grey = rng.choice(np.array([0, 205, 254], np.uint8), size=(24, 32))
    if kind == "grey":
        cv2.imwrite(str(folder / "m.pgm"), grey)
        cv2.imwrite(str(folder / "m.png"), grey)
    elif kind == "rgba":
        cv2.imwrite(str(folder / "m.png"), cv2.merge([grey, grey, grey, np.full_like(grey, 255)]))
        cv2.imwrite(str(folder / "m.pgm"), grey)
    elif kind == "u16":
        cv2.imwrite(str(folder / "m.png"), grey.astype(np.uint16) * 257)
        cv2.imwrite(str(folder / "m.pgm"), grey)
    else:
        _, png = cv2.imencode(".png", grey)
        data = png.tobytes()[: len(png) // 2] if kind == "truncated" else rng.bytes(300)
        (folder / "m.png").write_bytes(data)
        (folder / "m.pgm").write_bytes(data)


def _check(grid_path: Path) -> None:
    try:
        grid = load_map(grid_path)
    except MapFileError as exc:
        # the file it names is the YAML or the image the YAML names (beside it, or absolute)
        assert exc.path == grid_path or exc.path.parent == grid_path.parent or exc.path.is_absolute(), exc
        assert "\n" not in str(exc).strip(), exc  # one line
        return
    assert MIN_RESOLUTION <= grid.resolution <= MAX_RESOLUTION
    assert all(math.isfinite(v) for v in grid.origin) and max(map(abs, grid.origin[:2])) <= MAX_ORIGIN_M
    assert grid.cells.dtype == np.int8 and grid.cells.min() >= -1 and grid.cells.max() <= 100


@example(doc={"image": "m.pgm", "resolution": 0.05, "origin": [0.0, 0.0, 0.0]}, image="grey", seed=0)  # loads
@given(doc=documents, image=images, seed=st.integers(0, 2**16))
def test_any_yaml_document_gives_a_map_or_a_map_file_error(doc: dict[str, Any], image: str, seed: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        _write_image(folder, image, seed)
        path = folder / "m.yaml"
        path.write_text(yaml.safe_dump(doc, allow_unicode=True))
        _check(path)


@given(raw=st.binary(max_size=400))
def test_any_bytes_as_the_yaml_give_a_map_or_a_map_file_error(raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        _write_image(folder, "grey", 0)
        path = folder / "m.yaml"
        path.write_bytes(raw)
        _check(path)
