"""Fixtures of the gateway's hostile-input tests: a real MQTT broker, a real HTTP POST."""

from __future__ import annotations

import urllib.error
import urllib.request
from collections.abc import Callable, Iterator

import pytest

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
