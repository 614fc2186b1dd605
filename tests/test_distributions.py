"""Each distribution builds, installs alone from its wheel into a fresh venv, and imports.

This catches a dependency used but not declared. The plugin template is also
installed beside the gateway and must show up in `fleetmesh plugins`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

DISTRIBUTIONS = {
    "fleetmesh-schemas": ["fleetmesh.schemas", "fleetmesh.schemas.jsonschema"],
    "fleetmesh-gateway": ["fleetmesh.gateway.cli", "fleetmesh.gateway.engine.runtime", "fleetmesh.gateway.testing"],
    "fleetmesh-connector-rest": ["fleetmesh.connectors.rest.plugin"],
    "fleetmesh-connector-mqtt": ["fleetmesh.connectors.mqtt.plugin"],
    "fleetmesh-connector-tcp": ["fleetmesh.connectors.tcp.plugin"],
    "fleetmesh-connector-modbus": ["fleetmesh.connectors.modbus.plugin"],
    "fleetmesh-connector-ros2": ["fleetmesh.connectors.ros2.plugin"],
    "fleetmesh-egress-massrobotics": ["fleetmesh.connectors.massrobotics.egress"],
    "fleetmesh-mapmerge": ["fleetmesh.mapmerge", "fleetmesh.mapmerge.plugin"],
    "fleetmesh-dashboard": ["fleetmesh.dashboard.plugin", "fleetmesh.dashboard.egress", "fleetmesh.dashboard.cli"],
}

UV = os.environ.get("FLEETMESH_UV") or shutil.which("uv")
"""uv builds the wheels: the one ./run bootstrapped (it exports FLEETMESH_UV), else the one on PATH."""


@pytest.fixture(scope="module", autouse=True)
def _uv() -> None:
    if UV is None:
        pytest.fail("uv is needed to build the wheels: run the suite with ./run test (it bootstraps uv)")


@pytest.fixture(scope="module")
def wheels(tmp_path_factory: pytest.TempPathFactory) -> Path:
    assert UV is not None
    out = tmp_path_factory.mktemp("wheels")
    subprocess.run([UV, "build", "--all-packages", "--wheel", "--out-dir", str(out), "--quiet"], cwd=REPO, check=True)
    return out


def _venv(tmp_path: Path, wheels: Path, *packages: str) -> Path:
    assert UV is not None
    venv = tmp_path / "venv"
    subprocess.run([UV, "venv", "--quiet", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [UV, "pip", "install", "--quiet", "--python", str(python), "--find-links", str(wheels), *packages], check=True
    )
    return python


@pytest.mark.parametrize("dist", sorted(DISTRIBUTIONS))
def test_distribution_installs_alone_and_imports(dist: str, wheels: Path, tmp_path: Path) -> None:
    assert list(wheels.glob(f"{dist.replace('-', '_')}-0.1.0-*.whl")), f"no wheel built for {dist}"
    python = _venv(tmp_path, wheels, dist)
    code = "; ".join(f"import {m}" for m in DISTRIBUTIONS[dist])
    res = subprocess.run([str(python), "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    if dist != "fleetmesh-schemas":  # the namespace package: no __init__ at fleetmesh/
        res = subprocess.run(
            [str(python), "-c", "import fleetmesh; print(fleetmesh.__file__)"], capture_output=True, text=True
        )
        assert res.stdout.strip() == "None", "fleetmesh must stay a PEP 420 namespace package"


def test_template_plugin_installs_with_pip_and_is_listed(wheels: Path, tmp_path: Path) -> None:
    python = _venv(tmp_path, wheels, "fleetmesh-gateway", str(REPO / "examples" / "plugin-template"))
    res = subprocess.run([str(python.parent / "fleetmesh"), "plugins", "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["udpjson"]["distribution"] == "fleetmesh-connector-udpjson"
    assert rows["udpjson"]["provides"] == "connector:udpjson" and rows["udpjson"]["status"] == "ok"
