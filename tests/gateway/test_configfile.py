"""Files a config names (certificates, keys, CA bundles; gateway.tls.ConfigFile): found relative to the
config's folder and refused at load unless regular files, for every TLS block that names one."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.tls import ConfigFile
from fleetmesh.gateway.yamlsource import ConfigError


class Holder(BaseModel):
    file: ConfigFile


def test_a_relative_file_is_found_in_the_configs_folder(tmp_path: Path) -> None:
    (tmp_path / "ca.pem").write_text("x")
    got = Holder.model_validate({"file": "ca.pem"}, context={"config_dir": tmp_path}).file
    assert got == tmp_path / "ca.pem" and got.is_absolute()
    assert Holder.model_validate({"file": str(tmp_path / "ca.pem")}).file == tmp_path / "ca.pem"


@pytest.mark.parametrize("kind", ["missing", "directory", "device", "fifo"])
def test_a_file_that_is_no_regular_file_is_refused(tmp_path: Path, kind: str) -> None:
    target = {"missing": tmp_path / "nope.pem", "directory": tmp_path, "device": Path("/dev/zero")}.get(kind)
    if kind == "fifo":
        target = tmp_path / "ca.pem"
        os.mkfifo(target)
    assert target is not None
    expected = "no such file" if kind == "missing" else "not a regular file"
    with pytest.raises(ValidationError, match=expected):
        Holder.model_validate({"file": str(target)}, context={"config_dir": tmp_path})


MQTT = """
    gateway: {{id: g1}}
    connectors:
      - type: mqtt
        name: air
        fleet: sensors
        broker: mqtts://127.0.0.1:18883
        tls: {{ca_file: {file}}}
        subscriptions:
          - topic: a/+
            format: text
            robot_id: {{topic_level: 1}}
            presence: {{path: value}}
"""
REST = """
    gateway: {{id: g1}}
    connectors:
      - type: rest
        name: mir
        fleet: mir
        robots: [{{id: r1, base_url: "https://127.0.0.1:9"}}]
        tls: {{ca_file: {file}}}
        endpoints:
          status: {{path: /status, interval: 1.0}}
        state:
          pose.x: {{source: status, path: x}}
"""
METRICS = """
    gateway: {{id: g1}}
    metrics: {{listen: "127.0.0.1:0", tls: {{cert: {file}, key: {file}}}}}
"""
MASSROBOTICS = """
    gateway: {{id: g1}}
    platforms:
      - id: mr
        insecure: true
        egress: {{type: massrobotics, url: "wss://127.0.0.1:9/", ca_file: {file}}}
"""


@pytest.mark.parametrize(
    ("text", "field"),
    [(MQTT, "tls.ca_file"), (REST, "tls.ca_file"), (METRICS, "tls.cert"), (MASSROBOTICS, "ca_file")],
    ids=["mqtt", "rest", "metrics", "massrobotics"],
)
def test_every_tls_file_a_config_names_is_checked_at_load(tmp_path: Path, text: str, field: str) -> None:
    fifo = tmp_path / "ca.pem"
    os.mkfifo(fifo)
    path = tmp_path / "gw.yaml"
    path.write_text(textwrap.dedent(text.format(file="ca.pem")))  # relative: in the config's folder
    with pytest.raises(ConfigError) as err:
        load_config(path, registry())
    message = str(err.value)
    assert f"{field}: not a regular file: {fifo}" in message, message
    path.write_text(textwrap.dedent(text.format(file="missing.pem")))
    with pytest.raises(ConfigError, match=f"no such file: {tmp_path / 'missing.pem'}"):
        load_config(path, registry())


def test_a_fifo_as_ca_file_fails_the_start_in_one_line_instead_of_hanging(tmp_path: Path) -> None:
    # it used to pass validation, then block the event loop's thread in OpenSSL's read of the FIFO,
    # where not even SIGTERM's handler could run: a gateway that neither started nor stopped
    os.mkfifo(tmp_path / "ca.pem")
    (tmp_path / "gw.yaml").write_text(textwrap.dedent(MQTT.format(file="ca.pem")))
    done = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(tmp_path / "gw.yaml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "connectors[0].tls.ca_file: not a regular file" in lines[0], done.stderr
