"""`fleetmesh demo --duration`: every simulated robot reaches the bus and a merged map comes out."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from fleetmesh.gateway.testing import free_port
from fleetmesh.mapmerge.grid import load_map

EXPECTED = {
    "mir/mir-1": "rest",
    "mir/mir-2": "rest",
    "mir/mir-3": "rest",
    "vda/agv-1": "mqtt",
    "vda/agv-2": "mqtt",
    "arcl/ld-1": "tcp",
    "modbus/agv-1": "modbus",
    "modbus/agv-2": "modbus",
    "modbus/agv-3": "modbus",
}


def _get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("Content-Type", ""), exc.read()
    except OSError:
        return 0, "", b""


def _robots(view: dict[str, Any]) -> set[str]:
    """Every robot the dashboard lists, on the site map or not."""
    return {f"{r['fleet']}/{r['robot_id']}" for r in view.get("robots", []) + view.get("unregistered", [])}


def test_demo_runs_every_protocol_and_merges_the_maps(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    web = f"http://127.0.0.1:{free_port()}"
    log = (tmp_path / "stdout.txt").open("w+")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fleetmesh.gateway.cli",
            "demo",
            "--duration",
            "30",
            "--plain",
            "--out",
            str(out),
            "--port",
            str(free_port()),
            "--web",
            web.rsplit(":", 1)[1],
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        text=True,
    )
    # while it runs, the web view (the dashboard) serves the page, the robots and the merged map under them
    view: dict[str, Any] = {}
    page, site_map = b"", None
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not (site_map and len(_robots(view)) >= 10):
        status, ctype, body = _get(web + "/api/view")
        if status == 200:
            view = json.loads(body)
            if not page:
                status, ctype, page = _get(web + "/")
                assert status == 200 and ctype.startswith("text/html"), (status, ctype)
            if view["map"] and not site_map:
                status, ctype, body = _get(web + "/api/map")
                assert status == 200 and ctype == "application/json", (status, ctype)
                site_map = json.loads(body)
        time.sleep(0.5)
    proc.wait(timeout=240)
    log.seek(0)
    res = subprocess.CompletedProcess(proc.args, proc.returncode, log.read(), "")
    log.close()
    assert res.returncode == 0, res.stdout[-3000:]
    assert f"in a browser: {web}/" in res.stdout
    assert b"/static/dashboard.js" in page
    assert site_map and site_map["cells"], f"the web view never served the merged map; last view: {view}"
    assert view["map"]["source"] == "fleetmesh/site/site/map"  # the site registration service's map
    assert "registered (" in res.stdout, "no robot was registered in the site frame"
    assert _robots(view) >= set(EXPECTED)
    assert view["header"][:2] == ["FLEET", "ROBOT"]
    assert any("exploration" in line for line in view["notes"]["Map merging"])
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
