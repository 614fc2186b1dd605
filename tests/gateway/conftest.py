"""Fixtures of the gateway tests: a platform's webhook endpoint, HTTP GETs and POSTs from a thread,
a real MQTT broker, and the fuzz tests' hypothesis profiles."""

from __future__ import annotations

import asyncio
import json
import os
import ssl
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hypothesis import HealthCheck, settings

from fleetmesh.connectors.mqtt.broker import Broker, start_broker
from fleetmesh.gateway.testing import WebhookPlatform


def zenoh_client(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Session:
    """A platform's own Zenoh session in client mode, with usrpwd credentials when given."""
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }
    if user:
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


@dataclass
class Reply:
    """One HTTP answer."""

    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


async def http_get(url: str, *, headers: dict[str, str] | None = None, context: ssl.SSLContext | None = None) -> Reply:
    """GET ``url`` with urllib on a thread (a real client, off the gateway's loop); 4xx/5xx are replies too."""

    def run() -> Reply:
        req = urllib.request.Request(url, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=10, context=context) as resp:
                return Reply(resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read())
        except urllib.error.HTTPError as err:
            return Reply(err.code, {k.lower(): v for k, v in err.headers.items()}, err.read())

    return await asyncio.to_thread(run)


@pytest.fixture
def platform() -> Iterator[WebhookPlatform]:
    """A running webhook endpoint on 127.0.0.1, taking every batch (``platform.status = 503``: away)."""
    with WebhookPlatform() as p:
        yield p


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
settings.register_profile(
    "fuzz",
    max_examples=200,
    derandomize=True,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "fuzz-slow",
    max_examples=10_000,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """With FLEETMESH_FUZZ=slow the fuzz tests of this folder are slow ones, with an hour each."""
    if os.environ.get("FLEETMESH_FUZZ") != "slow":
        return
    here = Path(__file__).parent
    for item in items:
        if "fuzz" in item.name and here in Path(str(item.path)).parents:
            item.add_marker(pytest.mark.slow)
            item.add_marker(pytest.mark.timeout(3600))
