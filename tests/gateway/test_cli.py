"""The CLI against a gateway in another process, over a real Zenoh session on loopback."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.gateway.cli import send_action
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus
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
    deadline = time.monotonic() + 60  # a bound for a stalled run, not a timing
    while time.monotonic() < deadline:
        watch = subprocess.run([*CLI, "watch", "--once", "-e", gateway_process], capture_output=True, text=True)
        if any(line.split()[1:2] == ["sim-1"] and "paused" in line for line in watch.stdout.splitlines()):
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"sim-1 never showed paused:\n{watch.stdout}")

    refused = subprocess.run(
        [*CLI, "send", "demo/sim-1", "dock", "-e", gateway_process], capture_output=True, text=True
    )
    assert refused.returncode == 1 and json.loads(refused.stdout)["status"] == "rejected"
    nobody = subprocess.run(
        [*CLI, "send", "demo/ghost", "pause", "--timeout", "1", "-e", gateway_process], capture_output=True, text=True
    )
    assert nobody.returncode == 1 and json.loads(nobody.stdout)["status"] == "unreachable"


def test_watch_into_a_pipe_closed_early_exits_quietly(gateway_process: str) -> None:
    """``fleetmesh watch | head -n 3``: the reader goes away; watch stops without a BrokenPipe traceback."""
    shell = subprocess.run(
        f"{' '.join(CLI)} watch --interval 0.05 -e {gateway_process} | head -n 3",
        shell=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert shell.stdout.splitlines()[0].startswith("FLEET")
    assert shell.stderr == "", shell.stderr
    watch = subprocess.Popen(
        [*CLI, "watch", "--interval", "0.05", "-e", gateway_process],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert watch.stdout is not None and watch.stdout.readline().startswith("FLEET")
    watch.stdout.close()
    _, err = watch.communicate(timeout=30)
    assert watch.returncode == 0 and err == "", err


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


# ---------------------------------------------------------------------- a failed start


def _corrupt_buffer(tmp_path: Path) -> tuple[str, str]:
    path = tmp_path / "erp.sqlite"
    path.write_bytes(b"this is no SQLite database " * 200)
    return f"buffer: {{path: {path}}}", str(path)


def _unusable_folder(tmp_path: Path) -> tuple[str, str]:
    (tmp_path / "a-file").write_text("not a folder")
    return f"buffer: {{path: {tmp_path}/a-file/erp.sqlite}}", str(tmp_path / "a-file")


def _busy_port(tmp_path: Path) -> tuple[str, str]:
    port = free_port()
    busy = socket.socket()
    busy.bind(("127.0.0.1", port))
    busy.listen()
    _held.append(busy)
    return f"listen: 127.0.0.1:{port}\n      buffer: {{path: {tmp_path}/erp.sqlite}}", str(port)


_held: list[socket.socket] = []
ERP_TOKEN = "erp-token-c41f7e"  # the platform's secret, in the gateway's environment only


@pytest.mark.parametrize("cause", [_corrupt_buffer, _unusable_folder, _busy_port], ids=lambda f: f.__name__[1:])
@pytest.mark.parametrize("level", ["error", "info"])
def test_a_failed_start_stops_everything_and_exits_with_one_line(tmp_path: Path, cause: Any, level: str) -> None:
    """A corrupt buffer file, an unusable buffer folder or a busy port: the start fails after the connectors and
    the bus are up; the process must undo all of it and exit non-zero with one line naming the culprit."""
    egress, culprit = cause(tmp_path)
    observer_port, gw_port = free_port(), free_port()
    config = tmp_path / "gw.yaml"
    config.write_text(f"""
gateway: {{id: failing}}
bus: {{listen: [tcp/127.0.0.1:{gw_port}], connect: [tcp/127.0.0.1:{observer_port}]}}
connectors:
  - {{type: sim, fleet: demo, robots: 3, rate: 50}}
platforms:
  - id: erp
    token_env: ERP_TOKEN
    read: ["**"]
    command: ["**"]
    egress:
      type: webhook
      url: http://127.0.0.1:{free_port()}/hook
      {egress}
""")
    seen: list[tuple[str, bool]] = []

    async def observe() -> tuple[subprocess.CompletedProcess[str], list[str], list[str]]:
        async with Bus(BusConfig(mode="router", listen=[f"tcp/127.0.0.1:{observer_port}"])) as bus:
            bus.watch_liveliness("fleetmesh/**", lambda key, alive: seen.append((key, alive)))
            proc = await asyncio.create_subprocess_exec(
                *CLI,
                "run",
                str(config),
                "--log-level",
                level,
                env={**os.environ, "ERP_TOKEN": ERP_TOKEN},
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
            )
            try:
                async with asyncio.timeout(30):  # a hang is the defect: bounded
                    out, err = await proc.communicate()
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            await asyncio.sleep(0.5)  # let token withdrawals that are still on the way arrive
            done = subprocess.CompletedProcess(["fleetmesh", "run"], proc.returncode or 0, out.decode(), err.decode())
            return done, await bus.alive("fleetmesh/**"), [k for k, alive in seen if alive]

    try:
        run, alive, appeared = asyncio.run(observe())
    finally:
        for s in _held:
            s.close()
        _held.clear()
    assert run.returncode == 1, run
    assert "Traceback" not in run.stderr and ERP_TOKEN not in run.stderr + run.stdout
    errors = [line for line in run.stderr.splitlines() if line.startswith("fleetmesh: cannot start")]
    assert len(errors) == 1 and culprit in errors[0] and "erp" in errors[0], run.stderr
    if level == "error":
        assert run.stderr.splitlines() == errors  # nothing else on stderr
    assert alive == []  # no robot, no gateway left "online" on the bus
    assert "fleetmesh/gateway/failing" in appeared  # (the session had joined the observer's bus)
    with socket.socket() as probe:  # the bus port is free again
        probe.bind(("127.0.0.1", gw_port))


@pytest.mark.parametrize("fault", ["busy port", "garbage certificate"])
def test_a_metrics_endpoint_that_cannot_start_is_named_in_the_one_line(tmp_path: Path, fault: str) -> None:
    # both used to read "cannot start: bus: ..." (the step before), a certificate error without its file
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1] if fault == "busy port" else free_port()
    (tmp_path / "garbage.pem").write_text("no certificate\n")
    tls = "" if fault == "busy port" else ", tls: {cert: garbage.pem, key: garbage.pem}"
    config = tmp_path / "gw.yaml"
    config.write_text(
        f"gateway: {{id: g}}\nbus: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n"
        f'metrics: {{listen: "127.0.0.1:{port}"{tls}}}\nconnectors:\n  - {{type: sim, fleet: f, robots: 1}}\n'
    )
    try:
        run = subprocess.run([*CLI, "run", str(config)], capture_output=True, text=True, timeout=60)
    finally:
        busy.close()
    assert run.returncode == 1
    [line] = run.stderr.strip().splitlines()
    assert line.startswith("fleetmesh: cannot start: metrics endpoint: "), line
    culprit = f"cannot listen on 127.0.0.1:{port}" if fault == "busy port" else f"{tmp_path / 'garbage.pem'}"
    assert culprit in line and line.count("cannot listen") <= 1, line


def test_a_second_sigterm_during_a_slow_stop_exits_at_once_in_one_line(tmp_path: Path) -> None:
    """A peer that accepts and never speaks holds the bus's close for seconds; a second SIGTERM (or Ctrl-C)
    then was ignored, the operator left to wait or to SIGKILL. It exits at once, 128 + the signal, in one line."""
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen()
    config = tmp_path / "gw.yaml"
    config.write_text(
        f"gateway: {{id: slow-stop}}\nbus: {{listen: [tcp/127.0.0.1:{free_port()}], "
        f"connect: [tcp/127.0.0.1:{mute.getsockname()[1]}]}}\nconnectors:\n  - {{type: sim, fleet: f, robots: 1}}\n"
    )
    proc = subprocess.Popen([*CLI, "run", str(config)], stderr=subprocess.PIPE, text=True)
    try:
        err = ""
        while "online: connected" not in err and proc.poll() is None:
            err += proc.stderr.readline()  # type: ignore[union-attr]
        proc.terminate()
        while "offline: gateway stopping" not in err and proc.poll() is None:
            err += proc.stderr.readline()  # type: ignore[union-attr]
        proc.terminate()  # the second, while the bus closes
        rest = proc.communicate(timeout=30)[1]
    finally:
        proc.kill()
        mute.close()
    assert proc.returncode == 128 + signal.SIGTERM, err + rest
    assert rest.strip().splitlines()[-1] == "fleetmesh: SIGTERM during the stop: exiting at once", rest
    assert "Traceback" not in err + rest


def test_an_egress_that_cannot_be_built_is_named_in_the_one_line(tmp_path: Path) -> None:
    """The dashboard loads its certificate when it is built: the line read 'cannot start: egress: ...',
    naming neither the platform nor the egress."""
    (tmp_path / "garbage.pem").write_text("no certificate\n")
    config = tmp_path / "gw.yaml"
    config.write_text(
        f"gateway: {{id: g}}\nbus: {{listen: [tcp/127.0.0.1:{free_port()}]}}\n"
        "connectors:\n  - {type: sim, fleet: f, robots: 1}\n"
        f"platforms:\n  - id: dash\n    read: ['**']\n    egress:\n      type: dashboard\n"
        f"      listen: 127.0.0.1:{free_port()}\n      tls: {{cert: garbage.pem, key: garbage.pem}}\n"
    )
    run = subprocess.run([*CLI, "run", str(config), "--log-level", "error"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    [line] = run.stderr.strip().splitlines()
    assert line.startswith("fleetmesh: cannot start: platform dash: egress dashboard: "), line
    assert str(tmp_path / "garbage.pem") in line, line


def test_run_of_a_file_with_thousands_of_problems_prints_the_first_ones(tmp_path: Path) -> None:
    """``fleetmesh run`` printed every problem: a file of 2,000 bad blocks gave 2,000 lines to the journal at each
    restart. It prints the first 10, how many more, and the command that lists them all (validate still does)."""
    config = tmp_path / "gw.yaml"
    config.write_text(
        "connectors:\n" + "".join(f"  - {{type: sim, name: s{i}, fleet: f, robots: -1}}\n" for i in range(2000))
    )
    run = subprocess.run([*CLI, "run", str(config)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 1
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 11 and lines[0].startswith(f"{config}:2:"), lines[:2]
    assert lines[-1] == f"... and 1990 more; 'fleetmesh validate {config}' lists them all", lines[-1]
    validate = subprocess.run([*CLI, "validate", str(config)], capture_output=True, text=True, timeout=120)
    assert validate.returncode == 1 and len(validate.stderr.strip().splitlines()) == 2000


# ---------------------------------------------------------------------- hostile arguments

HOSTILE_ARGS: dict[str, tuple[list[str], int, str]] = {
    # name: (arguments, exit code, what the last line of stderr says)
    "wildcard robot": (["send", "f/*", "pause"], 2, "robot id '*' is not a valid key segment"),
    "wildcard fleet": (["send", "**/r1", "pause"], 2, "fleet '**' is not a valid key segment"),
    "three segments": (["send", "f/r1/x", "pause"], 2, "robot id 'r1/x' is not a valid key segment"),
    "no robot": (["send", "f", "pause"], 2, "ROBOT must be <fleet>/<robot>"),
    "NaN timeout": (["send", "f/r1", "pause", "--timeout", "nan"], 2, "'nan': seconds must be above 0"),
    "negative timeout": (["send", "f/r1", "pause", "--timeout", "-1"], 2, "'-1': seconds must be above 0"),
    "huge timeout": (["status", "--timeout", "1e308"], 2, "'1e308': seconds must be above 0"),
    "infinite duration": (["run", "gw.yaml", "--duration", "inf"], 2, "'inf': seconds must be above 0"),
    "zero interval": (["watch", "--interval", "0"], 2, "'0': seconds must be above 0"),
    "word interval": (["watch", "--interval", "soon"], 2, "'soon' is not a number of seconds"),
    "NaN pose": (["send", "f/r1", "move_to", "x=NaN", "y=1"], 2, "bad action 'move_to': pose.x: Input should be"),
    "bad endpoint (send)": (["send", "f/r1", "pause", "-e", "garbage"], 1, "fleetmesh: cannot open the Zenoh session"),
    "bad endpoint (watch)": (["watch", "--once", "-e", "garbage"], 1, "fleetmesh: cannot open the Zenoh session"),
    "deep parameter": (["send", "f/r1", "move_to", "x=" + "[" * 3000, "y=1"], 2, "bad action 'move_to': pose.x:"),
    "unset token variable": (
        ["send", "f/r1", "pause", "--platform", "p", "--token-env", "FM_T_NOT_SET_ANYWHERE"],
        2,
        "--token-env: 'FM_T_NOT_SET_ANYWHERE' is not set",
    ),
    "NaN demo": (["demo", "--duration", "nan"], 2, "'nan': seconds must be above 0"),
    "demo port": (["demo", "--port", "99999"], 2, "'99999': a port is 1 to 65535"),
    "negative dashboard": (["dashboard", "--duration", "-1"], 2, "'-1': seconds must be above 0"),
}


def test_hostile_arguments_exit_non_zero_in_one_line() -> None:
    """Each of these ended in a traceback (a NaN, negative or huge timeout reached Zenoh, a wildcard robot the
    key builder, a bad endpoint the session) or was taken (a zero interval redraws in a busy loop, an infinite
    duration never ends): each is now refused, non-zero, with one line saying what is wrong."""
    for name, (args, code, says) in HOSTILE_ARGS.items():
        res = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)
        assert "Traceback" not in res.stderr, (name, res.stderr[-2000:])
        assert res.returncode == code, (name, res.returncode, res.stderr)
        last = res.stderr.strip().splitlines()[-1]
        assert says in last, (name, last)
        said = [
            line for line in res.stderr.splitlines() if not line.startswith(("usage:", " "))
        ]  # not argparse's usage
        assert said == [last], (name, res.stderr)


@pytest.mark.parametrize("command", [["schema", "config"], ["plugins"], ["schema", "robot_state"]])
def test_output_that_cannot_be_written_is_one_line(command: list[str]) -> None:
    """Into a full disk (/dev/full) the command ended in a traceback of print(); it is one line, exit 1."""
    with open("/dev/full", "w") as full:
        res = subprocess.run([*CLI, *command], stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    assert res.returncode == 1 and res.stderr == "fleetmesh: [Errno 28] No space left on device\n", res.stderr


PARAM_KEYS = st.sampled_from(["x", "y", "theta", "frame_id", "pose", "goal", "linear", "angular", "name", "params"])
PARAM_VALUES = st.one_of(
    st.text(max_size=30),
    st.sampled_from(["NaN", "1e999", "[1,2]", "{}", "null", "true", '{"a":{"b":[1]}}', "9" * 5000]),
    st.integers(1, 5000).map(lambda n: "[" * n + "]" * n),
)


@settings(max_examples=300, deadline=None)
@given(
    action=st.one_of(st.sampled_from(["move_to", "move_to_goal", "velocity", "pause", "custom"]), st.text(max_size=20)),
    params=st.lists(
        st.one_of(st.tuples(st.one_of(PARAM_KEYS, st.text(max_size=8)), PARAM_VALUES).map("=".join), st.text()),
        max_size=5,
    ),
)
def test_send_parameters_make_an_action_or_one_line_why_not(action: str, params: list[str]) -> None:
    """A parameter nested 2000 deep ended `fleetmesh send` in a RecursionError traceback (json.loads);
    whatever the words, they make an action or a ValueError of one line."""
    try:
        send_action(action, params)
    except ValueError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 400, str(exc)


def test_a_failed_start_never_prints_a_value_from_the_environment(tmp_path: Path) -> None:
    """A secret set at the wrong key of the raw `zenoh:` block came back in the start's one line (Zenoh says
    `invalid type: string "<value>"`): it is shown as written, `${NAME}`, as validation errors show it."""
    secret = "zenoh-pw-8d1c2b"
    config = tmp_path / "gw.yaml"
    config.write_text(
        "gateway: {id: z}\nbus:\n  listen: [tcp/127.0.0.1:0]\n"
        '  zenoh: {adminspace: {enabled: "${FM_T_ZENOH_PW}"}}\nconnectors: [{type: sim, fleet: f}]\n'
    )
    res = subprocess.run(
        [*CLI, "run", str(config)],
        capture_output=True,
        text=True,
        env={**os.environ, "FM_T_ZENOH_PW": secret},
        timeout=60,
    )
    assert res.returncode == 1 and secret not in res.stdout + res.stderr, res.stderr
    [line] = res.stderr.strip().splitlines()
    assert line.startswith("fleetmesh: cannot start: bus: ") and 'string "${FM_T_ZENOH_PW}"' in line, line
