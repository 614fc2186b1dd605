"""The platform consumer example works against a gateway in another process, with Zenoh alone."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from fleetmesh.gateway.testing import free_port

REPO = Path(__file__).resolve().parents[2]


def test_consumer_reads_latest_states_and_commands(tmp_path: Path) -> None:
    port = free_port()
    cfg = tmp_path / "gw.yaml"
    cfg.write_text(
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\nconnectors:\n  - {{type: sim, fleet: s, robots: 2, rate: 10}}\n"
    )
    gw = subprocess.Popen(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(cfg)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(60):
            res = subprocess.run(
                [
                    sys.executable,
                    str(REPO / "examples" / "platform_consumer.py"),
                    "--connect",
                    f"tcp/127.0.0.1:{port}",
                    "--follow",
                    "1",
                    "--command",
                    "s/sim-1",
                    "--action",
                    '{"type": "pause"}',
                ],
                capture_output=True,
                text=True,
                timeout=60,
            )
            if res.returncode == 0 and res.stdout.startswith("2 robots:"):
                break
            time.sleep(0.5)
        assert res.stdout.startswith("2 robots:"), res.stdout + res.stderr
        assert "fleetmesh/robot/s/sim-0/state: moving" in res.stdout
        assert "reply from s/sim-1: succeeded" in res.stdout
        updates = int(res.stdout.strip().splitlines()[-1].split()[0])
        assert updates > 0
    finally:
        gw.terminate()
        gw.wait(20)
