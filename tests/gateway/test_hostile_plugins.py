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
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import BusConfig, ConnectorConfig
from fleetmesh.gateway.contracts.connector import MAX_MESSAGE_BYTES, Connector, ConnectorContext
from fleetmesh.gateway.engine.runtime import STOP_TIMEOUT
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.testing import consumer_bus, free_port, registry_with, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, Custom, Reading, RobotState, Telemetry

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]

PLUGIN = '''
"""A hostile plugin: its connector's `fault` says how it breaks, its egress hangs in open()."""
import asyncio
import sys
import time
from typing import Literal

from pydantic import field_validator

from fleetmesh.gateway.sdk import Connector, ConnectorConfig, Egress, EgressConfig, hookimpl, reply
from fleetmesh.schemas import CommandStatus, RobotState

if "slow-import" in sys.argv[-1]:
    print("hostile: importing slowly", file=sys.stderr, flush=True)
    time.sleep(120)

RAISES = {"SystemExit": SystemExit, "KeyboardInterrupt": KeyboardInterrupt, "GeneratorExit": GeneratorExit}


class HostileConfig(ConnectorConfig):
    type: Literal["hostile"] = "hostile"
    fault: str = "none"

    @field_validator("fault")
    @classmethod
    def _check(cls, fault):
        if fault == "check-raises":
            raise RuntimeError("the check has a bug")
        if fault == "check-exits":
            sys.exit("the check quits")
        return fault


class Hostile(Connector):
    type_name = "hostile"
    protocol = "test"
    Config = HostileConfig
    blocked = False

    def __init__(self, config):
        super().__init__(config)
        if config.fault == "init-exits":
            sys.exit("the constructor quits")

    async def run(self, context):
        robot = context.robot("h1")
        robot.publish_state(RobotState(robot_id="h1", fleet=robot.fleet))
        if self.config.fault == "block" and not Hostile.blocked:
            Hostile.blocked = True
            print("hostile block: sleeping on the loop", file=sys.stderr, flush=True)
            time.sleep(3)
        if self.config.fault in RAISES:
            print(f"hostile {self.config.fault}: raising", file=sys.stderr, flush=True)
            raise RAISES[self.config.fault]("from the plugin")
        await asyncio.Event().wait()

    async def close(self):
        if self.config.fault == "close-hangs":
            print("hostile close-hangs: closing forever", file=sys.stderr, flush=True)
            await asyncio.Event().wait()
        if self.config.fault == "close-exits":
            sys.exit("the connector's close quits")

    async def handle_command(self, robot, command):
        name = command.action.name
        if name in RAISES:
            raise RAISES[name]("from the handler")
        if name == "text":
            return "done"
        if name == "none":
            return None
        if name == "other":
            return reply(command.model_copy(update={"id": "c-other", "robot_id": "h2"}), CommandStatus.SUCCEEDED)
        return reply(command, CommandStatus.SUCCEEDED, "fine")


class FaultyConfig(EgressConfig):
    type: Literal["faulty"] = "faulty"
    fault: Literal["stuck", "exits"] = "stuck"
    encode_exits: bool = False


class Faulty(Egress):
    """stuck: its open() never returns; exits: its background task calls sys.exit()."""

    type_name = "faulty"
    Config = FaultyConfig

    async def open(self):
        if self.config.fault == "exits":
            self.spawn(self._quit(), "quit")
            return
        print("stuck egress: opening forever", file=sys.stderr, flush=True)
        await asyncio.Event().wait()

    async def _quit(self):
        await asyncio.sleep(0.2)
        sys.exit("the egress quits")

    def encode(self, key, model):
        if self.config.encode_exits:
            sys.exit("encode quits")
        return []

    def on_command(self, command, reply):
        if self.config.encode_exits:
            sys.exit("observer quits")


@hookimpl
def fleetmesh_connectors():
    return [Hostile]


@hookimpl
def fleetmesh_egresses():
    return [Faulty]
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


def wait_for(log: Path, proc: subprocess.Popen[str], *needles: str, times: int = 1, timeout: float = 60) -> str:
    """The text of ``log`` once it holds each of ``needles`` (``times`` times), or once ``proc`` ended or
    ``timeout`` passed."""
    deadline = time.monotonic() + timeout
    while True:
        text = log.read_text()
        if all(text.count(n) >= times for n in needles) or proc.poll() is not None or time.monotonic() > deadline:
            return text
        time.sleep(0.05)


@contextmanager
def gateway(config: Path, env: dict[str, str]) -> Iterator[tuple[subprocess.Popen[str], Path]]:
    """``fleetmesh run config`` in its own process, its stderr in a file; killed at the end if still running."""
    log = config.with_suffix(".log")
    with log.open("w") as err:
        proc = subprocess.Popen([*CLI, "run", str(config)], stderr=err, text=True, env=env)
    try:
        yield proc, log
    finally:
        proc.kill()
        proc.wait(30)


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
        platforms: [{id: erp, insecure: true, egress: {type: faulty}}]
        connectors: [{type: sim, fleet: f, robots: 1}]
        """,
    )
    waited = "hostile: importing slowly" if phase == "slow-import" else "stuck egress: opening forever"
    with gateway(config, hostile_env) as (proc, log):
        before = wait_for(log, proc, waited, *(["online: connected"] if phase == "stuck-egress" else []))
        assert waited in before, before
        proc.send_signal(sig)
        proc.wait(60)
    err = log.read_text()
    assert proc.returncode == 0, err
    assert err.strip().splitlines()[-1] == f"fleetmesh: {sig.name} during start-up: stopped", err
    assert "Traceback" not in err
    if phase == "stuck-egress":
        assert "f/sim-0 offline: gateway stopping" in err, err


FAULTS = ("SystemExit", "KeyboardInterrupt", "GeneratorExit")


def test_an_egress_task_that_calls_sys_exit_ends_that_task_not_the_gateway(
    tmp_path: Path, hostile_env: dict[str, str]
) -> None:
    """An egress's background task (Egress.spawn) calling sys.exit() ended the gateway; its encode() doing so
    was a crash of the connector that published, its on_command() lost the command's reply. Each is now that
    egress's failure, logged, and the gateway serves on until it is stopped."""
    config = write_config(
        tmp_path,
        "exits.yaml",
        "platforms: [{id: erp, insecure: true, command: ['**'], egress: {type: faulty, fault: exits, encode_exits: true}}]\n"
        "connectors: [{type: sim, fleet: f}]\n",
    )
    port = int(config.read_text().split("tcp/127.0.0.1:")[1].split("]")[0])
    with gateway(config, hostile_env) as (proc, log):
        err = wait_for(log, proc, "egress erp: quit stopped", "cannot encode")
        assert "PluginExit('SystemExit: the egress quits')" in err, err
        assert "SystemExit: encode quits" in err and "crashed" not in err, err
        assert proc.poll() is None, err

        async def command() -> CommandStatus:
            async with Bus(BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as bus:
                return (await FleetClient(bus, "erp").send("f", "sim-0", Custom(name="anything"), timeout=20)).status

        assert asyncio.run(command()) is not CommandStatus.UNREACHABLE
        assert "a command observer failed" in wait_for(log, proc, "a command observer failed"), log.read_text()
        proc.terminate()
        proc.wait(60)
    assert proc.returncode == 0, log.read_text()
    assert "f/sim-0 offline: gateway stopping" in log.read_text()


def test_base_exceptions_and_bad_replies_of_a_connector_stay_its_own(
    tmp_path: Path, hostile_env: dict[str, str]
) -> None:
    """A connector's run() raising SystemExit ended the gateway (exit 3, no word), KeyboardInterrupt ended it with
    a traceback, GeneratorExit ended the connector unseen (never restarted, /readyz still "running"); a command
    handler raising SystemExit or KeyboardInterrupt ended the gateway too, one returning no CommandReply left the
    platform a bare query error, one returning another command's reply handed the platform that one. Each is now that connector's crash (restarted with backoff) or a ``failed``
    reply, and the other connectors' robots and commands go on."""
    port = free_port()
    blocks = "".join(f"  - {{type: hostile, name: {f}, fleet: {f}, fault: {f}}}\n" for f in FAULTS)
    config = write_config(
        tmp_path,
        "faults.yaml",
        f"""\
platforms: [{{id: p, insecure: true, command: ["**"]}}]
connectors:
  - {{type: hostile, name: calm, fleet: h}}
  - {{type: sim, fleet: f, robots: 1}}
{blocks}""",
        port,
    )
    with gateway(config, hostile_env) as (proc, log):
        crashed = [f"connector {f} crashed ({f}" for f in FAULTS]
        err = wait_for(log, proc, "h/h1 online", *crashed)
        assert all(c in err for c in crashed), err
        assert proc.poll() is None, err

        async def commands() -> dict[str, tuple[CommandStatus, str]]:
            async with Bus(BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as bus:
                client = FleetClient(bus, "p")
                out = {}
                for name in [*FAULTS[:2], "text", "none", "other", "fine"]:
                    result = await client.send("h", "h1", Custom(name=name), timeout=20)
                    out[name] = (result.status, result.message or "")
                sim = await client.send("f", "sim-0", Custom(name="anything"), timeout=20)
                out["sim"] = (sim.status, sim.message or "")
                return out

        replies = asyncio.run(commands())
        assert proc.poll() is None, log.read_text()
        for name in FAULTS[:2]:
            assert replies[name] == (CommandStatus.FAILED, f"{name}: from the handler"), replies
        assert replies["text"] == (CommandStatus.FAILED, "calm answered str, not a reply"), replies
        assert replies["none"] == (CommandStatus.FAILED, "calm answered NoneType, not a reply"), replies
        assert replies["other"] == (
            CommandStatus.FAILED,
            "calm answered with the reply of command 'c-other' to h/h2",
        ), replies
        assert replies["fine"] == (CommandStatus.SUCCEEDED, "fine"), replies
        assert replies["sim"][0] is not CommandStatus.UNREACHABLE, replies
        restarted = wait_for(log, proc, *(f"connector {f} crashed ({f}" for f in FAULTS), times=2)
        for f in FAULTS:  # crashed again and again: restarted each time
            assert restarted.count(f"connector {f} crashed ({f}") >= 2, restarted
        proc.terminate()
        proc.wait(60)
    err = log.read_text()
    assert proc.returncode == 0, err
    assert "f/sim-0 offline: gateway stopping" in err and "h/h1 offline: gateway stopping" in err, err
    assert "connector calm answered command" in err and "with str, not a CommandReply" in err, err


def test_a_connector_blocking_the_loop_is_named_in_the_log_and_the_others_go_on(
    tmp_path: Path, hostile_env: dict[str, str]
) -> None:
    """A plugin's time.sleep on the event loop held every connector, command and reply, and the log said
    nothing (only /healthz, if anyone asked): a watchdog thread now logs the stall past ``max_loop_lag`` once,
    with the file and line the loop is stuck in. The loop can only go on once the call returns: then the other
    connectors' robots and commands do."""
    port = free_port()
    config = write_config(
        tmp_path,
        "block.yaml",
        """\
metrics: {listen: "127.0.0.1:0", max_loop_lag: 1}
platforms: [{id: p, insecure: true, command: ["**"]}]
connectors:
  - {type: sim, fleet: f, robots: 1}
  - {type: hostile, name: sleeper, fleet: h, fault: block}
""",
        port,
    )
    with gateway(config, hostile_env) as (proc, log):
        err = wait_for(log, proc, "event loop blocked for")
        [line] = [x for x in err.splitlines() if "event loop blocked for" in x]
        assert "fleetmesh_hostile_mod.py:" in line and "(run)" in line, line

        async def command() -> CommandStatus:
            async with Bus(BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as bus:
                return (await FleetClient(bus, "p").send("f", "sim-0", Custom(name="anything"), timeout=20)).status

        assert asyncio.run(command()) is not CommandStatus.UNREACHABLE
        proc.terminate()
        proc.wait(60)
    err = log.read_text()
    assert proc.returncode == 0, err
    assert err.count("event loop blocked for") == 1, err


class HugeConfig(ConnectorConfig):
    type: Literal["huge"] = "huge"


class Huge(Connector):
    """Publishes a state and a telemetry message past the bound, then a state within it."""

    type_name = "huge"
    protocol = "test"
    Config = HugeConfig

    async def run(self, context: ConnectorContext) -> None:
        robot = context.robot("b1")
        big = "x" * 5_000_000  # 10 MB went out too
        robot.publish_state(RobotState(robot_id="b1", fleet=robot.fleet, task_id=big))
        robot.publish_telemetry(
            Telemetry(robot_id="b1", fleet=robot.fleet, name="air", readings=[Reading(name="log", value=big)])
        )
        robot.publish_state(RobotState(robot_id="b1", fleet=robot.fleet, task_id="small"))
        await asyncio.Event().wait()


async def test_a_state_or_telemetry_past_the_bound_is_rejected_and_counted() -> None:
    """A connector's 10 MB state went to every subscriber, the last-value cache and each platform's buffer;
    past MAX_MESSAGE_BYTES of JSON it is rejected (``too_large``, counted, logged rate-limited), and the
    robot's next state goes out as usual."""
    async with running_gateway("connectors: [{type: huge, fleet: h}]", plugins=registry_with(Huge)) as gw:
        async with consumer_bus(gw) as bus:
            stats = await wait_until(
                lambda: (
                    gw.stats.as_dict()["connectors"]["huge"]["rejected"].get("too_large") == 2 and gw.stats.as_dict()
                ),
                message="two rejections",
            )
            assert f"at most {MAX_MESSAGE_BYTES}" in stats["connectors"]["huge"]["last_error"]
            states = await FleetClient(bus).states()
        assert [s.task_id for s in states.values()] == ["small"], states
        assert gw.contexts["huge"].robots[("h", "b1")].last_state.task_id == "small"  # type: ignore[union-attr]


def test_a_close_that_hangs_or_exits_does_not_hold_or_end_the_stop(tmp_path: Path, hostile_env: dict[str, str]) -> None:
    """Gateway.stop awaited every connector's close() without a bound: one that never returned held the stop
    forever (SIGTERM did nothing more); one calling sys.exit() skipped every close after it. Each close now
    has STOP_TIMEOUT, and its failure is logged: the other connectors are closed and the bus too."""
    config = write_config(
        tmp_path,
        "close.yaml",
        """\
connectors:
  - {type: hostile, name: hangs, fleet: a, fault: close-hangs}
  - {type: hostile, name: exits, fleet: b, fault: close-exits}
  - {type: sim, fleet: f}
""",
    )
    with gateway(config, hostile_env) as (proc, log):
        wait_for(log, proc, "f/sim-0 online")
        proc.terminate()
        proc.wait(60)
    err = log.read_text()
    assert proc.returncode == 0, err
    assert f"closing connector hangs did not finish within {STOP_TIMEOUT:.0f} s; leaving it" in err, err
    assert "closing connector exits failed" in err and "the connector's close quits" in err, err
    assert "f/sim-0 offline: gateway stopping" in err, err


def test_a_plugin_config_check_or_constructor_that_raises_or_exits_is_one_line(
    tmp_path: Path, hostile_env: dict[str, str]
) -> None:
    """A plugin's Config validator raising a RuntimeError ended `fleetmesh validate` and `run` in a traceback,
    one calling sys.exit() ended them with its message and no position; a constructor's sys.exit() ended the
    start without "cannot start". Each is now a positioned config error, or the one start line."""
    config = write_config(
        tmp_path,
        "checks.yaml",
        """\
connectors:
  - {type: hostile, fleet: a, fault: check-raises}
  - {type: hostile, fleet: b, fault: check-exits}
""",
    )
    res = subprocess.run([*CLI, "validate", str(config)], capture_output=True, text=True, env=hostile_env, timeout=60)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.splitlines() == [
        f"{config}:4:5: connectors[0]: the hostile plugin failed to check this block: RuntimeError: the check has a bug",
        f"{config}:5:5: connectors[1]: the hostile plugin failed to check this block: SystemExit: the check quits",
    ], res.stderr
    config = write_config(
        tmp_path, "init.yaml", "connectors: [{type: hostile, name: quits, fleet: a, fault: init-exits}]\n"
    )
    run = subprocess.run([*CLI, "run", str(config)], capture_output=True, text=True, env=hostile_env, timeout=60)
    assert run.returncode == 1, run.stderr
    assert run.stderr.strip().splitlines()[-1] == (
        "fleetmesh: cannot start: connector quits: SystemExit: the constructor quits"
    ), run.stderr
