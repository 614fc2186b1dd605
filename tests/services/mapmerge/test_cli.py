"""``fleetmesh map merge`` through the plugin hook and as a subprocess."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fleetmesh.mapmerge import GridMap, load_map, plugin, save_map


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleetmesh")
    plugin.fleetmesh_cli_commands(subparsers=p.add_subparsers(dest="command"))
    return p


def write_maps(tmp: Path, synth, robots) -> list[Path]:
    _, parts = robots
    paths = []
    for k, (part, angle) in enumerate(zip(parts, (0.0, 37.0, 200.0), strict=True)):
        v = synth.view(part, angle)
        paths.append(save_map(GridMap(v.grid.cells, 0.05, (k * 1.0, 0.0, 0.0)), tmp / f"robot{k}.yaml"))
    return paths


def test_map_merge_via_the_plugin_parser(tmp_path: Path, synth, robots, capsys: pytest.CaptureFixture[str]) -> None:
    paths = write_maps(tmp_path, synth, robots)
    out, rep = tmp_path / "out" / "merged.yaml", tmp_path / "report.json"
    args = parser().parse_args(
        ["map", "merge", *map(str, paths), "-o", str(out), "--report", str(rep), "--detector", "akaze"]
    )
    assert args.func(args) == 0
    merged = load_map(out)
    assert merged.known_cells() > max(load_map(p).known_cells() for p in paths)
    doc = json.loads(rep.read_text())
    assert doc["left_out"] == [] and len(doc["maps"]) == 3
    assert "merged 3 of 3 maps" in capsys.readouterr().out


def test_map_merge_reports_left_out_maps_and_bad_files(
    tmp_path: Path, synth, robots, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = write_maps(tmp_path, synth, robots)
    other = synth.world(seed=99, shelves=False)
    stranger = synth.explore(other, synth.free_viewpoints(other, (10, 10, 300, 400), 8, 5))
    strange = save_map(synth.view(stranger).grid, tmp_path / "stranger.yaml")
    args = parser().parse_args(
        ["map", "merge", str(paths[0]), str(strange), str(paths[1]), "-o", str(tmp_path / "m.yaml")]
    )
    assert args.func(args) == 3
    assert "left out" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    args = parser().parse_args(["map", "merge", str(bad), "-o", str(tmp_path / "x.yaml")])
    assert args.func(args) == 1
    assert "missing.pgm" in capsys.readouterr().err


def test_map_evaluate_is_wired() -> None:
    subparsers = parser()._subparsers
    assert subparsers is not None
    sub = next(a for a in subparsers._actions if isinstance(a, argparse._SubParsersAction))
    map_parser = sub.choices["map"]
    map_sub = next(a for a in map_parser._subparsers._actions if isinstance(a, argparse._SubParsersAction))
    assert {"merge", "evaluate"} <= set(map_sub.choices)
    assert callable(map_sub.choices["evaluate"].get_default("func"))


def test_fleetmesh_console_script(tmp_path: Path, synth, robots) -> None:
    exe = shutil.which("fleetmesh", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the fleetmesh console script is not installed")
    paths = write_maps(tmp_path, synth, robots)[:2]
    out = tmp_path / "merged.yaml"
    proc = subprocess.run(
        [exe, "map", "merge", *map(str, paths), "-o", str(out), "--report", "-"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["inputs"] == 2
    assert out.is_file() and out.with_suffix(".pgm").is_file()
