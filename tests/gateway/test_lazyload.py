"""Lazy exports (fleetmesh.gateway.lazyload): the SDK and the connector packages import a name on
first use, every exported name resolves to the object its module defines, and loading every
plugin's entry point (what every ``fleetmesh`` command does first) imports no connector."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fleetmesh.gateway.lazyload import lazy_exports

LAZY_PACKAGES = [
    "fleetmesh.gateway.sdk",
    "fleetmesh.connectors.rest",
    "fleetmesh.connectors.mqtt",
    "fleetmesh.connectors.tcp",
    "fleetmesh.connectors.modbus",
    "fleetmesh.connectors.ros2",
]


def fresh(code: str) -> str:
    """What ``code`` prints in a fresh interpreter (nothing imported before it)."""
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120, check=True
    )
    return done.stdout.strip()


def guarded_imports(module: object) -> dict[str, object]:
    """What the module's ``if TYPE_CHECKING:`` imports bind, run as written (eagerly)."""
    tree = ast.parse(Path(module.__file__).read_text())  # type: ignore[attr-defined]
    guard = next(n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING")
    namespace: dict[str, object] = {}
    exec(compile(ast.Module(body=guard.body, type_ignores=[]), "<guarded>", "exec"), namespace)
    namespace.pop("__builtins__")
    return namespace


@pytest.mark.parametrize("name", LAZY_PACKAGES)
def test_every_exported_name_is_the_object_its_import_binds(name: str) -> None:
    module = importlib.import_module(name)
    eager = guarded_imports(module)
    assert set(module.__all__) - {"lazy_exports"} == set(eager)  # the guarded imports are the exports
    assert set(eager) <= set(dir(module))
    for attr, value in eager.items():
        assert getattr(module, attr) is value, attr
    with pytest.raises(AttributeError, match="no attribute 'NoSuchName'"):
        _ = module.NoSuchName


def test_an_sdk_name_is_imported_on_first_use_only() -> None:
    out = fresh("""
        import sys
        from fleetmesh.gateway.sdk import hookimpl
        print("fleetmesh.gateway.infra.bus" in sys.modules, "zenoh" in sys.modules)
        from fleetmesh.gateway.sdk import Bus
        print("fleetmesh.gateway.infra.bus" in sys.modules, Bus.__module__)
    """)
    assert out.splitlines() == ["False False", "True fleetmesh.gateway.infra.bus"]


def test_loading_every_plugin_imports_no_connector_until_the_registry_asks() -> None:
    out = fresh("""
        import sys
        from fleetmesh.gateway.contracts.plugins import plugin_manager, registry
        pm = plugin_manager()
        names = {name for name, _ in pm.list_name_plugin()}
        loaded = sorted(m for m in sys.modules if m.startswith("fleetmesh.connectors.") and m.endswith(".connector"))
        print(sorted(names & {"rest", "mqtt", "tcp", "modbus", "ros2", "massrobotics", "core"}))
        print(loaded, "fleetmesh.gateway.engine.sim" in sys.modules)
        reg = registry()
        print(reg.pm is pm, sorted(reg.connectors), sorted(reg.egresses))
    """)
    plugins, before, after = out.splitlines()
    assert plugins == "['core', 'massrobotics', 'modbus', 'mqtt', 'rest', 'ros2', 'tcp']"
    assert before == "[] False"
    assert after.startswith("True ")
    for kind in ("'rest'", "'mqtt'", "'tcp'", "'modbus'", "'ros2'", "'sim'", "'webhook'", "'massrobotics'"):
        assert kind in after


def test_lazy_exports_of_a_new_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "lazydemo"
    pkg.mkdir()
    (pkg / "heavy.py").write_text("LOADS = []\nLOADS.append(1)\nclass Thing:\n    pass\n")
    (pkg / "__init__.py").write_text(
        textwrap.dedent("""
            from typing import TYPE_CHECKING
            from fleetmesh.gateway.lazyload import lazy_exports
            if TYPE_CHECKING:
                from .heavy import Thing
                from lazydemo.heavy import Thing as Alias
            __all__ = ["Alias", "Thing"]
            __getattr__, __dir__ = lazy_exports(__name__, __file__)
        """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    import lazydemo  # type: ignore[import-not-found]

    assert "lazydemo.heavy" not in sys.modules
    assert lazydemo.Thing is lazydemo.Alias is sys.modules["lazydemo.heavy"].Thing
    assert sys.modules["lazydemo.heavy"].LOADS == [1]  # imported once
    assert {"Thing", "Alias"} <= set(dir(lazydemo))
    for name in ("lazydemo", "lazydemo.heavy"):
        sys.modules.pop(name, None)


def test_a_module_without_the_guarded_imports_is_refused_at_first_use(tmp_path: Path) -> None:
    src = tmp_path / "plain.py"
    src.write_text("X = 1\n")
    getattr_, _ = lazy_exports("plain", str(src))
    with pytest.raises(ImportError, match="no 'if TYPE_CHECKING:' block"):
        getattr_("X")
