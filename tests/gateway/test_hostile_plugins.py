"""Third-party plugins that misbehave, installed the way a real one is (a distribution with an entry point in
the ``fleetmesh`` group), run by the real ``fleetmesh run`` over real Zenoh sessions: none of them may take the
gateway down, hang its stop, or leave the operator without a word."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.testing import free_port
from fleetmesh.schemas import CommandStatus, Custom

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]

PLUGIN = '''
"""A hostile plugin: its connector's `fault` says how it breaks, its egress hangs in open()."""
import asyncio
import sys
import time
from typing import Literal

from fleetmesh.gateway.sdk import Connector, ConnectorConfig, Egress, EgressConfig, hookimpl, reply
from fleetmesh.schemas import CommandStatus, RobotState

if "slow-import" in sys.argv[-1]:
    print("hostile: importing slowly", file=sys.stderr, flush=True)
    time.sleep(120)

RAISES = {"SystemExit": SystemExit, "KeyboardInterrupt": KeyboardInterrupt, "GeneratorExit": GeneratorExit}


class HostileConfig(ConnectorConfig):
    type: Literal["hostile"] = "hostile"
    fault: str = "none"


class Hostile(Connector):
    type_name = "hostile"
    protocol = "test"
    Config = HostileConfig

    async def run(self, context):
        robot = context.robot("h1")
        robot.publish_state(RobotState(robot_id="h1", fleet=robot.fleet))
        if self.config.fault in RAISES:
            print(f"hostile {self.config.fault}: raising", file=sys.stderr, flush=True)
            raise RAISES[self.config.fault]("from the plugin")
        await asyncio.Event().wait()

    async def handle_command(self, robot, command):
        name = command.action.name
        if name in RAISES:
            raise RAISES[name]("from the handler")
        if name == "text":
            return "done"
        if name == "none":
            return None
        return reply(command, CommandStatus.SUCCEEDED, "fine")


class StuckConfig(EgressConfig):
    type: Literal["stuck"] = "stuck"


class Stuck(Egress):
    type_name = "stuck"
    Config = StuckConfig

    async def open(self):
        print("stuck egress: opening forever", file=sys.stderr, flush=True)
        await asyncio.Event().wait()

    def encode(self, key, model):
        return []


@hookimpl
def fleetmesh_connectors():
    return [Hostile]


@hookimpl
def fleetmesh_egresses():
    return [Stuck]
'''


@pytest.fixture
def hostile_env(tmp_path: Path) -> dict[str, str]:
    """The environment of a process that has the hostile plugin installed (a distribution on PYTHONPATH)."""
    dist = tmp_path / "fleetmesh_hostile-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fleetmesh-hostile\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fleetmesh]\nhostile = fleetmesh_hostile_mod\n")
    (tmp_path / "fleetmesh_hostile_mod.py").write_text(PLUGIN)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}


def write_config(folder: Path, name: str, body: str, port: int | None = None) -> Path:
    path = folder / name
    path.write_text(
        f"gateway: {{id: hostile, restart: {{initial: 0.05, maximum: 0.2}}}}\n"
        f"bus: {{listen: [tcp/127.0.0.1:{port or free_port()}]}}\n" + textwrap.dedent(body)
    )
    return path


def read_until(proc: subprocess.Popen[str], *needles: str) -> str:
    """stderr of ``proc`` up to the line holding each of ``needles`` (or its end)."""
    assert proc.stderr is not None
    seen = ""
    while not all(n in seen for n in needles):
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
    return seen


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
@pytest.mark.parametrize("phase", ["slow-import", "stuck-egress"])
def test_a_stop_during_start_up_is_one_line_and_exit_0(
    tmp_path: Path, hostile_env: dict[str, str], sig: signal.Signals, phase: str
) -> None:
    """SIGTERM while the gateway started (a plugin importing slowly, an egress whose open() never returns) ended
    the process with 143 and no word (SIGINT: 130, no word); the start is now stopped, what it had started
    stopped with it (its robots published offline), in one line and exit 0, as a stop once it serves."""
    config = write_config(
        tmp_path,
        f"{phase}.yaml",
        """
        platforms: [{id: erp, insecure: true, egress: {type: stuck}}]
        connectors: [{type: sim, fleet: f, robots: 1}]
        """,
    )
    proc = subprocess.Popen([*CLI, "run", str(config)], stderr=subprocess.PIPE, text=True, env=hostile_env)
    try:
        waited = "hostile: importing slowly" if phase == "slow-import" else "stuck egress: opening forever"
        before = read_until(proc, waited, *(["online: connected"] if phase == "stuck-egress" else []))
        assert waited in before, before
        proc.send_signal(sig)
        rest = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
    assert proc.returncode == 0, before + rest
    assert rest.strip().splitlines()[-1] == f"fleetmesh: {sig.name} during start-up: stopped", rest
    assert "Traceback" not in before + rest
    if phase == "stuck-egress":
        assert "f/sim-0 offline: gateway stopping" in rest, rest
