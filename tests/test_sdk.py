"""The plugin SDK boundary: shipped plugins import the gateway only through ``fleetmesh.gateway.sdk``
(tests also through ``fleetmesh.gateway.testing``), every SDK name is real and documented, and every
module of the tree imports first, alone, in a fresh interpreter (no import cycle hidden by import order)."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
import textwrap
import types
from collections.abc import Collection
from pathlib import Path

import fleetmesh.gateway.sdk as sdk

REPO = Path(__file__).resolve().parents[1]

PLUGIN_TREES = [
    *sorted(p.parent for p in REPO.glob("connectors/*/pyproject.toml")),
    *sorted(p.parent for p in REPO.glob("services/*/pyproject.toml")),
    REPO / "examples" / "plugin-template",
    REPO / "examples" / "demo",
]
"""Every shipped plugin (and the demo application), each a distribution folder."""

SDK = "fleetmesh.gateway.sdk"
TESTING = "fleetmesh.gateway.testing"
APPLICATION = {
    REPO / "examples" / "demo": {
        ("fleetmesh.gateway.engine.runtime", "Gateway"),
        ("fleetmesh.gateway.config", "load_config"),
        ("fleetmesh.gateway.contracts.plugins", "registry"),
        ("fleetmesh.gateway.testing", "free_port"),
    }
}
"""What an application (not a plugin) may take from the internals: the demo runs a gateway in-process."""

SOURCE_ROOTS = sorted(p for p in REPO.glob("*/src") if p.is_dir()) + sorted(REPO.glob("*/*/src"))


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _gateway(module: str) -> bool:
    return _inside(module, "fleetmesh.gateway")


def forbidden_imports(source: str, in_tests: bool = False, allowed: Collection[tuple[str, str]] = ()) -> list[str]:
    """``line: module.name`` of every gateway import in ``source`` other than the SDK (and, in tests,
    the testing surface), wherever it sits (module level, in a function, under TYPE_CHECKING)."""
    surface = {SDK, TESTING} if in_tests else {SDK}
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [f"{node.lineno}: import {a.name}" for a in node.names if _gateway(a.name) and a.name not in surface]
        elif isinstance(node, ast.ImportFrom) and node.module and _gateway(node.module):
            if node.module in surface:
                continue
            out += [
                f"{node.lineno}: {node.module}.{a.name}" for a in node.names if (node.module, a.name) not in allowed
            ]
    return out


def test_the_checker_finds_every_kind_of_gateway_import() -> None:
    source = textwrap.dedent("""
        from typing import TYPE_CHECKING
        import fleetmesh.gateway.infra.bus
        from fleetmesh.gateway import keys
        from fleetmesh.gateway.sdk import Connector
        from fleetmesh.gateway.testing import free_port
        from fleetmesh.schemas import RobotState
        if TYPE_CHECKING:
            from fleetmesh.gateway.contracts.egress import EgressContext
        def load():
            from fleetmesh.gateway.config import StrictModel
    """)
    assert forbidden_imports(source) == [
        "3: import fleetmesh.gateway.infra.bus",
        "4: fleetmesh.gateway.keys",
        "6: fleetmesh.gateway.testing.free_port",
        "9: fleetmesh.gateway.contracts.egress.EgressContext",
        "11: fleetmesh.gateway.config.StrictModel",
    ]
    assert forbidden_imports(source, in_tests=True)[2:] == [
        "9: fleetmesh.gateway.contracts.egress.EgressContext",
        "11: fleetmesh.gateway.config.StrictModel",
    ]
    assert (
        forbidden_imports(
            "from fleetmesh.gateway.config import StrictModel", allowed={("fleetmesh.gateway.config", "StrictModel")}
        )
        == []
    )


def test_shipped_plugins_import_the_gateway_only_through_the_sdk() -> None:
    offences, seen = [], {}
    for tree in PLUGIN_TREES:
        files = sorted(tree.rglob("*.py"))
        seen[tree.name] = sum(SDK in f.read_text() for f in files)
        for f in files:
            rel = f.relative_to(tree)
            found = forbidden_imports(
                f.read_text(), in_tests="tests" in rel.parts, allowed=APPLICATION.get(tree, set())
            )
            offences += [f"{f.relative_to(REPO)}:{o}" for o in found]
    assert not offences, "import these through fleetmesh.gateway.sdk:\n" + "\n".join(offences)
    # the scan covered every plugin, and each of them does use the SDK
    assert {"rest", "mqtt", "tcp", "modbus", "ros2", "mapmerge", "dashboard", "plugin-template", "demo"} <= seen.keys()
    assert all(seen.values()), seen


def test_every_sdk_name_exists_and_is_documented() -> None:
    doc = sdk.__doc__ or ""
    referenced = re.findall(r"^    (\w+)  +\S", doc, flags=re.M)
    assert len(sdk.__all__) == len(set(sdk.__all__))
    assert sorted(referenced) == sorted(sdk.__all__), "the module docstring lists exactly __all__, once each"
    undocumented = []
    for name in sdk.__all__:
        obj = getattr(sdk, name)
        if isinstance(obj, type | types.FunctionType | types.ModuleType) and not (obj.__doc__ or "").strip():
            undocumented.append(name)
    assert not undocumented, f"no docstring: {undocumented}"


def _modules() -> list[str]:
    out = []
    for root in SOURCE_ROOTS:
        for f in sorted(root.rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            if parts:
                out.append(".".join(parts))
    return out


# One interpreter imports the slow third-party libraries once, then forks a child per module (two at a time):
# each child imports that module first, alone, as a fresh interpreter would. The schema package imports
# nothing of the rest, so once its own modules have been checked it is loaded before forking for the others.
_DRIVER = r"""
import importlib, json, os, sys, traceback
for lib in ("pydantic", "zenoh", "yaml", "pluggy", "numpy", "PIL.Image", "cv2", "h11", "paho.mqtt.client",
            "pymodbus.client", "prometheus_client", "scipy"):
    try:
        importlib.import_module(lib)
    except ImportError:
        pass
failures, running = {}, {}

def reap():
    pid, status = os.wait()
    name, r = running.pop(pid)
    with os.fdopen(r, "rb") as f:
        err = f.read().decode()
    if status:
        failures[name] = err or f"exit status {status}"

def check(names):
    for name in names:
        if len(running) >= 2:
            reap()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            loaded = [m for m in sys.modules
                      if m.startswith(("fleetmesh.", "fleetmesh_")) and not m.startswith("fleetmesh.schemas")]
            try:
                assert not loaded, f"loaded before {name}: {loaded}"
                importlib.import_module(name)
                code = 0
            except BaseException:
                os.write(w, traceback.format_exc(limit=-3).encode()[:60000])
                code = 1
            os._exit(code)
        os.close(w)
        running[pid] = (name, r)
    while running:
        reap()

modules = json.loads(sys.argv[1])
schemas = [m for m in modules if m == "fleetmesh.schemas" or m.startswith("fleetmesh.schemas.")]
assert not [m for m in sys.modules if m.startswith(("fleetmesh.", "fleetmesh_"))]
check(schemas)
importlib.import_module("fleetmesh.schemas")
assert not [m for m in sys.modules if m.startswith("fleetmesh.") and not m.startswith("fleetmesh.schemas")]
check([m for m in modules if m not in schemas])
print(json.dumps(failures))
"""


def _import_each_first(modules: list[str], cwd: Path, path: Path | None = None) -> dict[str, str]:
    """Module -> traceback of each module that fails to import first, alone (``path``: prepended to sys.path)."""
    env = {**os.environ, "PYTHONPATH": f"{path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"} if path else None
    res = subprocess.run(
        [sys.executable, "-c", _DRIVER, json.dumps(modules)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env=env,
    )
    assert res.returncode == 0, res.stderr
    failures: dict[str, str] = json.loads(res.stdout.strip().splitlines()[-1])
    return failures


def test_the_import_check_finds_a_cycle(tmp_path: Path) -> None:
    pkg = tmp_path / "src" / "cyclepkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from cyclepkg.b import B\nA = 1\n")
    (pkg / "b.py").write_text("from cyclepkg.a import A\nB = 2\n")
    (pkg / "c.py").write_text("import json\n")
    failures = _import_each_first(["cyclepkg.a", "cyclepkg.b", "cyclepkg.c"], tmp_path, path=tmp_path / "src")
    assert sorted(failures) == ["cyclepkg.a", "cyclepkg.b"]
    assert "partially initialized module" in failures["cyclepkg.a"]


def test_every_module_imports_first_alone(tmp_path: Path) -> None:
    modules = _modules()
    assert {
        "fleetmesh.gateway.infra.routing",
        "fleetmesh.gateway.sdk",
        "fleetmesh.connectors.mqtt.egress",
        "fleetmesh.schemas",
        "fleetmesh_udp.connector",
        "fleetmesh_demo.stack",
    } <= set(modules)
    failures = _import_each_first(modules, tmp_path)
    assert not failures, "\n\n".join(f"{name}:\n{err}" for name, err in failures.items())


# ---------------------------------------------------------------------- the config models are a leaf

MODELS = "fleetmesh.gateway.configmodels"
MODEL_LEAVES = {
    "fleetmesh.gateway.keys",
    "fleetmesh.gateway.backoff",
    "fleetmesh.gateway.limits",
    "fleetmesh.gateway.tls",
}
"""All the gateway modules the config models may import: helpers that import no other gateway module."""
LOADING_AND_RUNTIME = {
    "fleetmesh.gateway.config",
    "fleetmesh.gateway.yamlsource",
    "fleetmesh.gateway.contracts.plugins",
    "fleetmesh.gateway.contracts.hookspecs",
    "fleetmesh.gateway.engine.runtime",
    "fleetmesh.gateway.engine.reload",
    "fleetmesh.gateway.contracts.connector",
    "fleetmesh.gateway.contracts.service",
    "fleetmesh.gateway.contracts.egress",
    "fleetmesh.gateway.infra.routing",
    "fleetmesh.gateway.infra.bus",
    "fleetmesh.gateway.cli",
}


def _source_of(module: str, roots: list[Path]) -> Path | None:
    for root in roots:
        base = root.joinpath(*module.split("."))
        for f in (base.with_suffix(".py"), base / "__init__.py"):
            if f.is_file():
                return f
    return None


def imported_modules(module: str, roots: list[Path], package: str) -> set[str]:
    """The modules under ``package`` that ``module``'s source imports anywhere in it (module level, in a
    function, under TYPE_CHECKING): ``from package import name`` counts as ``package.name`` when that is one."""
    f = _source_of(module, roots)
    if f is None:
        return set()
    out: set[str] = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if _inside(a.name, package)}
        elif isinstance(node, ast.ImportFrom) and node.module and _inside(node.module, package):
            out.add(node.module)
            out |= {
                f"{node.module}.{a.name}"
                for a in node.names
                if _source_of(f"{node.module}.{a.name}", roots) is not None
            }
    out.discard(package)  # the namespace package itself holds nothing
    return out


def import_closure(module: str, roots: list[Path], package: str) -> dict[str, set[str]]:
    """Every module under ``package`` that importing ``module`` can reach, each with who imports it."""
    seen: dict[str, set[str]] = {}
    todo = [module]
    while todo:
        current = todo.pop()
        for dep in imported_modules(current, roots, package):
            if dep not in seen:
                todo.append(dep)
            seen.setdefault(dep, set()).add(current)
    return seen


def test_the_import_graph_check_sees_lazy_and_type_checking_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "models.py").write_text("from pkg import leaf\n")
    (pkg / "leaf.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.plugins import R\n")
    (pkg / "plugins.py").write_text("def f():\n    import pkg.runtime\n")
    (pkg / "runtime.py").write_text("import json\n")
    assert import_closure("pkg.models", [tmp_path], "pkg") == {
        "pkg.leaf": {"pkg.models"},
        "pkg.plugins": {"pkg.leaf"},
        "pkg.runtime": {"pkg.plugins"},
    }
    assert import_closure("pkg.runtime", [tmp_path], "pkg") == {}


def test_the_config_models_import_nothing_of_loading_or_the_runtime() -> None:
    closure = import_closure(MODELS, SOURCE_ROOTS, "fleetmesh.gateway")
    assert set(closure) <= MODEL_LEAVES, {m: sorted(by) for m, by in closure.items() if m not in MODEL_LEAVES}
    for leaf in MODEL_LEAVES:  # they really are leaves: nothing else of the gateway behind them
        assert not imported_modules(leaf, SOURCE_ROOTS, "fleetmesh.gateway"), leaf
    # the same seen from a fresh interpreter: importing the models loads no other gateway module
    probe = f"import sys, {MODELS}; print(sorted(m for m in sys.modules if m.startswith('fleetmesh.gateway.')))"
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    loaded = set(json.loads(res.stdout.strip().replace("'", '"')))
    assert MODELS in loaded and loaded - {MODELS} <= MODEL_LEAVES
    assert not loaded & LOADING_AND_RUNTIME


def test_config_loading_imports_neither_the_plugin_host_nor_the_runtime() -> None:
    # load_config is handed the plugin registry by its callers: nothing in loading reaches for it
    closure = import_closure("fleetmesh.gateway.config", SOURCE_ROOTS, "fleetmesh.gateway")
    # errors: a plugin's config check that exits is a config error (errors.plugin_code), a leaf itself
    assert set(closure) <= MODEL_LEAVES | {MODELS, "fleetmesh.gateway.yamlsource", "fleetmesh.gateway.errors"}, sorted(
        closure
    )


GATEWAY_SRC = REPO / "gateway" / "src"
LAYERS = ("leaves", "lang", "infra", "contracts", "engine", "tools")
"""The gateway's layers, bottom up: each imports only from its own layer and those below it."""
TOP_LEVEL_LAYER = {
    "keys": "leaves",
    "units": "leaves",
    "ratelimit": "leaves",
    "redact": "leaves",
    "backoff": "leaves",
    "tls": "leaves",
    "limits": "leaves",
    "errors": "leaves",
    "configmodels": "leaves",
    "yamlsource": "leaves",
    "config": "leaves",
    "lazyload": "leaves",
    "cli": "tools",
    "client": "tools",
    "docgen": "tools",
    "status": "tools",
    "watch": "tools",
    "testing": "tools",
    "sdk": "tools",
}
"""Modules directly in fleetmesh.gateway (the subpackages lang, infra, contracts, engine are layers themselves)."""


def _layer_of(module: str) -> str:
    parts = module.split(".")[2:]
    return parts[0] if parts[0] in LAYERS else TOP_LEVEL_LAYER[parts[0]]


def layer_violations(modules: list[str], roots: list[Path]) -> list[str]:
    """Imports (anywhere in a module: lazy and TYPE_CHECKING ones too) that point up the layers."""
    out = []
    for module in modules:
        for dep in imported_modules(module, roots, "fleetmesh.gateway"):
            if dep.count(".") == 2 and dep.split(".")[2] in LAYERS:
                continue  # a layer's package itself
            if LAYERS.index(_layer_of(dep)) > LAYERS.index(_layer_of(module)):
                out.append(f"{module} ({_layer_of(module)}) imports {dep} ({_layer_of(dep)})")
    return out


def test_gateway_imports_point_down_the_layers() -> None:
    modules = []
    for f in sorted((GATEWAY_SRC / "fleetmesh" / "gateway").rglob("*.py")):
        parts = list(f.relative_to(GATEWAY_SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 2:
            modules.append(".".join(parts))
    assert len(modules) > 40 and all(_layer_of(m) in LAYERS for m in modules)  # every module has its layer
    assert layer_violations(modules, [GATEWAY_SRC]) == []


def test_the_layer_check_sees_an_upward_type_import(tmp_path: Path) -> None:
    pkg = tmp_path / "fleetmesh" / "gateway"
    (pkg / "lang").mkdir(parents=True)
    (pkg / "contracts").mkdir()
    (pkg / "lang" / "codec.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fleetmesh.gateway.contracts.connector import H\n"
    )
    (pkg / "contracts" / "connector.py").write_text("from fleetmesh.gateway.lang import codec\n")
    assert layer_violations(["fleetmesh.gateway.lang.codec", "fleetmesh.gateway.contracts.connector"], [tmp_path]) == [
        "fleetmesh.gateway.lang.codec (lang) imports fleetmesh.gateway.contracts.connector (contracts)"
    ]
