"""Fixtures of the gateway's hostile-input tests: a real MQTT broker, a real HTTP POST."""

from __future__ import annotations

import os
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from fleetmesh.connectors.mqtt.broker import Broker, start_broker


@pytest.fixture
def broker() -> Iterator[Broker]:
    """A Mosquitto broker on 127.0.0.1 (amqtt when Mosquitto is absent), fresh for the test."""
    with start_broker(prefer="mosquitto") as b:
        yield b


@pytest.fixture
def post() -> Callable[[str, bytes], int]:
    """``post(url, body)``: POST ``body`` as JSON, return the status code (error codes included)."""
    return _post


def _post(url: str, body: bytes) -> int:
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            return int(resp.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


# The fuzz tests' sizes: a fixed sample in the default suite, ten thousand random inputs each with
# FLEETMESH_FUZZ=slow (e.g. `FLEETMESH_FUZZ=slow ./run test tests/gateway -k fuzz`).
settings.register_profile("fuzz", max_examples=200, derandomize=True, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("fuzz-slow", max_examples=10_000, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """With FLEETMESH_FUZZ=slow the fuzz tests of this folder are slow ones, with an hour each."""
    if os.environ.get("FLEETMESH_FUZZ") != "slow":
        return
    here = Path(__file__).parent
    for item in items:
        if "fuzz" in item.name and here in Path(str(item.path)).parents:
            item.add_marker(pytest.mark.slow)
            item.add_marker(pytest.mark.timeout(3600))
