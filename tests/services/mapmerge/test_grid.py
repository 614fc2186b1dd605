"""ROS map_server IO, the OccupancyGrid bridge and the pixel/world convention."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import (
    GridMap,
    MapFileError,
    MapMergeError,
    from_occupancy_grid,
    load_map,
    save_map,
    to_occupancy_grid,
)
from fleetmesh.mapmerge.errors import InvalidMapError


def sample_cells() -> np.ndarray:
    rng = np.random.default_rng(3)
    cells = rng.choice(np.array([-1, 0, 100], np.int8), size=(37, 53))
    cells[0, :] = 100  # top row occupied: catches row flips
    cells[-1, :] = 0
    return cells


def write_yaml(path: Path, **fields: object) -> Path:
    lines = [f"{k}: {v}" for k, v in fields.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_trinary_roundtrip_keeps_cells_origin_and_resolution(tmp_path: Path, fmt: str) -> None:
    grid = GridMap(sample_cells(), 0.05, (1.5, -2.25, 0.3), name="m")
    path = save_map(grid, tmp_path / "m.yaml", image_format=fmt)  # type: ignore[arg-type]
    back = load_map(path)
    assert np.array_equal(back.cells, grid.cells)
    assert back.resolution == pytest.approx(0.05)
    assert back.origin == pytest.approx((1.5, -2.25, 0.3))
    assert back.name == "m"
    assert (tmp_path / f"m.{fmt}").is_file()
    img = cv2.imread(str(tmp_path / f"m.{fmt}"), cv2.IMREAD_UNCHANGED)
    assert img is not None
    assert set(np.unique(img)) <= {0, 205, 254}
    assert (img[0] == 0).all()  # row 0 of the cells is the top row of the image


def test_scale_mode_roundtrip_keeps_probabilities(tmp_path: Path) -> None:
    cells = sample_cells()
    cells[5, 5:15] = np.arange(1, 100, 10, dtype=np.int8)
    grid = GridMap(cells, 0.1)
    back = load_map(save_map(grid, tmp_path / "s.yaml", image_format="png", mode="scale"))
    known = cells != -1
    assert np.array_equal(back.cells == -1, ~known)
    assert np.abs(back.cells[known].astype(int) - cells[known].astype(int)).max() <= 2


def test_map_server_interpretation_of_grey_levels_negate_and_modes(tmp_path: Path) -> None:
    img = np.array([[0, 50, 100, 128, 204, 205, 230, 254, 255]], np.uint8)
    cv2.imwrite(str(tmp_path / "g.pgm"), img)
    common = dict(image="g.pgm", resolution=0.1, origin="[0, 0, 0]", occupied_thresh=0.65, free_thresh=0.196)
    tri = load_map(write_yaml(tmp_path / "t.yaml", mode="trinary", negate=0, **common)).cells[0].tolist()
    assert tri == [100, 100, -1, -1, -1, -1, 0, 0, 0]
    neg = load_map(write_yaml(tmp_path / "n.yaml", negate=1, **common)).cells[0].tolist()
    assert neg == [0, -1, -1, -1, 100, 100, 100, 100, 100]
    sc = load_map(write_yaml(tmp_path / "s.yaml", mode="scale", negate=0, **common)).cells[0].tolist()
    assert sc[:2] == [100, 100] and sc[-3:] == [0, 0, 0]
    assert all(1 <= v <= 99 for v in sc[2:6])
    assert sc[2] > sc[3] > sc[4]  # darker is more occupied
    raw = load_map(write_yaml(tmp_path / "r.yaml", mode="raw", negate=0, **common)).cells[0].tolist()
    assert raw[:3] == [0, 50, 100] and raw[-1] == -1


def test_yaml_may_name_an_image_of_another_name_and_format(tmp_path: Path) -> None:
    cells = sample_cells()
    save_map(GridMap(cells, 0.05), tmp_path / "other.yaml", image_format="png")
    write_yaml(tmp_path / "map.yaml", image="other.png", resolution=0.05, origin="[-7.0, -10.5, 0.0]", negate=0)
    grid = load_map(tmp_path / "map.yaml")
    assert np.array_equal(grid.cells, cells)
    assert grid.origin == (-7.0, -10.5, 0.0)


def test_colour_image_is_averaged(tmp_path: Path) -> None:
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = 254
    img[0, 1] = (205, 205, 205)
    cv2.imwrite(str(tmp_path / "c.png"), img)
    write_yaml(tmp_path / "c.yaml", image="c.png", resolution=1.0, origin="[0, 0, 0]")
    assert load_map(tmp_path / "c.yaml").cells.tolist() == [[0, -1], [100, 100]]


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "not found"),
        ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "image file not found"),
        ("resolution: 0.05\norigin: [0, 0, 0]\n", "'image'"),
        ("image: g.pgm\norigin: [0, 0, 0]\n", "'resolution'"),
        ("image: g.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "positive"),
        ("image: g.pgm\nresolution: 0.05\norigin: 3\n", "'origin'"),
        ("image: g.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "'mode'"),
        ("image: [unclosed\n", "invalid YAML"),
        ("image: bad.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "not a readable image"),
    ],
)
def test_bad_map_files_raise_errors_naming_the_file(tmp_path: Path, content: str | None, needle: str) -> None:
    cv2.imwrite(str(tmp_path / "g.pgm"), np.full((4, 4), 254, np.uint8))
    (tmp_path / "bad.pgm").write_bytes(b"not an image at all")
    path = tmp_path / "map.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(MapFileError) as info:
        load_map(path)
    assert needle in str(info.value)
    assert "map.yaml" in str(info.value) or "x.pgm" in str(info.value) or "bad.pgm" in str(info.value)
    assert isinstance(info.value, MapMergeError)


def test_invalid_grids_are_refused() -> None:
    with pytest.raises(InvalidMapError):
        GridMap(np.zeros((3,), np.int8), 0.05)
    with pytest.raises(InvalidMapError):
        GridMap(np.zeros((3, 3), np.int8), 0.0)
    with pytest.raises(InvalidMapError):
        GridMap(np.full((3, 3), 120), 0.05)
    assert GridMap(np.zeros((3, 3), np.int64), 0.05).cells.dtype == np.int8


def test_occupancy_grid_roundtrip_flips_rows_to_ros_order() -> None:
    grid = GridMap(sample_cells(), 0.05, (2.0, 3.0, math.pi / 2), name="m1")
    msg = to_occupancy_grid(grid, robot_id="r1", fleet="mir")
    assert (msg.width, msg.height, msg.resolution) == (53, 37, 0.05)
    assert (msg.origin.x, msg.origin.y, msg.origin.theta) == (2.0, 3.0, math.pi / 2)
    assert msg.map_id == "m1" and msg.robot_id == "r1" and msg.fleet == "mir"
    ros = np.frombuffer(msg.cells(), np.int8).reshape(37, 53)
    assert (ros[-1] == 100).all() and (ros[0] == 0).all()  # ROS row 0 is the lowest y: the image's bottom row
    back = from_occupancy_grid(type(msg).model_validate_json(msg.model_dump_json()))
    assert np.array_equal(back.cells, grid.cells)
    assert back.origin == grid.origin and back.resolution == grid.resolution


def test_pixel_world_convention_matches_map_server() -> None:
    grid = GridMap(np.zeros((10, 20), np.int8), 0.5, (1.0, 2.0, 0.0))
    # bottom-left cell's centre is half a cell from the origin
    assert grid.pixel_to_world(np.asarray([[0, 9]]))[0] == pytest.approx((1.25, 2.25))
    assert grid.pixel_to_world(np.asarray([[19, 0]]))[0] == pytest.approx((1.0 + 19.5 * 0.5, 2.0 + 9.5 * 0.5))
    rot = GridMap(np.zeros((10, 20), np.int8), 0.5, (1.0, 2.0, math.pi / 2))
    assert rot.pixel_to_world(np.asarray([[0, 9]]))[0] == pytest.approx((1.0 - 0.25, 2.0 + 0.25))
    pts = np.array([[3.0, 4.0], [17.5, 0.25]])
    assert rot.world_to_pixel(rot.pixel_to_world(pts)) == pytest.approx(pts)


def test_real_maps_load_with_their_encodings(real_maps: Path) -> None:
    stata = load_map(real_maps / "mit_stata_basement" / "stata_basement.yaml")
    assert stata.origin[2] == pytest.approx(3.14)
    for yaml_path, unknown_grey in [
        (real_maps / "ucsd_atkinson_6f" / "ucsd_atkinson_6f_icra2019_fx_net.yaml", 128),
        (real_maps / "mit_stata_basement" / "stata_basement.yaml", 204),
        (real_maps / "mit_stata_basement" / "stata_basement.yaml", 205),
        (real_maps / "nav2_tb3_sandbox" / "tb3_sandbox.yaml", 205),
    ]:
        grid = load_map(yaml_path)
        doc_img = next(
            p for p in yaml_path.parent.iterdir() if p.suffix in (".pgm", ".png") and p.stem == yaml_path.stem
        )
        img = cv2.imread(str(doc_img), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        assert img.shape == grid.cells.shape
        assert (grid.cells[img == unknown_grey] == -1).all()
        assert (grid.cells[img >= 250] == 0).all() and (grid.cells[img <= 10] == 100).all()
    # depot.yaml sets free_thresh 0.25, so map_server reads its 205 grey as free
    depot = load_map(real_maps / "nav2_depot" / "depot.yaml")
    depot_img = cv2.imread(str(real_maps / "nav2_depot" / "depot.pgm"), cv2.IMREAD_GRAYSCALE)
    assert (depot.cells[depot_img == 205] == 0).all()
    rotated = load_map(real_maps / "aws_small_warehouse_005" / "map.yaml")
    assert rotated.cells.shape == (423, 286)
    willow = load_map(real_maps / "willow_garage" / "willow-2010-02-18-0.10.yaml")
    assert willow.known_cells() > 0
