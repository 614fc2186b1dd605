"""Fixtures for the tcp connector: the ARCL-like robot (in-process, on a real socket) and configs built
from examples/configs/arcl.yaml."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

from fleetmesh.gateway.testing import import_script

REPO = Path(__file__).resolve().parents[3]
ROBOT_SCRIPT = REPO / "examples" / "robots" / "arcl_robot.py"
ARCL_YAML = REPO / "examples" / "configs" / "arcl.yaml"
PASSWORD = "s3cr3t-pw"


def _load_robot_module() -> ModuleType:
    return import_script(ROBOT_SCRIPT, "fleetmesh_example_arcl_robot")


@pytest.fixture
def arcl() -> ModuleType:
    """The example robot's module (examples/robots/arcl_robot.py)."""
    return _load_robot_module()


@pytest.fixture
def password(monkeypatch: pytest.MonkeyPatch) -> str:
    """The robot's password, also in ARCL_PASSWORD for the config's ${ARCL_PASSWORD}."""
    monkeypatch.setenv("ARCL_PASSWORD", PASSWORD)
    return PASSWORD


@pytest.fixture
async def robot(arcl: ModuleType, password: str) -> AsyncIterator[Any]:
    """An ARCL robot serving on 127.0.0.1 (``robot.port``), fast enough for tests."""
    bot = arcl.ArclRobot(password=password, speed=8000.0)
    server = await bot.serve("127.0.0.1", 0)
    bot.port = server.sockets[0].getsockname()[1]
    try:
        yield bot
    finally:
        await bot.close()


def arcl_connector(port: int | None = None, **overrides: Any) -> dict[str, Any]:
    """The connector block of examples/configs/arcl.yaml, with test pacing and ``overrides`` on top."""
    block = yaml.safe_load(ARCL_YAML.read_text())["connectors"][0]
    if port is not None:
        block["robots"] = [{"id": "ld-1", "host": "127.0.0.1", "port": port}]
    block["backoff"] = {"initial": 0.1, "maximum": 0.5, "jitter": 0.0}
    block["poll"][0]["period"] = 0.2
    block["session"]["keepalive"] = {"send": "echo", "period": 5, "idle_timeout": 5}
    block.update(overrides)
    return block


def gateway_yaml(*blocks: dict[str, Any], command_timeout: float = 20.0) -> str:
    """A gateway config text holding connector ``blocks``."""
    return yaml.safe_dump(
        {
            "gateway": {"id": "tcp-test", "command_timeout": command_timeout, "log_interval": 0.5},
            "connectors": list(blocks),
        },
        sort_keys=False,
    )


@pytest.fixture
def connector_block() -> Callable[..., dict[str, Any]]:
    """:func:`arcl_connector`."""
    return arcl_connector


@pytest.fixture
def config_text() -> Callable[..., str]:
    """:func:`gateway_yaml`."""
    return gateway_yaml
