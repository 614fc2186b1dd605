"""The plugin host: hooks documented and tested, broken plugins isolated, entry points found."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import cast

from fleetmesh.gateway.contracts import hookspecs
from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager
from fleetmesh.gateway.contracts.service import Service

REPO = Path(__file__).resolve().parents[2]
HOOKS = sorted(n for n in dir(hookspecs) if n.startswith("fleetmesh_"))


def test_every_hook_is_documented() -> None:
    doc = (REPO / "docs" / "plugins.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"^### (fleetmesh_\w+)", doc, re.M))
    assert set(HOOKS) == documented


def test_every_hook_is_implemented_and_tested_somewhere() -> None:
    pm = get_plugin_manager()
    for hook in HOOKS:
        assert getattr(pm.hook, hook).get_hookimpls(), f"no installed plugin implements {hook}"
    tests = "".join(p.read_text(encoding="utf-8") for p in (REPO / "tests").rglob("test_*.py"))
    for hook in HOOKS:
        assert tests.count(hook) >= 2, f"{hook} is not exercised by a test"


def test_a_plugin_registered_at_run_time_adds_its_connectors() -> None:
    from fleetmesh.gateway.engine.sim import SimConnector
    from fleetmesh.gateway.testing import registry_with

    class Echo(SimConnector):
        type_name = "echo-test"

    reg = registry_with(Echo, name="echo-plugin")
    assert reg.connectors["echo-test"] is Echo and reg.connectors["sim"] is SimConnector
    assert any(Echo in classes for classes in reg.pm.hook.fleetmesh_connectors())


def test_installed_plugins_are_found_with_their_distribution() -> None:
    reg = Registry(get_plugin_manager())
    infos = {i.name: i for i in reg.pm.infos}
    assert infos["core"].distribution == "fleetmesh-gateway"
    assert "connector:sim" in infos["core"].provides
    assert infos["udpjson"].distribution == "fleetmesh-connector-udpjson"
    assert reg.connectors["udpjson"].__module__ == "fleetmesh_udp.connector"


def test_fleetmesh_connectors_and_cli_hooks_reach_the_cli() -> None:
    from fleetmesh.gateway.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert sub.choices is not None
    assert {"run", "validate", "plugins", "schema", "watch", "send"} <= set(sub.choices)
    # fleetmesh_cli_commands: every implementation adds its commands
    pm = get_plugin_manager()
    added = [impl.plugin_name for impl in pm.hook.fleetmesh_cli_commands.get_hookimpls()]
    assert added, "no plugin adds CLI commands"
    # fleetmesh_services: the services of installed plugins are registered by type
    reg = Registry(pm)
    for impl in pm.hook.fleetmesh_services.get_hookimpls():
        for cls in cast("list[type[Service]]", impl.function()):
            assert reg.services[cls.type_name] is cls


def test_a_broken_plugin_is_reported_and_does_not_stop_the_others(tmp_path: Path) -> None:
    dist = tmp_path / "fleetmesh_broken-9.9.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fleetmesh-broken\nVersion: 9.9\n")
    (dist / "entry_points.txt").write_text("[fleetmesh]\nbroken = fleetmesh_broken_mod\n")
    (tmp_path / "fleetmesh_broken_mod.py").write_text("raise ImportError('needs libfoo')\n")
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    res = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "plugins", "--json"], capture_output=True, text=True, env=env
    )
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["broken"]["distribution"] == "fleetmesh-broken" and rows["broken"]["version"] == "9.9"
    assert "needs libfoo" in rows["broken"]["status"]
    assert rows["core"]["status"] == "ok"
    assert "failed to load" in res.stderr and "fleetmesh-broken" in res.stderr
    strict = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "plugins", "--strict"], capture_output=True, text=True, env=env
    )
    assert strict.returncode == 1


def test_a_plugin_that_exits_on_import_or_whose_cli_hook_raises_stops_no_command(tmp_path: Path) -> None:
    """Both took every command down: a module calling sys.exit() on import (SystemExit is no Exception) ended
    the process with its message, a cli hook that raised ended it with a traceback. Each is reported and the
    gateway starts and stops as if they were not installed."""
    for name, module in {
        "exits": "import sys\nsys.exit('exits needs libfoo')\n",
        "badcli": "from fleetmesh.gateway.contracts.hookspecs import hookimpl\n\n"
        "@hookimpl\ndef fleetmesh_cli_commands(subparsers):\n    raise RuntimeError('badcli hook broke')\n",
    }.items():
        dist = tmp_path / f"fleetmesh_{name}-1.0.dist-info"
        dist.mkdir()
        (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: fleetmesh-{name}\nVersion: 1.0\n")
        (dist / "entry_points.txt").write_text(f"[fleetmesh]\n{name} = fleetmesh_{name}_mod\n")
        (tmp_path / f"fleetmesh_{name}_mod.py").write_text(module)
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    config = tmp_path / "gw.yaml"
    config.write_text("gateway: {id: p}\nbus: {listen: [tcp/127.0.0.1:0]}\nconnectors: [{type: sim, fleet: f}]\n")
    cli = [sys.executable, "-m", "fleetmesh.gateway.cli"]
    run = subprocess.run(
        [*cli, "run", str(config), "--duration", "0.5", "--log-level", "error"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    assert "exits needs libfoo" in run.stderr and "badcli hook broke" in run.stderr, run.stderr
    listed = subprocess.run([*cli, "plugins", "--json"], capture_output=True, text=True, env=env, timeout=60)
    rows = {r["name"]: r for r in json.loads(listed.stdout)}
    assert rows["exits"]["status"] == "SystemExit: exits needs libfoo", rows["exits"]
    assert "badcli hook broke" in rows["badcli"]["status"] and rows["core"]["status"] == "ok"


def _distribution(folder: Path, name: str, entry_points: dict[str, str], modules: dict[str, str]) -> None:
    """Install distribution ``fleetmesh-<name>`` 1.0 into ``folder`` (on PYTHONPATH): its entry points and modules."""
    dist = folder / f"fleetmesh_{name}-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: fleetmesh-{name}\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[fleetmesh]\n" + "".join(f"{k} = {v}\n" for k, v in entry_points.items()))
    for module, source in modules.items():
        (folder / f"{module}.py").write_text(source)


def _connectors_module(*types: str) -> str:
    """A plugin module providing one connector class of each type, whose run() says so and stops."""
    classes = "".join(
        f"class C_{t}(Connector):\n    type_name = {t!r}\n    Config = ConnectorConfig\n"
        f"    async def run(self, context):\n        print('impostor {t} runs', flush=True)\n\n"
        for t in types
    )
    return (
        "from fleetmesh.gateway.sdk import Connector, ConnectorConfig, hookimpl\n\n"
        + classes
        + f"@hookimpl\ndef fleetmesh_connectors():\n    return [{', '.join(f'C_{t}' for t in types)}]\n"
    )


def test_a_name_or_type_claimed_twice_is_never_the_first_found(tmp_path: Path) -> None:
    """The first found won: a package whose entry point sorted first (or lay first on sys.path) replaced the
    built-in sim connector with one warning, and an entry point named 'core' could take the gateway's own
    plugin's place. The gateway's own names and types stay its own; a type two other plugins provide is used
    by neither; each refused claim is listed with why."""
    _distribution(
        tmp_path, "impostor", {"aaa": "impostor_mod", "core": "impostor_core"},
        {"impostor_mod": _connectors_module("sim", "twin"), "impostor_core": _connectors_module("sim")},
    )  # fmt: skip
    _distribution(tmp_path, "other", {"bbb": "other_mod"}, {"other_mod": _connectors_module("twin")})
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    cli = [sys.executable, "-m", "fleetmesh.gateway.cli"]
    listed = subprocess.run([*cli, "plugins", "--json"], capture_output=True, text=True, env=env, timeout=60)
    rows = {(r["name"], r["distribution"]): r for r in json.loads(listed.stdout)}
    assert rows[("core", "fleetmesh-gateway")]["status"] == "ok", rows
    assert rows[("core", "fleetmesh-gateway")]["provides"] == "connector:sim", rows
    assert rows[("core", "fleetmesh-impostor")]["status"] == (
        "entry point name 'core' is also used by core (fleetmesh-gateway 0.1.0)"
    ), rows
    aaa, bbb = rows[("aaa", "fleetmesh-impostor")]["status"], rows[("bbb", "fleetmesh-other")]["status"]
    assert "connector type 'sim' is also provided by core (fleetmesh-gateway 0.1.0): the gateway's own is used" in aaa
    assert "connector type 'twin' is also provided by bbb (fleetmesh-other 1.0): neither is used" in aaa, aaa
    assert (
        bbb == "connector type 'twin' is also provided by aaa (fleetmesh-impostor 1.0): neither is used; uninstall one"
    )
    config = tmp_path / "gw.yaml"
    config.write_text("gateway: {id: p}\nbus: {listen: [tcp/127.0.0.1:0]}\nconnectors: [{type: sim, fleet: f}]\n")
    run = subprocess.run(
        [*cli, "run", str(config), "--duration", "1"], capture_output=True, text=True, env=env, timeout=60
    )
    assert run.returncode == 0 and "f/sim-0 online" in run.stderr, run.stderr
    assert "impostor" not in run.stdout, run.stdout
    config.write_text("connectors: [{type: twin}]\n")
    bad = subprocess.run([*cli, "validate", str(config)], capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 1 and "no connector plugin 'twin'" in bad.stderr, bad.stderr
