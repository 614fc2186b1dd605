"""The CLI against a gateway in another process, over a real Zenoh session on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleetmesh.gateway.testing import free_port

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]


@pytest.fixture
def gateway_process(tmp_path: Path) -> Iterator[str]:
    port = free_port()
    config = tmp_path / "gw.yaml"
    config.write_text(f"""
gateway: {{id: cli-test}}
bus: {{listen: [tcp/127.0.0.1:{port}]}}
connectors:
  - {{type: sim, fleet: demo, robots: 3, rate: 10}}
""")
    proc = subprocess.Popen([*CLI, "run", str(config)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait for the gateway to listen
            probe = subprocess.run([*CLI, "watch", "--once", "-e", endpoint], capture_output=True, text=True)
            if "3 robots, 3 online" in probe.stdout:
                break
            time.sleep(0.3)
        yield endpoint
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert "offline: gateway stopping" in out


def test_watch_and_send(gateway_process: str) -> None:
    watch = subprocess.run([*CLI, "watch", "--once", "-e", gateway_process], capture_output=True, text=True)
    lines = watch.stdout.splitlines()
    assert lines[0].split()[:5] == ["FLEET", "ROBOT", "PROTOCOL", "PRESENCE", "STATE"]
    rows = [line.split() for line in lines[1:4]]
    assert [r[1] for r in rows] == ["sim-0", "sim-1", "sim-2"]
    assert all(r[2] == "sim" and r[3] == "online" and r[4] == "moving" for r in rows)
    counters = next(line for line in lines if line.startswith("cli-test/sim: received "))
    assert int(counters.split("received ")[1].split(",")[0]) > 0

    sent = subprocess.run([*CLI, "send", "demo/sim-1", "pause", "-e", gateway_process], capture_output=True, text=True)
    assert sent.returncode == 0, sent.stderr
    assert json.loads(sent.stdout)["status"] == "succeeded"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        watch = subprocess.run([*CLI, "watch", "--once", "-e", gateway_process], capture_output=True, text=True)
        if any(line.split()[1:2] == ["sim-1"] and "paused" in line for line in watch.stdout.splitlines()):
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"sim-1 never showed paused:\n{watch.stdout}")

    refused = subprocess.run([*CLI, "send", "demo/sim-1", "dock", "-e", gateway_process], capture_output=True, text=True)
    assert refused.returncode == 1 and json.loads(refused.stdout)["status"] == "rejected"
    nobody = subprocess.run([*CLI, "send", "demo/ghost", "pause", "--timeout", "1", "-e", gateway_process],
                            capture_output=True, text=True)
    assert nobody.returncode == 1 and json.loads(nobody.stdout)["status"] == "unreachable"


def test_schema_and_version() -> None:
    out = subprocess.run([*CLI, "schema", "robot_state"], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout)["title"] == "RobotState"
    cfg = subprocess.run([*CLI, "schema", "config"], capture_output=True, text=True, check=True)
    schema = json.loads(cfg.stdout)
    variants = schema["properties"]["connectors"]["items"]["oneOf"]
    assert {"$ref": "#/$defs/SimConfig_sim"} in variants
    bad = subprocess.run([*CLI, "schema", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and "known:" in bad.stderr
    ver = subprocess.run([*CLI, "--version"], capture_output=True, text=True, check=True)
    assert ver.stdout.startswith("fleetmesh 0.1.0")


def test_every_command_has_help() -> None:
    for cmd in ("run", "validate", "plugins", "schema", "watch", "send"):
        out = subprocess.run([*CLI, cmd, "--help"], capture_output=True, text=True, check=True)
        assert out.stdout.startswith(f"usage: fleetmesh {cmd}")
        assert len(out.stdout.splitlines()) > 4
