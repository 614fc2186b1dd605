"""`fleetmesh demo --duration`: every simulated robot reaches the bus and a merged map comes out."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fleetmesh.gateway.testing import free_port
from fleetmesh.mapmerge.grid import load_map

EXPECTED = {
    "mir/mir-1": "rest", "mir/mir-2": "rest", "mir/mir-3": "rest",
    "vda/agv-1": "mqtt", "vda/agv-2": "mqtt",
    "arcl/ld-1": "tcp",
    "modbus/agv-1": "modbus", "modbus/agv-2": "modbus", "modbus/agv-3": "modbus",
}


def test_demo_runs_every_protocol_and_merges_the_maps(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "demo", "--duration", "30", "--plain",
         "--out", str(out), "--port", str(free_port())],
        capture_output=True, text=True, timeout=240,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    robots = summary["robots"]
    for robot, protocol in EXPECTED.items():
        assert robot in robots, f"{robot} never reached the bus"
        assert robots[robot]["protocol"] == protocol
    assert any(k.startswith("sensors/air-1 ") for k in summary["telemetry"]), "the air sensor's telemetry is missing"
    assert any("succeeded" in e for e in summary["commands"])
    assert any("rejected" in e and "sensors/air-1" in e for e in summary["commands"])
    report = json.loads((out / "merge_report.json").read_text())
    assert report["inputs"] == 3 and report["left_out"] == [], report["left_out"]
    merged = load_map(out / "merged_map.yaml")
    assert (merged.cells != -1).sum() > 50_000
    assert f"merged map written to {out / 'merged_map.yaml'}" in res.stdout
