"""Packaging: ``./run build``, the OCI image definition, the compose file and the systemd unit.

Docker cannot run here, so the Dockerfile is parsed with BuildKit's own parser
(the ``dockerfile`` package) and its install stage's script is run for real
(pip, a fresh venv, the plugins asked for) with its paths moved to a temporary
folder. The systemd unit is checked by ``systemd-analyze verify`` and
``systemd-analyze security``.
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import dockerfile
import pytest
import yaml

from fleetmesh.gateway.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
PACKAGING = REPO / "packaging"


def _members() -> dict[str, Path]:
    """Every distribution of the workspace: its name and folder."""
    root = tomllib.loads((REPO / "pyproject.toml").read_text())
    out = {}
    for member in root["tool"]["uv"]["workspace"]["members"]:
        project = tomllib.loads((REPO / member / "pyproject.toml").read_text())["project"]
        out[project["name"]] = REPO / member
    return out


@pytest.fixture(scope="module")
def wheels(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    res = subprocess.run([str(REPO / "run"), "build", str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return out


def test_a_command_through_run_sees_the_callers_directory(tmp_path: Path) -> None:
    """``./run <cmd...>`` runs in the workspace's environment but where it was called, so that relative paths
    (``path/to/run fleetmesh map merge a.yaml b.yaml``) are the caller's, not the checkout's."""
    (tmp_path / "here.txt").write_text("x")
    code = "import os, sys; print(os.getcwd()); import fleetmesh.gateway; print(open('here.txt').read())"
    res = subprocess.run(
        [str(REPO / "run"), "python", "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == [str(tmp_path), "x"]


def test_run_build_makes_a_wheel_of_every_distribution(wheels: Path) -> None:
    built = {p.name.split("-0.1.0-")[0] for p in wheels.glob("*.whl")}
    assert built == {name.replace("-", "_") for name in _members()}
    [gateway] = wheels.glob("fleetmesh_gateway-*.whl")
    with zipfile.ZipFile(gateway) as z:
        meta = z.read("fleetmesh_gateway-0.1.0.dist-info/METADATA").decode()
        names = z.namelist()
    requires = re.findall(r"^Requires-Dist: ([A-Za-z0-9_.-]+)", meta, re.M)
    assert {"prometheus-client", "h11", "eclipse-zenoh", "pydantic"} <= set(requires)
    assert {
        "fleetmesh/gateway/engine/metrics.py",
        "fleetmesh/gateway/engine/health.py",
        "fleetmesh/gateway/infra/logformat.py",
    } <= set(names)


# ---------------------------------------------------------------------- the OCI image


def _stages() -> list[tuple[str, list[dockerfile.Command]]]:
    stages: list[tuple[str, list[dockerfile.Command]]] = []
    for cmd in dockerfile.parse_file(str(PACKAGING / "Dockerfile")):
        if cmd.cmd == "FROM":
            assert len(cmd.value) == 3 and cmd.value[1].upper() == "AS", "every stage is named"
            stages.append((cmd.value[2], []))
        elif stages:
            stages[-1][1].append(cmd)
    return stages


def test_dockerfile_is_multi_stage_and_runs_as_a_non_root_user() -> None:
    stages = _stages()
    assert [name for name, _ in stages] == ["wheels", "install", "runtime"]
    for i, (_, cmds) in enumerate(stages):  # each COPY --from names an earlier stage
        for c in cmds:
            for flag in c.flags:
                if flag.startswith("--from="):
                    assert flag.removeprefix("--from=") in [n for n, _ in stages[:i]]
    runtime = dict(stages)["runtime"]
    users = [c.value[0] for c in runtime if c.cmd == "USER"]
    assert users and users[-1].split(":")[0] not in ("0", "root")
    assert int(users[-1].split(":")[0]) >= 1000
    assert "--uid 10001" in " ".join(c.value[0] for c in runtime if c.cmd == "RUN")
    entry = [c.value for c in runtime if c.cmd == "ENTRYPOINT"][-1]
    cmd = [c.value for c in runtime if c.cmd == "CMD"][-1]
    assert entry == ("fleetmesh",)
    build_parser().parse_args(list(cmd))  # a valid `fleetmesh run` invocation
    assert not any(c.cmd in ("RUN", "COPY") for c in runtime[[c.cmd for c in runtime].index("USER") :]), (
        "nothing is installed after dropping root"
    )
    wheels_run = [c.value[0] for c in dict(stages)["wheels"] if c.cmd == "RUN"]
    assert any("uv build --all-packages --wheel" in r for r in wheels_run)  # what ./run build does


def test_dockerignore_keeps_the_sources_and_drops_the_rest() -> None:
    patterns = [
        line
        for line in (PACKAGING / "Dockerfile.dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert {".git", ".venv", "uv.lock"} <= set(patterns)
    for path in ["pyproject.toml", *[str(p.relative_to(REPO)) for p in _members().values()]]:
        assert not any(path == p or path.startswith(p.rstrip("/") + "/") for p in patterns), path


def _install_script() -> str:
    install = dict(_stages())["install"]
    [script] = [c.value[0] for c in install if c.cmd == "RUN"]
    return script


@pytest.fixture
def image_root(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """Where the install stage's /opt/fleetmesh goes, and a PATH whose ``python`` is this interpreter."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "python").symlink_to(sys.executable)
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
    env.pop("VIRTUAL_ENV", None)
    return tmp_path / "opt-fleetmesh", env


def test_the_install_stage_installs_only_the_plugins_asked_for(
    wheels: Path, image_root: tuple[Path, dict[str, str]]
) -> None:
    prefix, env = image_root
    script = _install_script().replace("/opt/fleetmesh", str(prefix)).replace("/wheels", str(wheels))
    res = subprocess.run(
        ["sh", "-c", script], env={**env, "PLUGINS": "mqtt modbus"}, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stdout + res.stderr
    listed = subprocess.run(
        [str(prefix / "bin" / "fleetmesh"), "plugins", "--json"], capture_output=True, text=True, check=True
    )
    dists = {row["distribution"] for row in json.loads(listed.stdout)}
    assert dists == {"fleetmesh-gateway", "fleetmesh-connector-mqtt", "fleetmesh-connector-modbus"}
    assert (prefix / "bin" / "pip").exists()  # installed with pip alone, into a fresh venv


def test_the_install_stage_refuses_an_unknown_plugin(tmp_path: Path, image_root: tuple[Path, dict[str, str]]) -> None:
    prefix, env = image_root
    script = _install_script().replace("/opt/fleetmesh", str(prefix)).replace("/wheels", str(tmp_path))
    res = subprocess.run(["sh", "-c", script], env={**env, "PLUGINS": "mqtt ftp"}, capture_output=True, text=True)
    assert res.returncode == 1 and "unknown plugin 'ftp'" in res.stderr
    assert not prefix.exists()


# ---------------------------------------------------------------------- compose


def test_compose_runs_zenohd_mosquitto_and_a_gateway_whose_config_validates(tmp_path: Path) -> None:
    compose = yaml.safe_load((PACKAGING / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"zenohd", "mosquitto", "gateway"}
    for svc in services.values():
        for volume in svc.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (PACKAGING / source).is_file(), source
    gw = services["gateway"]
    assert (PACKAGING / gw["build"]["context"] / gw["build"]["dockerfile"]).resolve() == PACKAGING / "Dockerfile"
    assert set(gw["depends_on"]) == {"zenohd", "mosquitto"}
    assert gw["read_only"] is True and gw["cap_drop"] == ["ALL"]
    build_parser().parse_args(gw["command"])

    config_path = PACKAGING / "compose" / "gateway.yaml"
    res = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(config_path)],
        env={**os.environ, "FM_TOKEN": "x"},
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    config = yaml.safe_load(config_path.read_text())
    assert config["bus"]["connect"] == ["tcp/zenohd:7447"] and config["bus"]["mode"] == "client"
    assert {c["broker"] for c in config["connectors"] if c["type"] == "mqtt"} == {"mqtt://mosquitto:1883"}
    metrics_port = config["metrics"]["listen"].rsplit(":", 1)[1]
    assert f"127.0.0.1:{metrics_port}:{metrics_port}" in gw["ports"]
    assert f"127.0.0.1:{metrics_port}/healthz" in " ".join(gw["healthcheck"]["test"])

    router = (PACKAGING / "compose" / "zenohd.json5").read_text()
    router = json.loads("\n".join(line for line in router.splitlines() if not line.lstrip().startswith("//")))
    assert router["mode"] == "router" and router["scouting"]["multicast"]["enabled"] is False
    assert "tcp/0.0.0.0:7447" in router["listen"]["endpoints"]
    mosquitto = (PACKAGING / "compose" / "mosquitto.conf").read_text()
    assert re.search(r"^listener 1883\b", mosquitto, re.M)


# ---------------------------------------------------------------------- systemd

UNIT = PACKAGING / "fleetmesh@.service"


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(UNIT.read_text())
    return parser


def test_systemd_unit_is_sandboxed_and_restarts_on_failure() -> None:
    service = _unit()["Service"]
    expected = {
        "DynamicUser": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "NoNewPrivileges": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "yes",
        "Restart": "on-failure",
        "LimitNOFILE": "65536",
        "CapabilityBoundingSet": "",
        "StateDirectory": "fleetmesh/%i",
    }
    assert {k: service.get(k) for k in expected} == expected
    assert service["ExecReload"] == "/bin/kill -HUP $MAINPID"  # systemctl reload: SIGHUP, a config reload
    start = shlex.split(service["ExecStart"])
    assert start[0] == "/opt/fleetmesh/bin/fleetmesh"
    args = build_parser().parse_args(start[1:])
    assert args.config == "/etc/fleetmesh/%i.yaml" and args.log_format == "json"


def test_systemd_analyze_verifies_the_unit_and_rates_its_exposure_low(tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    assert tool, "systemd-analyze is missing: ./run test installs it (apt-get install systemd)"
    # verify checks that ExecStart's program exists: point the install prefix at this environment's
    text = UNIT.read_text()
    assert text.count("/opt/fleetmesh/bin/fleetmesh") == 2
    instance = tmp_path / "fleetmesh@site-a.service"
    instance.write_text(text.replace("/opt/fleetmesh", sys.prefix))
    verify = subprocess.run([tool, "verify", str(instance)], capture_output=True, text=True)
    assert verify.returncode == 0 and verify.stdout + verify.stderr == "", verify.stdout + verify.stderr
    security = subprocess.run(
        [tool, "security", "--offline=yes", "--threshold=15", str(instance)], capture_output=True, text=True
    )
    assert security.returncode == 0, security.stdout[-2000:]  # exposure 1.5 or less (of 10)
    exposure = float(re.findall(r"Overall exposure level for \S+: ([\d.]+)", security.stdout)[0])
    assert exposure <= 1.5
    broken = tmp_path / "broken@site-a.service"
    broken.write_text(instance.read_text().replace("ProtectSystem=", "ProtectSytem="))
    bad = subprocess.run([tool, "verify", str(broken)], capture_output=True, text=True)
    assert "Unknown key 'ProtectSytem'" in bad.stderr  # the check above would have caught a typo
