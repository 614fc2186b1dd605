"""Fixtures for the REST connector's tests: the simulated MiR fleet as a real server in a subprocess,
and gateway configs built from examples/configs/mir.yaml with test-sized periods."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from fleetmesh.gateway.testing import Cert, free_port, make_pki

REPO = Path(__file__).resolve().parents[3]
SIMULATOR = REPO / "examples" / "robots" / "rest_robot.py"
EXAMPLE = REPO / "examples" / "configs" / "mir.yaml"
PASSWORD = "s3cret-for-tests"


class SimFleet:
    """The simulator process: start, kill, restart, admin calls, direct reads."""

    def __init__(self, robots: int = 3, password: str | None = PASSWORD, extra: tuple[str, ...] = ()):
        self.robots = robots
        self.password = password
        self.extra = extra
        self.port = free_port()
        self.proc: subprocess.Popen[str] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        cmd = [
            sys.executable,
            str(SIMULATOR),
            "--port",
            str(self.port),
            "--robots",
            str(self.robots),
            "--speed",
            "4",
            *self.extra,
        ]
        if self.password:
            cmd += ["--password", self.password]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert "rest_robot:" in line, f"simulator did not start: {line!r}"

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
            self.proc = None

    def admin(self, n: int, **body: Any) -> dict[str, Any]:
        req = urllib.request.Request(f"{self.url}/admin/robots/{n}", data=json.dumps(body).encode(), method="POST")
        with urllib.request.urlopen(req, timeout=5) as resp:
            return json.loads(resp.read())

    def status(self, n: int) -> dict[str, Any]:
        req = urllib.request.Request(f"{self.url}/robots/{n}/api/v2.0.0/status")
        if self.password:
            import base64

            req.add_header("Authorization", "Basic " + base64.b64encode(f"admin:{self.password}".encode()).decode())
        with urllib.request.urlopen(req, timeout=5) as resp:
            return json.loads(resp.read())


@pytest.fixture
def sim() -> Iterator[SimFleet]:
    """Three simulated robots with basic auth, on a free loopback port."""
    fleet = SimFleet()
    fleet.start()
    try:
        yield fleet
    finally:
        fleet.kill()


@pytest.fixture
def example() -> dict[str, Any]:
    """The mir.yaml example as plain data (no substitution)."""
    return yaml.safe_load(EXAMPLE.read_text())


def gateway_yaml(example: dict[str, Any], port: int, *, period: float = 0.1, **overrides: Any) -> str:
    """The example's connector pointed at ``port``, with short periods, a short backoff and ``overrides``."""
    block = copy.deepcopy(example["connectors"][0])
    block["base_url"] = f"http://127.0.0.1:{port}/robots/${{n}}"
    block["offline_after"] = 2
    block["backoff"] = {"initial": 0.1, "maximum": 0.5}
    block["timeouts"] = {"connect": 0.5, "read": 1.0}
    for ep in block["endpoints"]:
        ep["period"] = period
    block.update(overrides)
    doc = {"gateway": {"id": "test-gw", "log_interval": 0.5, "command_timeout": 5}, "connectors": [block]}
    return yaml.safe_dump(doc, sort_keys=False)


@pytest.fixture(autouse=True)
def _password(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MIR_PASSWORD", PASSWORD)


def wait_port_closed(port: int, timeout: float = 5.0) -> None:
    """Until nothing accepts on ``port``."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) != 0:
                return
        time.sleep(0.05)


@pytest.fixture
def gw_yaml(example: dict[str, Any]) -> Any:
    """``gw_yaml(port, period=..., **overrides)``: a gateway config text for the simulator on ``port``."""
    return lambda port, **kw: gateway_yaml(example, port, **kw)


@pytest.fixture
def sim_factory() -> Iterator[Any]:
    """``sim_factory(robots=..., password=..., extra=(...))``: more simulators, started, killed at the end."""
    made: list[SimFleet] = []

    def make(**kw: Any) -> SimFleet:
        fleet = SimFleet(**kw)
        fleet.start()
        made.append(fleet)
        return fleet

    yield make
    for fleet in made:
        fleet.kill()


class RawReply:
    """What a server sent back on a raw socket until it closed (or ``wait`` passed)."""

    def __init__(self, data: bytes, closed: bool):
        self.data = data
        self.closed = closed
        head, _, self.body = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ", 2)
        self.status = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
        self.headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}

    def json(self) -> Any:
        return json.loads(self.body)


async def raw_exchange(port: int, data: bytes, wait: float = 5.0) -> RawReply:
    """Send ``data`` as is on a new connection to 127.0.0.1:``port``; read until the server closes."""
    import asyncio

    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(data)
        await writer.drain()
        got = b""
        try:
            async with asyncio.timeout(wait):
                while chunk := await reader.read(65536):
                    got += chunk
            return RawReply(got, closed=True)
        except TimeoutError:
            return RawReply(got, closed=False)
        except ConnectionResetError:
            return RawReply(got, closed=True)
    finally:
        writer.close()


@pytest.fixture
def raw_http() -> Any:
    """``await raw_http(port, bytes)``: a :class:`RawReply` (see :func:`raw_exchange`)."""
    return raw_exchange


@pytest.fixture
def pki(tmp_path: Path) -> Path:
    """A folder with a CA (ca.pem), a server and a client certificate it signed for 127.0.0.1, and a
    self-signed certificate nobody trusts (self.pem); each with its .key (:func:`make_pki`)."""
    return make_pki(tmp_path / "pki", "server", "client", Cert("self", issuer="self"))


def _hypothesis_profiles() -> None:
    """A ``slow`` profile (10,000 inputs per property) unless the suite's root conftest registered one."""
    from hypothesis import settings
    from hypothesis.errors import InvalidArgument

    try:
        settings.get_profile("slow")
    except InvalidArgument:
        settings.register_profile("slow", max_examples=10_000)


_hypothesis_profiles()
