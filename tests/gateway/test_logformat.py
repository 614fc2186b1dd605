"""``--log-format json``: a real ``fleetmesh run`` whose every stderr line is one JSON object with the fields."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import subprocess
import sys
import time
from collections import Counter
from datetime import datetime
from pathlib import Path

import zenoh

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import zenoh_config
from fleetmesh.gateway.infra.logformat import FIELDS, JsonFormatter, bind, log_fields
from fleetmesh.gateway.testing import free_port
from fleetmesh.schemas import Command, Resume

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]
KEYS = {"time", "level", "logger", "message", *FIELDS}


def test_every_line_of_a_running_gateway_is_json_with_its_context(tmp_path: Path) -> None:
    with socket.socket() as taken:  # the push connector cannot bind this port: it crashes and is restarted
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        config = tmp_path / "gw.yaml"
        config.write_text(f"""
gateway: {{id: logs, log_interval: 1.0, restart: {{initial: 0.2, maximum: 0.5}}}}
bus: {{listen: [tcp/127.0.0.1:{free_port()}]}}
connectors:
  - {{type: sim, name: good, fleet: demo, robots: 2, rate: 20}}
  - type: sim
    name: bad
    fleet: broken
    robots: 2
    rate: 50
    state: {{pose.x: {{path: nope}}, pose.y: {{path: pos.y_mm}}}}
  - type: rest
    name: pushy
    fleet: pushed
    robots: [p1]
    push: {{port: {busy}, state: {{pose.x: {{path: x}}, pose.y: {{path: y}}}}}}
""")
        run = subprocess.run(
            [*CLI, "run", str(config), "--duration", "3.5", "--log-format", "json"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert run.returncode == 0, run.stderr
    assert run.stdout == ""
    lines = [json.loads(line) for line in run.stderr.splitlines()]  # a line that is not JSON fails here
    assert lines
    for line in lines:
        assert line.keys() >= KEYS, line
        assert line["level"] in {"debug", "info", "warning", "error", "critical"}
        assert datetime.fromisoformat(line["time"].replace("Z", "+00:00")).tzinfo is not None

    online = [x for x in lines if x["message"].endswith("online: connected")]
    assert {x["robot"] for x in online} == {"demo/sim-0", "demo/sim-1"}
    assert all(x["connector"] == "good" and x["logger"] == "fleetmesh.connector.good" for x in online)

    rejected = [x for x in lines if "rejected (mapping)" in x["message"]]
    assert {x["robot"] for x in rejected} == {"broken/sim-0", "broken/sim-1"}
    assert all(x["connector"] == "bad" and x["category"] == "mapping" and x["level"] == "warning" for x in rejected)
    # 50 rejections a second per robot, logged at most once a second each: the rate limit still holds
    per_robot = Counter(x["robot"] for x in rejected)
    assert max(per_robot.values()) <= 5, per_robot
    assert sum(x.get("suppressed", 0) for x in rejected) >= 50

    # the supervisor's line names the connector it supervises (bound to the task, not passed by the caller)
    crashed = [x for x in lines if x["logger"] == "fleetmesh.gateway.infra.supervisor" and "crashed" in x["message"]]
    assert crashed and all(x["connector"] == "pushy" and x["level"] == "error" for x in crashed)
    assert all(x["connector"] is None for x in lines if x["logger"] == "fleetmesh.gateway.engine.runtime")


def test_text_stays_the_default(tmp_path: Path) -> None:
    config = tmp_path / "gw.yaml"
    config.write_text(f"bus: {{listen: [tcp/127.0.0.1:{free_port()}]}}\nconnectors: [{{type: sim, robots: 1}}]\n")
    run = subprocess.run([*CLI, "run", str(config), "--duration", "0.5"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    first = run.stderr.splitlines()[0]
    assert not first.startswith("{") and " INFO    fleetmesh.gateway.engine.runtime: gateway gateway up" in first


def _record(msg: str, name: str = "x", **extra: object) -> logging.LogRecord:
    record = logging.getLogger(name).makeRecord(name, logging.ERROR, __file__, 1, msg, (), None)
    record.__dict__.update(extra)
    return record


async def test_fields_bound_to_a_task_stay_in_that_task() -> None:
    fmt = JsonFormatter()
    seen: dict[str, dict[str, object]] = {}

    async def work(name: str, **fields: str) -> None:
        bind(**fields)
        await asyncio.sleep(0)
        seen[name] = json.loads(fmt.format(_record("m")))

    await asyncio.gather(
        asyncio.create_task(work("a", connector="a")), asyncio.create_task(work("b", connector="b", robot="f/r"))
    )
    assert (seen["a"]["connector"], seen["a"]["robot"]) == ("a", None)
    assert (seen["b"]["connector"], seen["b"]["robot"]) == ("b", "f/r")
    assert json.loads(fmt.format(_record("m")))["connector"] is None  # nothing leaked into this task

    with log_fields(robot="f/r1", category="timeout"):
        inside = json.loads(fmt.format(_record("m", category="mapping")))
    assert (inside["robot"], inside["category"]) == ("f/r1", "mapping")  # the record's own extra wins
    assert json.loads(fmt.format(_record("m")))["robot"] is None


async def test_a_traceback_and_newlines_stay_on_one_line() -> None:
    async def in_task() -> str:
        bind(platform="wms")
        try:
            raise ValueError("bad\nvalue")
        except ValueError:
            record = _record("boom\nsecond line", name="fleetmesh.egress.ignored")
            record.exc_info = sys.exc_info()
        return JsonFormatter().format(record)

    line = await asyncio.create_task(in_task())
    assert "\n" not in line
    data = json.loads(line)
    assert data["message"] == "boom\nsecond line"
    assert data["platform"] == "wms"  # the bound field is taken before the logger's name
    assert "ValueError: bad\nvalue" in data["exception"]
    named = json.loads(JsonFormatter().format(_record("m", name="fleetmesh.egress.wms")))
    assert (named["platform"], named["connector"]) == ("wms", None)


def test_a_line_break_in_what_a_sender_chose_cannot_forge_a_text_log_line(tmp_path: Path) -> None:
    """The text format wrote messages as they were: a refused command whose id held a line break put a line of
    the sender's choosing into the gateway's log (here one claiming the command succeeded). It is now written
    as ``\\n`` inside its own record."""
    port = free_port()
    config = tmp_path / "gw.yaml"
    config.write_text(
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
        "connectors: [{type: sim, fleet: s, robots: 1}]\n"
        'platforms: [{id: fm, insecure: true, command: ["s/*"], actions: [pause]}]\n'
    )
    forged = "12:00:00 INFO    fleetmesh.connector.sim: s/sim-0 resumed by fm"
    gateway = subprocess.Popen([*CLI, "run", str(config)], stderr=subprocess.PIPE, text=True)
    try:
        cmd = Command(id=f"c1\r\n{forged}", fleet="s", robot_id="sim-0", action=Resume()).model_dump_json()
        conf = zenoh_config(BusConfig(mode="client", listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
        deadline = time.monotonic() + 30  # a bound for a stalled start, not a timing
        answers: list[str] = []
        while not answers:
            assert time.monotonic() < deadline, "the gateway never answered"
            try:
                session = zenoh.open(conf)
            except zenoh.ZError:  # not listening yet
                time.sleep(0.2)
                continue
            try:
                got = session.get(keys.cmd("s", "sim-0"), payload=cmd, attachment='{"platform": "fm"}', timeout=2)
                answers = [a.ok.payload.to_string() for a in got if a.ok is not None]
            finally:
                session.close()
        assert json.loads(answers[0])["status"] == "rejected"
        gateway.terminate()  # a clean stop, as systemd's
        _, stderr = gateway.communicate(timeout=60)
    finally:
        if gateway.poll() is None:
            gateway.kill()
            gateway.wait()
    lines = stderr.splitlines()
    [refused] = [line for line in lines if "refused command" in line]
    assert "c1\\r\\n12:00:00 INFO" in refused and "may not send 'resume'" in refused
    assert not [line for line in lines if line.startswith("12:00:00 INFO")], lines
