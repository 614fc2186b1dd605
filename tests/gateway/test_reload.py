"""Config reload: a changed connector restarts, the others keep streaming; a bad file changes nothing.

In-process over a real bus (the reload logic), and once through SIGHUP to a real ``fleetmesh run``."""

from __future__ import annotations

import asyncio
import copy
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar, Literal

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.connectors.mqtt.broker import start_broker
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import ServiceConfig
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.contracts.service import Service, ServiceContext
from fleetmesh.gateway.engine.reload import FileWatch, install_reload, reload, watched_files
from fleetmesh.gateway.engine.sim import SIM_MAPPING
from fleetmesh.gateway.infra.bus import Message
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.gateway.yamlsource import MAX_FILE_BYTES
from fleetmesh.schemas import CommandStatus, Pause, Presence, Resume, RobotState

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]


def config(port: int, a: str = "robots: 3, rate: 20", c: str = "") -> str:
    return (
        f"gateway: {{id: reload-test}}\n"
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
        f"connectors:\n"
        f"  - {{type: sim, name: a, fleet: fa, {a}}}\n"
        f"  - {{type: sim, name: b, fleet: fb, robots: 3, rate: 20}}\n{c}"
    )


async def test_a_changed_connector_restarts_and_the_others_lose_nothing(tmp_path: Path) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    async with running_gateway(path.read_text(), path=path, port=port) as gw, consumer_bus(gw) as bus:
        states: Counter[str] = Counter()
        offline: list[str] = []
        bus.subscribe("fleetmesh/robot/*/*/state", lambda m: states.update([m.key]))

        def on_presence(m: Message) -> None:
            p = m.model(Presence)
            if p.status.value == "offline":
                offline.append(f"{p.fleet}/{p.robot_id}")

        bus.subscribe(keys.ALL_PRESENCE, on_presence)
        await wait_until(lambda: len(states) == 6, message="every robot streaming")
        b_task = next(t for t in gw._tasks if t.get_name() == "connector b")
        b_handles = dict(gw.contexts["b"].robots)
        b_before = gw.stats.connectors["b"].received

        path.write_text(
            config(port, a="robots: 2, rate: 10, prefix: new-", c="  - {type: sim, name: c, fleet: fc, robots: 1}\n")
        )
        result = await reload(gw)
        assert result.ok
        assert (result.restarted, result.started, result.stopped, result.unchanged) == (["a"], ["c"], [], ["b"])

        await wait_until(
            lambda: states[keys.state("fa", "new-1")] and states[keys.state("fc", "sim-0")], message="the new robots"
        )
        await wait_until(lambda: {"fa/sim-0", "fa/sim-1", "fa/sim-2"} <= set(offline), message="a's old robots offline")
        b_mid = states.copy()
        await wait_until(
            lambda: all(
                states[keys.state("fb", f"sim-{i}")] > b_mid[keys.state("fb", f"sim-{i}")] + 5 for i in range(3)
            ),
            message="b streaming on",
        )
        # b was never touched: same task, same robots, never offline, counting on
        assert next(t for t in gw._tasks if t.get_name() == "connector b") is b_task and not b_task.done()
        assert gw.contexts["b"].robots == b_handles and all(h.online for h in b_handles.values())
        assert not [r for r in offline if r.startswith("fb/")]
        assert gw.stats.connectors["b"].received > b_before and gw.stats.connectors["b"].restarts == 0
        assert sorted(gw.contexts) == ["a", "b", "c"] and [c.name for c in gw.config.connectors] == ["a", "b", "c"]
        assert gw.config.connectors[0].robots == 2  # type: ignore[attr-defined]
        report = gw.health.readyz()
        assert report["ready"], report["problems"]

        path.write_text(config(port, c="  - {type: sim, name: c, fleet: fc, robots: 1}\n"))  # a back, c kept
        removed = path.read_text().replace("  - {type: sim, name: c, fleet: fc, robots: 1}\n", "")
        path.write_text(removed)
        result = await reload(gw)
        assert (result.restarted, result.started, result.stopped) == (["a"], [], ["c"])
        await wait_until(lambda: "fc/sim-0" in offline, message="c's robot offline")
        assert sorted(gw.contexts) == ["a", "b"]


async def test_a_config_that_does_not_validate_changes_nothing(tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        tasks = list(gw._tasks)
        path.write_text(config(port, a="robots: -1, rate: 20"))
        result = await reload(gw)
        assert not result.ok and "robots" in result.error
        assert gw._tasks == tasks and all(not t.done() for t in tasks)
        assert gw.config.connectors[0].robots == 3  # type: ignore[attr-defined]
        assert any(
            "reload of" in r.message and "refused" in r.message and "gw.yaml:" in r.message for r in caplog.records
        )


def _replace(path: Path, text: str) -> None:
    """Write a file as an editor does: a new file renamed over the old (a reload never sees half of it)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@pytest.mark.parametrize("trigger", ["sighup", "--watch-config"])
def test_sighup_or_the_watch_reloads_a_running_gateway(tmp_path: Path, trigger: str) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    flags = [trigger] if trigger.startswith("--") else []
    proc = subprocess.Popen([*CLI, "run", str(path), "--log-format", "json", *flags], stderr=subprocess.PIPE, text=True)

    def hup() -> None:  # with the watch, the changed file alone is the trigger
        if trigger == "sighup":
            proc.send_signal(signal.SIGHUP)

    lines: list[dict[str, str]] = []
    reader = threading.Thread(target=lambda: lines.extend(json.loads(x) for x in proc.stderr), daemon=True)  # type: ignore[union-attr]
    reader.start()

    def logged(start: str) -> list[str]:
        return [
            x["message"]
            for x in list(lines)
            if x["logger"] == "fleetmesh.gateway.engine.reload" and x["message"].startswith(start)
        ]

    def wait_for(what: Callable[[], object], message: str) -> None:
        deadline = time.monotonic() + 30
        while not what():
            assert time.monotonic() < deadline, f"timed out waiting for {message}"
            time.sleep(0.1)

    try:
        wait_for(lambda: sum("online" in x["message"] for x in list(lines)) >= 6, "six robots online")
        _replace(path, "connectors: [nope")  # broken: the running config stays
        hup()
        wait_for(lambda: logged("reload of "), "the refusal")
        assert "refused, the running config stays" in logged("reload of ")[0]
        assert "YAML syntax error" in logged("reload of ")[0]
        _replace(path, config(port, a="robots: 1, rate: 20, prefix: hup-"))
        hup()
        wait_for(lambda: logged("reloaded "), "the reload")
        wait_for(lambda: any(x["message"] == "fa/hup-0 online: connected" for x in list(lines)), "the new robot")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        reader.join(10)
    assert proc.returncode == 0
    [done] = logged("reloaded ")
    assert "started none, restarted a, stopped none, unchanged b" in done
    offline = [x["robot"] for x in lines if x["message"].endswith("offline: connector a reconfigured")]
    assert sorted(offline) == ["fa/sim-0", "fa/sim-1", "fa/sim-2"]  # b's robots were never offline


# ---------------------------------------------------------------------- under load, platforms, services, watch

SEQ_MAPPING = json.dumps({**SIM_MAPPING, "extra.seq": {"path": "seq", "type": "int"}})
"""The sim's mapping plus its per-robot document counter, so a consumer can tell a lost state."""


def loaded(port: int, a: str) -> str:
    return (
        f"gateway: {{id: reload-load}}\n"
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
        f"connectors:\n"
        f"  - {{type: sim, name: a, fleet: fa, robots: 2, {a}}}\n"
        f"  - {{type: sim, name: b, fleet: fb, robots: 3, rate: 200, state: {SEQ_MAPPING}}}\n"
    )


async def test_under_load_the_untouched_connector_loses_not_one_state(tmp_path: Path) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(loaded(port, "rate: 50"))
    async with running_gateway(path.read_text(), path=path, port=port) as gw, consumer_bus(gw) as bus:
        seqs: dict[str, list[int]] = {f"sim-{i}": [] for i in range(3)}
        a_states: Counter[str] = Counter()

        def on_state(m: Message) -> None:
            state = m.model(RobotState)
            if state.fleet == "fb":
                seqs[state.robot_id].append(int(state.extra["seq"]))
            else:
                a_states.update([state.robot_id])

        bus.subscribe("fleetmesh/robot/*/*/state", on_state)
        await wait_until(lambda: all(len(s) > 50 for s in seqs.values()), message="b streaming")
        for n, change in enumerate(("rate: 100, prefix: x-", "rate: 50, prefix: y-")):
            path.write_text(loaded(port, change))
            result = await reload(gw)
            assert (result.restarted, result.unchanged) == (["a"], ["b"])
            prefix = change.split("prefix: ")[1]
            await wait_until(lambda: a_states[f"{prefix}1"] > 10, message=f"a's new robots, reload {n}")  # noqa: B023
        marks = {r: len(s) for r, s in seqs.items()}
        await wait_until(lambda: all(len(seqs[r]) > marks[r] + 100 for r in seqs), message="b streaming on")
        for robot, got in seqs.items():
            # every state b made, in order, none missing, none twice: b was never stopped (a new connector
            # would count from 1 again) and nothing it published was lost around the two reloads
            assert got == list(range(got[0], got[0] + len(got))), robot
            assert len(got) > 150
        assert gw.stats.connectors["b"].restarts == 0


def platforms(port: int, broker_url: str, tmp: Path, fm: str, wms_prefix: str) -> str:
    return f"""gateway: {{id: reload-platforms}}
bus: {{listen: [tcp/127.0.0.1:{port}]}}
connectors:
  - {{type: sim, name: a, fleet: a, robots: 2, rate: 20}}
platforms:
  - {{id: fm, token_env: FM_TOKEN, command: {fm}}}
  - id: wms
    egress: {{type: mqtt, url: "{broker_url}", prefix: {wms_prefix}, buffer: {{path: {tmp}/wms.sqlite}}}}
  - id: dash
    egress: {{type: mqtt, url: "{broker_url}", prefix: dash, buffer: {{path: {tmp}/dash.sqlite}}}}
"""


async def test_platforms_reload_permissions_at_once_and_only_changed_egresses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FM_TOKEN", "s3cret")
    port = free_port()
    path = tmp_path / "gw.yaml"
    broker = start_broker()
    topics: Counter[str] = Counter()
    client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"receiver-{port}")
    client.on_message = lambda c, u, msg: topics.update([msg.topic])
    client.on_connect = lambda c, u, f, rc, p: c.subscribe("#", qos=1)
    client.connect("127.0.0.1", broker.port)
    client.loop_start()
    try:
        path.write_text(platforms(port, broker.url, tmp_path, '["a/*"]', "wms"))
        async with running_gateway(path.read_text(), path=path, port=port) as gw, consumer_bus(gw) as bus:
            await wait_until(
                lambda: topics["wms/a/sim-1/state"] and topics["dash/a/sim-1/state"], message="both egresses publishing"
            )
            fm = FleetClient(bus, "fm", "s3cret")
            assert (await fm.send("a", "sim-0", Pause())).status == CommandStatus.SUCCEEDED
            dash = next(e for e in gw.extensions if e.platform.id == "dash")
            wms = next(e for e in gw.extensions if e.platform.id == "wms")
            dash_connected: list[bool] = []
            sampling = True

            async def sample() -> None:
                while sampling:
                    dash_connected.append(dash.connected)
                    await asyncio.sleep(0.005)

            sampler = asyncio.create_task(sample())
            path.write_text(platforms(port, broker.url, tmp_path, '["a/sim-1"]', "wms2"))
            result = await reload(gw)
            sampling = False
            await sampler
            assert result.ok and result.failed == []
            assert sorted(result.restarted) == ["platform fm", "platform wms"]
            assert sorted(result.unchanged) == ["a", "platform dash"] and result.needs_restart == []
            # the permission removed is enforced on the next command; what is still allowed still works
            refused = await fm.send("a", "sim-0", Resume())
            assert refused.status == CommandStatus.REJECTED and "may not command a/sim-0" in refused.message
            assert (await fm.send("a", "sim-1", Pause())).status == CommandStatus.SUCCEEDED
            # the changed egress is a new one on the same buffer file, and its receiver gets messages again
            new_wms = next(e for e in gw.extensions if e.platform.id == "wms")
            assert new_wms is not wms and new_wms.buffer.path == wms.buffer.path
            await wait_until(lambda: topics["wms2/a/sim-1/state"] > 3, message="wms under its new prefix")
            # the untouched one is the same egress, never closed, connected all along
            assert next(e for e in gw.extensions if e.platform.id == "dash") is dash
            assert dash_connected and all(dash_connected)
            assert dash._tasks and not any(t.done() for t in dash._tasks)
            mark = topics["dash/a/sim-1/state"]
            await wait_until(lambda: topics["dash/a/sim-1/state"] > mark + 3, message="dash streaming on")

            path.write_text(platforms(port, broker.url, tmp_path, '["a/sim-1"]', "wms2").split("  - id: wms")[0])
            result = await reload(gw)
            assert sorted(result.stopped) == ["platform dash", "platform wms"]
            assert gw.extensions == [] and sorted(gw.authorizer.platforms) == ["fm"]
            assert not dash._tasks
    finally:
        client.loop_stop()
        client.disconnect()
        broker.close()


class TickConfig(ServiceConfig):
    """A test service: counts its runs."""

    type: Literal["tick"] = "tick"
    period: float = 0.01


class TickService(Service):
    """Ticks until cancelled; records every start and close in ``events``."""

    type_name = "tick"
    Config = TickConfig
    events: ClassVar[list[str]] = []

    async def run(self, context: ServiceContext) -> None:
        self.events.append(f"run {self.name}")
        while True:
            await asyncio.sleep(self.config.period)  # type: ignore[attr-defined]

    async def close(self) -> None:
        self.events.append(f"close {self.name}")


def services(port: int, *blocks: str) -> str:
    return (
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
        f"connectors: [{{type: sim, name: a, fleet: a, robots: 1}}]\n"
        f"services:\n" + "".join(f"  - {{type: tick, {b}}}\n" for b in blocks)
    )


async def test_a_changed_service_restarts_alone(tmp_path: Path) -> None:
    plugins = copy.copy(registry())
    plugins.services = {**plugins.services, "tick": TickService}
    TickService.events.clear()
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(services(port, "name: s1", "name: s2"))
    async with running_gateway(path.read_text(), path=path, port=port, plugins=plugins) as gw:
        await wait_until(lambda: len(TickService.events) == 2, message="both services running")
        s2_task = next(t for t in gw._tasks if t.get_name() == "service s2")
        connector_task = next(t for t in gw._tasks if t.get_name() == "connector a")
        path.write_text(services(port, "name: s1, period: 0.02", "name: s2", "name: s3"))
        result = await reload(gw)
        assert (result.restarted, result.started) == (["service s1"], ["service s3"])
        assert sorted(result.unchanged) == ["a", "service s2"]
        await wait_until(
            lambda: TickService.events.count("run s1") == 2 and "run s3" in TickService.events,
            message="s1 again and s3",
        )
        assert TickService.events.count("close s1") == 1 and "close s2" not in TickService.events
        assert next(t for t in gw._tasks if t.get_name() == "service s2") is s2_task and not s2_task.done()
        assert next(t for t in gw._tasks if t.get_name() == "connector a") is connector_task
        assert sorted(s.name for s in gw.services) == ["s1", "s2", "s3"]
        path.write_text(services(port, "name: s1, period: 0.02", "name: s2"))
        result = await reload(gw)
        assert result.stopped == ["service s3"] and "close s3" in TickService.events
        assert not [t for t in gw._tasks if t.get_name() == "service s3"]


async def test_the_watch_reloads_on_a_changed_include_and_reports_a_bad_edit_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    part = tmp_path / "a.yaml"
    part.write_text("{type: sim, name: a, fleet: fa, robots: 1, rate: 20}\n")
    path.write_text(
        f"gateway: {{id: watch-test, reload: {{watch: true, interval: 0.05}}}}\n"
        f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
        f"connectors:\n  - !include a.yaml\n  - {{type: sim, name: b, fleet: fb, robots: 1}}\n"
    )
    caplog.set_level(logging.INFO, "fleetmesh.gateway.engine.reload")
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        assert watched_files(gw.config) == sorted([path.resolve(), part.resolve()])
        install_reload(gw)
        b_task = next(t for t in gw._tasks if t.get_name() == "connector b")

        def robots(name: str) -> int:  # a connector being restarted by the reload has no context for a moment
            context = gw.contexts.get(name)
            return -1 if context is None else len(context.robots)

        def messages(start: str) -> list[str]:
            return [r.getMessage() for r in caplog.records if r.getMessage().startswith(start)]

        _replace(part, "{type: sim, name: a, fleet: fa, robots: 2, rate: 20}\n")
        await wait_until(lambda: robots("a") == 2, message="the included change applied")
        assert len(messages("reloaded ")) == 1
        _replace(part, "{type: sim, name: a, fleet: fa, robots: -1}\n")
        await wait_until(lambda: messages("reload of "), message="the refusal")
        os.utime(part)  # touched, the same content: no change
        _replace(path, path.read_text().replace("robots: 1}", "robots: 3}"))  # fix b... with a still bad
        await wait_until(lambda: len(messages("reload of ")) == 2, message="the next change looked at")
        _replace(part, "{type: sim, name: a, fleet: fa, robots: 3, rate: 20}\n")
        await wait_until(lambda: robots("a") == 3 and robots("b") == 3, message="both applied")
        refusals = messages("reload of ")
        # one refusal per change looked at: the bad edit, then the main file's change (a still bad); never repeated
        assert len(refusals) == 2 and all("robots" in r for r in refusals)
        assert len(messages("reloaded ")) == 2
        assert next(t for t in gw._tasks if t.get_name() == "connector b") is not b_task


async def test_a_changed_egress_delivers_what_the_old_one_held(tmp_path: Path) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    broker = start_broker()
    nowhere = f"mqtt://127.0.0.1:{free_port()}"  # nothing listens: the egress buffers
    got: list[str] = []
    client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"receiver-{port}")
    client.on_message = lambda c, u, msg: got.append(json.loads(msg.payload)["timestamp"])
    client.on_connect = lambda c, u, f, rc, p: c.subscribe("wms/a/sim-0/state", qos=1)
    client.connect("127.0.0.1", broker.port)
    client.loop_start()
    try:
        path.write_text(platforms(port, nowhere, tmp_path, "[]", "wms").split("  - id: dash")[0])
        async with running_gateway(path.read_text(), path=path, port=port) as gw:
            held: list[str] = []
            gw.contexts["a"].on_publish.append(
                lambda key, model, data: (
                    held.append(json.loads(data)["timestamp"]) if key == keys.state("a", "sim-0") else None
                )
            )
            old = gw.extensions[0]
            await wait_until(lambda: len(held) > 10 and len(old.buffer) > 20, message="rows held while away")
            path.write_text(platforms(port, broker.url, tmp_path, "[]", "wms").split("  - id: dash")[0])
            result = await reload(gw)
            assert result.restarted == ["platform wms"]
            new = gw.extensions[0]
            await wait_until(lambda: new.connected and len(new.buffer) == 0, message="the buffer delivered")
            # every state published while the platform was away reached it, through the new egress
            await wait_until(lambda: set(held[:10]) <= set(got), message="what the old egress held")
    finally:
        client.loop_stop()
        client.disconnect()
        broker.close()


@pytest.mark.timeout(60)
async def test_a_config_swapped_for_a_fifo_is_a_refused_reload_not_a_blocked_loop(tmp_path: Path) -> None:
    # reading a FIFO blocks until a writer comes: neither the watch nor the reload (both on the
    # event loop) may read one; the watch sees the change, the reload refuses it, the gateway runs on
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        tasks = list(gw._tasks)
        watch = FileWatch([path])
        assert not watch.changed()
        path.unlink()
        os.mkfifo(path)
        assert watch.changed() and not watch.changed()  # one change, seen without reading the FIFO
        result = await reload(gw)
        assert not result.ok and "not a regular file" in result.error
        assert gw._tasks == tasks and all(not t.done() for t in tasks)


async def test_a_block_its_plugin_cannot_build_refuses_the_whole_reload(tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    """A ROS 2 block whose message file holds no definition validates, but its connector cannot be built: the
    reload used to stop ``a`` first, then raise out of the middle (a traceback; ``a`` and ``c`` never started,
    reported unchanged at the next reload). It is refused before anything stops, in one line, and applies once
    the file is mended."""
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    msg = tmp_path / "Beacon.msg"
    msg.write_text("this is { no definition\n")
    ros2 = (
        "  - type: ros2\n    name: r\n    fleet: fr\n    zenoh: {mode: client, connect: [tcp/127.0.0.1:1], listen: []}\n"
        f"    message_files: {{my_msgs/msg/Beacon: {msg}}}\n"
        "    robots: [{id: r1, topics: [{topic: beacon, type: my_msgs/msg/Beacon,\n"
        "      telemetry: {beacon: {strength: {path: strength}}}}]}]\n"
    )
    new = config(port, a="robots: 2, rate: 20", c=f"  - {{type: sim, name: c, fleet: fc, robots: 1}}\n{ros2}")
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        await wait_until(lambda: len(gw.contexts["a"].robots) == 3, message="a's robots")
        tasks = list(gw._tasks)
        path.write_text(new)
        caplog.clear()
        result = await reload(gw)
        assert not result.ok and "connector r" in result.error and "my_msgs/msg/Beacon" in result.error, result
        assert gw._tasks == tasks and all(not t.done() for t in tasks)  # a not stopped, nothing started
        assert sorted(gw.contexts) == ["a", "b"] and all(h.online for h in gw.contexts["a"].robots.values())
        assert [c.name for c in gw.config.connectors] == ["a", "b"]
        assert gw.config.connectors[0].robots == 3  # type: ignore[attr-defined]
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and errors[0].exc_info is None and "refused" in errors[0].getMessage(), errors

        msg.write_text("int32 strength\n")
        result = await reload(gw)
        assert result.ok and (result.restarted, result.started) == (["a"], ["c", "r"]), result
        assert sorted(gw.contexts) == ["a", "b", "c", "r"]


async def test_an_egress_that_could_not_start_is_started_by_the_next_reload(tmp_path: Path) -> None:
    """Its port was busy: the platform went without its egress, and every later reload (the port freed, the
    operator's SIGHUP) called the platform unchanged and left it so until a restart."""
    port = free_port()
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    listen = busy.getsockname()[1]
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    erp = (
        "platforms:\n  - id: erp\n    read: ['**']\n    egress:\n      type: webhook\n"
        f"      url: http://127.0.0.1:{free_port()}/hook\n      listen: 127.0.0.1:{listen}\n"
        f"      buffer: {{path: {tmp_path}/erp.sqlite}}\n"
    )
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        path.write_text(config(port) + erp)
        try:
            result = await reload(gw)
            assert result.ok and result.failed == ["platform erp"] and gw.extensions == [], result
        finally:
            busy.close()
        result = await reload(gw)  # the same file, the port free now
        assert result.ok and result.failed == [] and result.started == ["platform erp"], result
        assert [e.platform.id for e in gw.extensions] == ["erp"]
        with socket.create_connection(("127.0.0.1", listen), timeout=5):
            pass  # the egress listens
        result = await reload(gw)
        assert result.started == [] and "platform erp" in result.unchanged, result


async def test_a_reload_that_names_an_unset_token_variable_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """At start an unset token_env is named; a reload to one (a typo in the variable's name) cut the platform off
    silently: each of its commands refused, and nothing in the log said why."""
    monkeypatch.setenv("FM_TOKEN", "s3cret-4d1e")
    monkeypatch.delenv("FM_TOKNE", raising=False)
    port = free_port()
    path = tmp_path / "gw.yaml"
    fm = "platforms:\n  - {id: fm, token_env: FM_TOKEN, command: ['**']}\n"
    path.write_text(config(port) + fm)
    async with running_gateway(path.read_text(), path=path, port=port) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: gw.contexts["a"].robots, message="a robot")
        assert (await FleetClient(bus, "fm", "s3cret-4d1e").send("fa", "sim-0", Pause())).status == "succeeded"
        path.write_text(config(port) + fm.replace("FM_TOKEN", "FM_TOKNE"))
        caplog.clear()
        assert (await reload(gw)).ok
        warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert "platform fm: FM_TOKNE is not set; every command of this platform is refused" in warned, warned
        refused = await FleetClient(bus, "fm", "s3cret-4d1e").send("fa", "sim-0", Pause())
        assert refused.status == CommandStatus.REJECTED and "bad credentials" in refused.message
        assert "s3cret-4d1e" not in caplog.text


def test_a_sighup_during_start_up_is_a_reload_once_started_not_the_end(tmp_path: Path) -> None:
    """A SIGHUP (``systemctl reload``) before the reload took the signal over killed the gateway (SIGHUP's
    default), here while its session waited for a peer that accepts and never speaks; it is held and, once
    started, reloads what changed meanwhile."""
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen()
    path = tmp_path / "gw.yaml"
    port = free_port()
    path.write_text(config(port).replace("]}\n", f"], connect: [tcp/127.0.0.1:{mute.getsockname()[1]}]}}\n", 1))
    proc = subprocess.Popen([*CLI, "run", str(path)], stderr=subprocess.PIPE, text=True)
    try:
        mute.settimeout(30)
        _peer, _ = mute.accept()  # the session is opening: the gateway is starting
        assert proc.poll() is None
        path.write_text(path.read_text() + "  - {type: sim, name: c, fleet: fc, robots: 1}\n")
        proc.send_signal(signal.SIGHUP)
        err = ""
        deadline = time.monotonic() + 60
        while "reloaded " not in err and time.monotonic() < deadline and proc.poll() is None:
            err += proc.stderr.readline()  # type: ignore[union-attr]
        assert "reloaded " in err, (proc.poll(), err)
        assert "gateway reload-test up: 2 connectors" in err and "started c" in err, err
    finally:
        proc.terminate()
        _, rest = proc.communicate(timeout=30)
        mute.close()
    assert proc.returncode == 0, rest
    assert "fc/sim-0 offline: gateway stopping" in rest and "Traceback" not in err + rest


class GatedCloseService(TickService):
    """A tick service whose close waits for ``gate`` (a service slow to stop): a reload that stops it waits."""

    type_name = "tick"
    gate: ClassVar[asyncio.Event]

    async def close(self) -> None:
        self.events.append(f"closing {self.name}")
        await self.gate.wait()
        await super().close()


async def test_a_stop_during_a_reload_waits_for_it_and_a_reload_after_a_stop_does_nothing(tmp_path: Path) -> None:
    """SIGTERM while a reload waited for a service to close: the stop closed the bus and everything, then the
    reload went on and started the new service on the stopped gateway, a task nobody stopped (or, past the
    bus's close, a traceback). The stop now waits for the reload, then stops all it started; a reload asked
    for after the stop (a SIGHUP during shutdown) is refused."""
    plugins = copy.copy(registry())
    plugins.services = {**plugins.services, "tick": GatedCloseService}
    GatedCloseService.events.clear()
    GatedCloseService.gate = asyncio.Event()
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(services(port, "name: s1"))
    async with running_gateway(path.read_text(), path=path, port=port, plugins=plugins) as gw:
        await wait_until(lambda: "run s1" in GatedCloseService.events, message="s1 running")
        path.write_text(services(port, "name: s1, period: 0.02", "name: s2"))
        reloading = asyncio.create_task(reload(gw))
        await wait_until(lambda: "closing s1" in GatedCloseService.events, message="the reload stopping s1")
        stopping = asyncio.create_task(gw.stop())
        await asyncio.wait([stopping], timeout=2)  # without the fix, the stop is over by now
        GatedCloseService.gate.set()
        result, _ = await asyncio.gather(reloading, stopping)
        assert result.ok and result.started == ["service s2"], result
        assert all(t.done() for t in gw._tasks), [t.get_name() for t in gw._tasks if not t.done()]
        assert GatedCloseService.events.count("close s1") == 2 and "close s2" in GatedCloseService.events
        path.write_text(services(port, "name: s1", "name: s3"))
        late = await reload(gw)
        assert not late.ok and "stopping" in late.error and not [s for s in gw.services if s.name == "s3"]


def test_the_watch_reads_no_more_of_a_huge_config_than_a_reload_would(tmp_path: Path) -> None:
    """The watch hashed the whole file: a config grown to a gigabyte (here a sparse one) was read into memory
    at each look, where the reload itself reads MAX_FILE_BYTES and refuses the rest. The change is still seen."""
    path = tmp_path / "gw.yaml"
    path.write_text("gateway: {id: g}\n")
    files = FileWatch([path])
    with path.open("r+b") as f:
        f.truncate(1 << 30)  # sparse: a gigabyte that takes no disk
    tracemalloc.start()
    try:
        assert files.changed()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2 * MAX_FILE_BYTES, peak
    assert not files.changed()
    path.write_text("gateway: {id: g2}\n")
    assert files.changed()


def bad_blocks(port: int, n: int) -> str:
    """The config of :func:`config` and ``n`` more connector blocks, each invalid (a big file, refused)."""
    return config(port) + "".join(f"  - {{type: sim, name: bad{i}, fleet: f, robots: -1}}\n" for i in range(n))


async def test_reading_a_big_config_does_not_stop_the_gateway_meanwhile(tmp_path: Path) -> None:
    """The reload parsed the file on the event loop: for a 2 MB config (the limit is 8 MiB) every robot,
    command and health answer of the gateway stood still for 14 s. It is read in a worker thread."""
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        path.write_text(bad_blocks(port, 2000))
        ticks = 0

        async def tick() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0)
                ticks += 1

        ticker = asyncio.create_task(tick())
        await asyncio.sleep(0)
        ticks = 0
        try:
            result = await reload(gw)  # refused: only the reading, no await of its own
        finally:
            ticker.cancel()
        assert not result.ok and "robots" in result.error
        assert ticks > 0  # the loop ran other tasks while the file was read


async def test_a_refused_reload_logs_the_first_problems_not_thousands(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Each refusal logged every issue of the file in one record: 40,000 bad blocks made a 4 MB log record at
    each SIGHUP. The first few are logged, with how many more and the command that lists them all."""
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    async with running_gateway(path.read_text(), path=path, port=port) as gw:
        path.write_text(bad_blocks(port, 300))
        caplog.clear()
        result = await reload(gw)
        assert not result.ok
        [record] = [r for r in caplog.records if r.levelno >= logging.ERROR]
        lines = record.getMessage().splitlines()
        assert len(lines) == 11 and "connectors[2].robots" in lines[0], lines[:3]
        assert lines[-1] == f"... and 290 more; 'fleetmesh validate {path}' lists them all", lines[-1]
        assert result.error == record.getMessage().split("stays: ", 1)[1]
