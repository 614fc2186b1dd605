"""Config reload: a changed connector restarts, the others keep streaming; a bad file changes nothing.

In-process over a real bus (the reload logic), and once through SIGHUP to a real ``fleetmesh run``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from fleetmesh.gateway import keys
from fleetmesh.gateway.bus import Message
from fleetmesh.gateway.reload import reload
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import Presence

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]


def config(port: int, a: str = "robots: 3, rate: 20", c: str = "") -> str:
    return (f"gateway: {{id: reload-test}}\n"
            f"bus: {{listen: [tcp/127.0.0.1:{port}]}}\n"
            f"connectors:\n"
            f"  - {{type: sim, name: a, fleet: fa, {a}}}\n"
            f"  - {{type: sim, name: b, fleet: fb, robots: 3, rate: 20}}\n{c}")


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

        path.write_text(config(port, a="robots: 2, rate: 10, prefix: new-",
                               c="  - {type: sim, name: c, fleet: fc, robots: 1}\n"))
        result = await reload(gw)
        assert result.ok
        assert (result.restarted, result.started, result.stopped, result.unchanged) == (["a"], ["c"], [], ["b"])

        await wait_until(lambda: states[keys.state("fa", "new-1")] and states[keys.state("fc", "sim-0")],
                         message="the new robots")
        await wait_until(lambda: {"fa/sim-0", "fa/sim-1", "fa/sim-2"} <= set(offline), message="a's old robots offline")
        b_mid = states.copy()
        await wait_until(lambda: all(states[keys.state("fb", f"sim-{i}")] > b_mid[keys.state("fb", f"sim-{i}")] + 5
                                     for i in range(3)), message="b streaming on")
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
        assert any("reload of" in r.message and "refused" in r.message and "gw.yaml:" in r.message
                   for r in caplog.records)


def _replace(path: Path, text: str) -> None:
    """Write a file as an editor does: a new file renamed over the old (a reload never sees half of it)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def test_sighup_reloads_a_running_gateway(tmp_path: Path) -> None:
    port = free_port()
    path = tmp_path / "gw.yaml"
    path.write_text(config(port))
    proc = subprocess.Popen([*CLI, "run", str(path), "--log-format", "json"], stderr=subprocess.PIPE, text=True)
    lines: list[dict[str, str]] = []
    reader = threading.Thread(target=lambda: lines.extend(json.loads(x) for x in proc.stderr), daemon=True)  # type: ignore[union-attr]
    reader.start()

    def logged(start: str) -> list[str]:
        return [x["message"] for x in list(lines) if x["logger"] == "fleetmesh.gateway.reload"
                and x["message"].startswith(start)]

    def wait_for(what: Callable[[], object], message: str) -> None:
        deadline = time.monotonic() + 30
        while not what():
            assert time.monotonic() < deadline, f"timed out waiting for {message}"
            time.sleep(0.1)

    try:
        wait_for(lambda: sum("online" in x["message"] for x in list(lines)) >= 6, "six robots online")
        _replace(path, "connectors: [nope")  # broken: the running config stays
        proc.send_signal(signal.SIGHUP)
        wait_for(lambda: logged("reload of "), "the refusal")
        assert "refused, the running config stays" in logged("reload of ")[0]
        assert "YAML syntax error" in logged("reload of ")[0]
        _replace(path, config(port, a="robots: 1, rate: 20, prefix: hup-"))
        proc.send_signal(signal.SIGHUP)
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
