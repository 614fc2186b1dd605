"""Bad input to ``fleetmesh map merge`` and the loader: each gets a clear refusal or a correct result."""

from __future__ import annotations

import argparse
import os
import re
import struct
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleetmesh.mapmerge import GridMap, MapFileError, grid, load_map, merge, plugin, save_map
from fleetmesh.mapmerge.grid import coarsened
from fleetmesh.mapmerge.match import apply, to3
from fleetmesh.mapmerge.refine import chamfer_field


def run_cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="fleetmesh")
    plugin.fleetmesh_cli_commands(subparsers=p.add_subparsers(dest="command"))
    args = p.parse_args(["map", "merge", *argv])
    return int(args.func(args))


@pytest.fixture(scope="module")
def two_maps(tmp_path_factory: pytest.TempPathFactory, robots) -> list[Path]:
    _, parts = robots
    tmp = tmp_path_factory.mktemp("inputs")
    return [save_map(GridMap(p, 0.05), tmp / f"robot{k}.yaml") for k, p in enumerate(parts[:2])]


def test_report_into_a_missing_folder_is_written(tmp_path: Path, two_maps: list[Path]) -> None:
    rep = tmp_path / "no" / "such" / "folder" / "report.json"
    assert run_cli([*map(str, two_maps), "-o", str(tmp_path / "m.yaml"), "--report", str(rep)]) == 0
    assert rep.is_file() and '"left_out": []' in rep.read_text()


def test_an_unwritable_report_is_refused_before_any_work(tmp_path: Path, two_maps: list[Path], capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = tmp_path / "m.yaml"
    assert run_cli([*map(str, two_maps), "-o", str(out), "--report", str(blocker / "r.json")]) == 1
    assert "cannot create the folder" in capsys.readouterr().err
    assert not out.exists()  # nothing half written


def test_output_naming_an_input_is_refused(tmp_path: Path, two_maps: list[Path], capsys) -> None:
    before = [p.read_bytes() for p in two_maps] + [p.with_suffix(".pgm").read_bytes() for p in two_maps]
    assert run_cli([*map(str, two_maps), "-o", str(two_maps[1])]) == 1
    assert "would overwrite the input" in capsys.readouterr().err
    # another YAML name whose image is an input's image
    assert run_cli([*map(str, two_maps), "-o", str(two_maps[0].with_suffix(".yaml").with_name("robot0.yaml"))]) == 1
    capsys.readouterr()
    # the report onto an input
    assert run_cli([*map(str, two_maps), "-o", str(tmp_path / "m.yaml"), "--report", str(two_maps[0])]) == 1
    assert "would overwrite the input" in capsys.readouterr().err
    after = [p.read_bytes() for p in two_maps] + [p.with_suffix(".pgm").read_bytes() for p in two_maps]
    assert after == before


def test_output_image_naming_an_input_image_is_refused(tmp_path: Path, robots, capsys) -> None:
    _, parts = robots
    src = save_map(GridMap(parts[0], 0.05), tmp_path / "a.yaml")
    other = tmp_path / "b.yaml"  # b.yaml's image is 'merged.pgm'
    (tmp_path / "merged.pgm").write_bytes(src.with_suffix(".pgm").read_bytes())
    other.write_text("image: merged.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    assert run_cli([str(src), str(other), "-o", str(tmp_path / "merged.yaml")]) == 1
    assert "merged.pgm" in capsys.readouterr().err


def test_a_wall_less_map_never_displaces_the_real_one(tmp_path: Path, robots, capsys) -> None:
    _, parts = robots
    real = GridMap(parts[0], 0.05, name="real")
    blank = GridMap(np.zeros((800, 800), np.int8), 0.05, name="blank")  # more known cells than the real map
    assert blank.known_cells() > real.known_cells()
    result = merge([blank, real])
    assert result.left_out == [0]
    assert result.report.reference == 1
    assert "no walls" in result.report.left_out[0].reason
    assert result.merged is not None and result.merged.known_cells() == real.known_cells()
    paths = [save_map(blank, tmp_path / "blank.yaml"), save_map(real, tmp_path / "real.yaml")]
    assert run_cli([*map(str, paths), "-o", str(tmp_path / "m.yaml")]) == 3
    out = capsys.readouterr().out
    assert "(reference)" in out.split("left out")[0] and "real.yaml" in out.split("(reference)")[0]


@pytest.mark.parametrize(("occ", "free"), [(0.2, 0.6), (0.5, 0.5), (1.5, 0.1), (0.65, -0.1)])
def test_impossible_thresholds_are_refused(tmp_path: Path, occ: float, free: float) -> None:
    cv2.imwrite(str(tmp_path / "m.pgm"), np.full((20, 20), 205, np.uint8))
    y = tmp_path / "m.yaml"
    y.write_text(f"image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: {occ}\nfree_thresh: {free}\n")
    with pytest.raises(MapFileError, match="thresh"):
        load_map(y)


def test_an_opaque_rgba_png_keeps_its_unknown_cells(tmp_path: Path) -> None:
    grey = np.full((30, 40), 205, np.uint8)
    grey[:, :10] = 254
    grey[:, 10:12] = 0
    rgba = cv2.merge([grey, grey, grey, np.full_like(grey, 255)])
    cv2.imwrite(str(tmp_path / "m.png"), rgba)
    (tmp_path / "m.yaml").write_text("image: m.png\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.196\n")
    cells = load_map(tmp_path / "m.yaml").cells
    assert (cells[:, :10] == 0).all() and (cells[:, 10:12] == 100).all()
    assert (cells[:, 12:] == -1).all()  # ROS 1 averaged alpha in: (3 * 205 + 255) / 4 reads as free


def test_the_shared_rgba_map_has_unknown_space(real_maps: Path) -> None:
    cells = load_map(real_maps / "uos_cic" / "map.yaml").cells
    assert (cells == -1).mean() > 0.3  # alpha averaged in made every unknown pixel free


def test_coarsened_keeps_walls_and_world_positions() -> None:
    rng = np.random.default_rng(3)
    cells = np.where(rng.random((101, 77)) < 0.5, 0, -1).astype(np.int8)
    cells[40, :] = 100  # a one-cell wall
    g = GridMap(cells, 0.05, (1.0, -2.0, 0.7))
    c, to = coarsened(g, 0.1)
    assert c.resolution == 0.1 and c.cells.shape == (51, 39)
    assert (c.cells[20, :] == 100).all()
    pts = np.array([[0.5, 0.5], [10.5, 40.5], [76.5, 100.5]])  # corners of 2x2 blocks: coarse cell centres
    coarse = pts @ to[:, :2].T + to[:, 2]
    assert np.allclose(g.pixel_to_world(pts), c.pixel_to_world(coarse))


def test_mixed_resolutions_are_judged_as_equal_resolutions(robots) -> None:
    """b at 0.05 and at 0.10 m/cell: the same verdict, and when merged the same, correct placement."""
    _, parts = robots
    a = GridMap(coarsened(GridMap(parts[0], 0.05), 0.1)[0].cells, 0.1, name="a")
    b_fine = GridMap(parts[1], 0.05, name="b")
    b_coarse, to = coarsened(b_fine, 0.1)
    same = merge([a, b_coarse])
    mixed = merge([a, b_fine])
    assert mixed.left_out == same.left_out
    if not same.left_out:
        # b's pixels -> a's pixels (the merged frames differ: the reference may differ)
        t_same, t_mixed = (np.linalg.inv(to3(r.transforms[0])) @ to3(r.transforms[1]) for r in (same, mixed))  # type: ignore[arg-type]
        pts = np.argwhere(b_fine.cells >= 0)[:, ::-1].astype(float)
        via_coarse = apply(t_same, apply(to, pts))
        direct = apply(t_mixed, pts)
        assert np.abs(via_coarse - direct).max() < 1.0


def test_large_maps_stay_within_a_few_bytes_per_cell(tmp_path: Path) -> None:
    side = 3000
    cells = np.full((side, side), -1, np.int8)
    cells[100:2900, 100:2900] = 0
    for k in range(150, 2900, 211):
        cells[k : k + 3, 100:2900] = 100
        cells[100:2900, k : k + 3] = 100
    cv2.imwrite(str(tmp_path / "big.pgm"), np.where(cells < 0, 205, np.where(cells == 0, 254, 0)).astype(np.uint8))
    (tmp_path / "big.yaml").write_text("image: big.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        grid = load_map(tmp_path / "big.yaml")
        load_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        field = chamfer_field(grid)
        field_held = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    n = side * side
    assert load_peak < 6 * n  # was ~20 bytes/cell (float64 images)
    assert field_held <= 2.1 * n  # was 12 bytes/cell (float32 distance and two gradients)
    assert field.sample(np.array([[500.0, 151.0]]))[0] == pytest.approx(0.0, abs=0.01)
    assert field.sample(np.array([[500.0, 160.0]]))[0] == pytest.approx(8.0, abs=0.05)


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` grey pixels, with almost no pixel data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def map_yaml(tmp_path: Path, image: str) -> Path:
    y = tmp_path / f"{Path(image).stem}.yaml"
    y.write_text(f"image: {image}\nresolution: 0.05\norigin: [0, 0, 0]\n")
    return y


@pytest.mark.parametrize(("width", "height", "shown"), [(12_000, 9_000, "12000x9000 "), (100_000, 100_000, "")])
def test_an_image_over_the_cell_limit_is_refused_from_its_header(
    tmp_path: Path, two_maps: list[Path], capsys, width: int, height: int, shown: str
) -> None:
    # a few hundred bytes claiming 108 M or 10 G pixels: refused before anything is decoded
    (tmp_path / "big.png").write_bytes(png_header(width, height))
    tracemalloc.start()
    try:
        code = run_cli([str(map_yaml(tmp_path, "big.png")), str(two_maps[0]), "-o", str(tmp_path / "m.yaml")])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    err = capsys.readouterr().err
    assert code == 1 and f"big.png: the {shown}image is over the 100,000,000-cell limit" in err
    assert "Traceback" not in err and peak < 50_000_000
    assert not (tmp_path / "m.yaml").exists()


def test_the_cell_limit_applies_to_a_real_image(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cv2.imwrite(str(tmp_path / "m.pgm"), np.full((20, 30), 205, np.uint8))
    monkeypatch.setattr(grid, "MAX_IMAGE_CELLS", 599)
    with pytest.raises(MapFileError, match="the 30x20 image is over the 599-cell limit"):
        load_map(map_yaml(tmp_path, "m.pgm"))
    monkeypatch.setattr(grid, "MAX_IMAGE_CELLS", 600)
    assert load_map(map_yaml(tmp_path, "m.pgm")).cells.shape == (20, 30)


@pytest.mark.parametrize("cut", [40, 300, 3000])
def test_a_truncated_image_is_one_clear_line(tmp_path: Path, two_maps: list[Path], capsys, cut: int) -> None:
    grey = np.random.default_rng(cut).integers(0, 256, (200, 200), dtype=np.uint8)
    ok, png = cv2.imencode(".png", grey)
    assert ok and len(png) > cut
    (tmp_path / "cut.png").write_bytes(png.tobytes()[:cut])
    code = run_cli([str(map_yaml(tmp_path, "cut.png")), str(two_maps[0]), "-o", str(tmp_path / "m.yaml")])
    err = capsys.readouterr().err
    assert code == 1 and "cut.png: not a readable image" in err and "Traceback" not in err, err


def cli_process(argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``fleetmesh map merge`` in its own process: a hang is a TimeoutExpired (the test fails), not a stuck run."""
    return subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "map", "merge", *argv],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("kind", ["device", "fifo", "directory", "device image", "oversized"])
def test_an_input_that_is_no_regular_file_is_refused_without_reading_it(
    tmp_path: Path, two_maps: list[Path], kind: str
) -> None:
    # /dev/zero reads forever and a FIFO blocks until a writer comes: both used to hang the command
    if kind == "device":
        bad = Path("/dev/zero")
    elif kind == "fifo":
        bad = tmp_path / "fifo.yaml"
        os.mkfifo(bad)
    elif kind == "directory":
        bad = tmp_path
    elif kind == "device image":
        bad = map_yaml(tmp_path, "/dev/zero")
    else:
        bad = tmp_path / "big.yaml"
        bad.write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n" + "# padding\n" * 120_000)
    done = cli_process([str(bad), str(two_maps[0]), "-o", str(tmp_path / "out" / "m.yaml")])
    expected = "over the 1,048,576-byte limit" if kind == "oversized" else "is not a regular file"
    assert done.returncode == 1 and expected in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1  # one clear line, no traceback
    assert not (tmp_path / "out" / "m.yaml").exists()


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("resolution: 1.0e-9\\norigin: [0, 0, 0]", "resolution, 1e-09 m per cell, is outside 0.001..10"),
        ("resolution: 1000\\norigin: [0, 0, 0]", "resolution, 1000 m per cell, is outside 0.001..10"),
        ("resolution: 0.05\\norigin: [1.0e+308, -1.0e+308, 0]", "origin 1e+308, -1e+308, 0 is beyond 1e+07 m"),
        ("resolution: 0.05\\norigin: [0, 0, 1.0e+300]", "origin 0, 0, 1e+300 is beyond"),
    ],
)
def test_a_resolution_or_origin_out_of_bounds_is_refused(tmp_path: Path, line: str, message: str) -> None:
    # each used to fail deep inside: OpenCV asked for petabytes (1e-9 m), a merge that never ended
    # (1000 m: every other map resampled to it), a report of inf and nan poses (the origins)
    cv2.imwrite(str(tmp_path / "m.pgm"), np.full((20, 20), 205, np.uint8))
    (tmp_path / "m.yaml").write_text("image: m.pgm\n" + line.replace("\\n", "\n") + "\n")
    with pytest.raises(MapFileError, match=re.escape(message)):
        load_map(tmp_path / "m.yaml")


def test_a_map_out_of_bounds_is_left_out_and_sets_no_resolution(robots) -> None:
    _, parts = robots
    good = [GridMap(p, 0.05) for p in parts[:2]]
    far = GridMap(parts[2], 1000.0, name="far")
    result = merge([good[0], far, good[1]])
    assert result.left_out == [1]
    assert "resolution, 1000 m per cell, is outside" in result.report.left_out[0].reason
    assert result.merged is not None and result.merged.resolution == 0.05  # not resampled to 1000 m
    assert result.transforms[0] is not None and result.transforms[2] is not None


def test_the_reference_is_chosen_by_known_cells_at_the_common_resolution(robots) -> None:
    # the same image declared at 1 mm per cell is 50 times smaller than at 5 cm once brought to
    # 5 cm: it must not be the map the other one is searched over (that search took 10 s)
    _, parts = robots
    small, large = sorted(parts[:2], key=lambda p: int(np.count_nonzero(p >= 0)))
    coarse = GridMap(small, 0.05, name="coarse")
    fine = GridMap(large, 0.001, name="fine")  # more known cells, as declared
    assert fine.known_cells() > coarse.known_cells()
    for maps in ([coarse, fine], [fine, coarse]):
        report = merge(maps).report
        [ref] = [m for m in report.maps if m.reference]
        assert maps[ref.index].name == "coarse"


def test_an_output_that_is_a_device_is_refused_not_written_beside(tmp_path: Path, two_maps: list[Path], capsys) -> None:
    # -o /dev/full used to write /dev/full.pgm, then fail on the YAML: half a map, in /dev
    assert not Path("/dev/full.pgm").exists()
    assert run_cli([*map(str, two_maps), "-o", "/dev/full"]) == 1
    assert "/dev/full: exists and is not a regular file" in capsys.readouterr().err
    assert not Path("/dev/full.pgm").exists()


def test_a_failed_write_leaves_the_earlier_map_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    old = GridMap(np.full((10, 12), 0, np.int8), 0.05)
    out = save_map(old, tmp_path / "m.yaml")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real = Path.write_bytes

    def full_disk(self: Path, data: bytes) -> int:
        if self.name.startswith(".m.yaml."):  # the YAML, after the image went through
            raise OSError(28, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full_disk)
    new = GridMap(np.full((30, 40), 100, np.int8), 0.1)
    with pytest.raises(OSError, match="No space left"):
        save_map(new, out)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # nothing half written, no temp left
    monkeypatch.undo()
    save_map(new, out)
    assert load_map(out).cells.shape == (30, 40)


def test_an_image_name_with_a_nul_byte_is_one_clear_line(tmp_path: Path, two_maps: list[Path], capsys) -> None:
    # it raised "ValueError: embedded null byte" from deep in pathlib
    bad = tmp_path / "nul.yaml"
    bad.write_text('image: "a\\0b.png"\nresolution: 0.05\norigin: [0, 0, 0]\n')
    assert run_cli([str(bad), str(two_maps[0]), "-o", str(tmp_path / "m.yaml")]) == 1
    assert "nul.yaml: 'image' holds a NUL byte" in capsys.readouterr().err
