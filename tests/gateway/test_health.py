"""/healthz, /readyz and ``fleetmesh status`` against real gateways: a real HTTP listener (TLS with openssl-made
certificates), a real bus, a connector that cannot bind its port, a platform that stops taking deliveries."""

from __future__ import annotations

import asyncio
import json
import socket
import ssl
import subprocess
import sys
import time
import urllib.error
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from fleetmesh.gateway import keys
from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.infra.bus import Bus, QueryError
from fleetmesh.gateway.testing import (
    WebhookPlatform,
    client_context,
    consumer_bus,
    free_port,
    make_pki,
    running_gateway,
    wait_until,
)
from fleetmesh.mapmerge import GridMap, save_map

from .conftest import http_get

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli"]


def sim(name: str = "good") -> str:
    return f"  - {{type: sim, name: {name}, fleet: demo, robots: 2, rate: 10}}\n"


def gateway_yaml(
    port: int, connectors: str, extra: str = "", metrics: str = "", restart: str = "{initial: 0.1, maximum: 0.3}"
) -> str:
    return (
        f"gateway: {{id: health-test, restart: {restart}}}\n"
        f'metrics: {{listen: "127.0.0.1:{port}"{metrics}}}\n'
        f"connectors:\n{connectors}{extra}"
    )


async def probe(port: int, path: str) -> tuple[int, dict[str, Any]]:
    reply = await http_get(f"http://127.0.0.1:{port}{path}")
    assert reply.headers["content-type"] == "application/json"
    return reply.status, reply.json()


async def cli_status(endpoint: str, *args: str) -> tuple[int, str]:
    """``fleetmesh status`` in another process, while this test's loop keeps the gateway running."""
    proc = await asyncio.create_subprocess_exec(
        *CLI, "status", "-e", endpoint, *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    out, _ = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode()


async def test_ready_after_start_and_the_same_on_the_bus() -> None:
    port = free_port()
    async with running_gateway(gateway_yaml(port, sim())) as gw, consumer_bus(gw) as bus:
        status, ready = await probe(port, "/readyz")
        assert (status, ready["ready"], ready["problems"]) == (200, True, [])
        assert ready["connectors"] == {
            "good": {
                "state": "running",
                "for_seconds": ready["connectors"]["good"]["for_seconds"],
                "restarts": 0,
                "robots": 2,
                "online": 2,
            }
        }
        status, health = await probe(port, "/healthz")
        assert (status, health["healthy"]) == (200, True)
        assert 0 <= health["loop_lag_worst_seconds"] < 5
        head = await http_get(f"http://127.0.0.1:{port}/readyz")
        assert head.status == 200

        report = (await bus.get(keys.health("health-test")))[0].json()
        assert report["readiness"]["ready"] and report["health"]["healthy"]
        with pytest.raises(QueryError, match="exact key only"):  # a wildcard that intersects the key is refused
            await bus.get(f"{keys.GATEWAY}/*/health")
        code, out = await cli_status(gw.endpoint)  # type: ignore[attr-defined]
        assert code == 0, out
        assert out.split() == ["health-test", "healthy", "ready"]
        code, out = await cli_status(gw.endpoint, "--json", "--gateway", "health-test")  # type: ignore[attr-defined]
        assert code == 0 and json.loads(out)["health-test"]["readiness"]["connectors"]["good"]["state"] == "running"
    code, out = await cli_status(gw.endpoint, "--timeout", "1")  # type: ignore[attr-defined]
    assert code == 2 and "cannot open the Zenoh session" in out  # nobody answers any more


@pytest.fixture
def taken_port() -> Iterator[socket.socket]:
    """A port somebody else listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s


async def test_not_ready_while_a_connector_cannot_start_and_ready_once_it_can(taken_port: socket.socket) -> None:
    port = free_port()
    busy = taken_port.getsockname()[1]
    pushy = (
        f"  - type: rest\n    name: pushy\n    fleet: pushed\n    robots: [p1]\n"
        f"    push: {{port: {busy}, state: {{pose.x: {{path: x}}, pose.y: {{path: y}}}}}}\n"
    )
    # restarts 5 s apart: what follows the first crash (probes, a scrape, `fleetmesh status` in a process of its
    # own) sees the connector crashed, not starting again in between (0.1 s apart, it sometimes did)
    restart = "{initial: 5, maximum: 5, jitter: 0}"
    async with running_gateway(gateway_yaml(port, sim() + pushy, restart=restart)) as gw:
        await wait_until(lambda: gw.contexts["pushy"].counters.restarts >= 1, message="a crash")
        status, ready = await probe(port, "/readyz")
        assert status == 503 and not ready["ready"]
        [problem] = ready["problems"]
        assert problem.startswith("connector pushy: crashed (OSError") and "restarting" in problem
        assert ready["connectors"]["good"]["state"] == "running"
        assert ready["connectors"]["pushy"]["state"] == "crashed"
        assert (await probe(port, "/healthz"))[0] == 200  # alive all the same: a restart would not help
        scraped = await http_get(f"http://127.0.0.1:{port}/metrics")
        samples = {
            (m.name, tuple(sorted(m.labels.items()))): m.value
            for f in text_string_to_metric_families(scraped.body.decode())
            for m in f.samples
        }
        assert samples[("fleetmesh_gateway_ready", ())] == 0
        assert samples[("fleetmesh_connector_restarts_total", (("connector", "pushy"),))] >= 1
        assert samples[("fleetmesh_connector_restarts_total", (("connector", "good"),))] == 0
        assert samples[("fleetmesh_connector_last_error_timestamp_seconds", (("connector", "pushy"),))] > 0
        code, out = await cli_status(gw.endpoint)  # type: ignore[attr-defined]
        assert code == 1
        assert out.splitlines()[0].split() == ["health-test", "healthy", "NOT", "READY"]
        assert out.splitlines()[1].startswith("  - connector pushy: crashed (OSError")

        taken_port.close()  # the port is free now: the next restart binds it

        async def ready_now() -> bool:
            return (await probe(port, "/readyz"))[0] == 200

        await wait_until(ready_now, message="ready after the connector's restart")


async def test_not_ready_while_an_egress_is_stalled(tmp_path: Path, platform: WebhookPlatform) -> None:
    port = free_port()
    platform.status = 503  # the platform answers, but takes nothing: delivery is retried, rows pile up
    egress = (
        f"platforms:\n  - id: wms\n    egress:\n      type: webhook\n      url: {platform.url}\n"
        f"      backoff: {{initial: 0.05, maximum: 0.1}}\n      buffer: {{path: {tmp_path}/wms.sqlite}}\n"
    )
    async with running_gateway(gateway_yaml(port, sim(), egress, ", egress_stall_after: 1.0")) as gw:

        async def readyz() -> tuple[int, dict[str, Any]]:
            return await probe(port, "/readyz")

        _, ready = await wait_until(lambda: _first_of(readyz, 503), message="stalled")
        [problem] = ready["problems"]
        assert problem.startswith("egress wms: ") and "messages held, none delivered for" in problem
        assert ready["egress"]["wms"]["stalled"] is True and ready["egress"]["wms"]["buffered"] > 0
        assert (await probe(port, "/healthz"))[0] == 200
        platform.status = 204
        _, ready = await wait_until(lambda: _first_of(readyz, 200), message="delivering again")
        assert ready["egress"]["wms"]["stalled"] is False and gw.extensions[0].buffer.stats.delivered > 0


async def test_not_ready_while_a_service_crashes_and_ready_once_it_runs(tmp_path: Path) -> None:
    # a crashing service was no problem of readiness (only connectors were looked at) and its restarts were
    # never counted: /readyz said ready and fleetmesh_service_restarts_total 0 while it crashed every second
    plan = save_map(GridMap(np.full((40, 40), 100, np.int8), 0.05), tmp_path / "plan.yaml")
    port = free_port()
    site = f"services:\n  - {{type: site, site: plant, floor_plan: {plan}}}\n"
    config = load_config("<test>.yaml", registry(), text=gateway_yaml(port, sim(), site))
    config.bus.listen = [f"tcp/127.0.0.1:{free_port()}"]
    away = plan.rename(tmp_path / "away.yaml")  # gone after the config was checked: an unmounted share
    gw = Gateway(config, registry())
    await gw.start()
    try:
        await wait_until(lambda: gw.stats.connectors["service:site"].restarts >= 1, message="a crash")
        status, ready = await probe(port, "/readyz")
        assert status == 503
        [problem] = ready["problems"]
        assert problem.startswith("service site: crashed (MapFileError") and "restarting" in problem
        assert ready["services"]["site"]["state"] == "crashed" and ready["services"]["site"]["restarts"] >= 1
        scraped = await http_get(f"http://127.0.0.1:{port}/metrics")
        samples = {
            (m.name, tuple(sorted(m.labels.items()))): m.value
            for f in text_string_to_metric_families(scraped.body.decode())
            for m in f.samples
        }
        assert samples[("fleetmesh_service_restarts_total", (("service", "site"),))] >= 1
        assert samples[("fleetmesh_service_last_error_timestamp_seconds", (("service", "site"),))] > 0
        away.rename(plan)

        async def ready_now() -> bool:
            return (await probe(port, "/readyz"))[0] == 200

        await wait_until(ready_now, message="ready once the service runs")
        assert (await probe(port, "/readyz"))[1]["services"]["site"]["state"] == "running"
    finally:
        await gw.stop()


async def _first_of(call, status: int):  # type: ignore[no-untyped-def]
    got = await call()
    return got if got[0] == status else None


async def test_a_blocked_event_loop_fails_healthz_until_the_window_passes() -> None:
    port = free_port()
    async with running_gateway(gateway_yaml(port, sim(), metrics=", max_loop_lag: 0.5, lag_window: 2")):
        await wait_until(lambda: _healthy(port), message="healthy")
        time.sleep(1.2)  # the gateway's loop is this test's: block it as a stuck handler would
        status, health = await probe(port, "/healthz")
        assert status == 503 and not health["healthy"]
        assert health["loop_lag_worst_seconds"] >= 1.2 - 0.25  # less the part of a tick that was due anyway
        assert health["problems"][0].startswith("event loop lagged ")
        assert (await probe(port, "/readyz"))[0] == 200  # readiness is about the parts, not the loop
        await wait_until(lambda: _healthy(port), message="healthy again")


async def _healthy(port: int) -> bool:
    return (await probe(port, "/healthz"))[0] == 200


# ---------------------------------------------------------------------- TLS


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA, a server certificate for 127.0.0.1 and a client certificate, made by openssl."""
    return make_pki(tmp_path_factory.mktemp("pki"))


async def test_tls_with_required_client_certificates(pki: Path) -> None:
    port = free_port()
    tls = f", tls: {{cert: {pki}/server.pem, key: {pki}/server.key, client_ca: {pki}/ca.pem}}"
    async with running_gateway(gateway_yaml(port, sim(), metrics=tls)) as gw:
        assert gw.ops is not None and gw.ops.url == f"https://127.0.0.1:{port}"
        ok = await http_get(f"https://127.0.0.1:{port}/readyz", context=client_context(pki, True))
        assert ok.status == 200 and ok.json()["ready"]
        scraped = await http_get(f"https://127.0.0.1:{port}/metrics", context=client_context(pki, True))
        assert b"fleetmesh_connector_messages_received_total" in scraped.body
        with pytest.raises((urllib.error.URLError, ssl.SSLError, ConnectionError)):
            await http_get(f"https://127.0.0.1:{port}/readyz", context=client_context(pki, False))
        with pytest.raises((urllib.error.URLError, ConnectionError)):
            await http_get(f"http://127.0.0.1:{port}/readyz")  # plain HTTP gets no answer
        untrusting = ssl.create_default_context()  # the system's CAs do not know the server
        untrusting.load_cert_chain(pki / "client.pem", pki / "client.key")
        with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
            await http_get(f"https://127.0.0.1:{port}/readyz", context=untrusting)
        assert (await http_get(f"https://127.0.0.1:{port}/healthz", context=client_context(pki, True))).status == 200


async def test_tls_with_optional_client_certificates(pki: Path, tmp_path: Path) -> None:
    port = free_port()
    (tmp_path / "tls").mkdir()
    for name in ("server.pem", "server.key", "ca.pem"):  # relative paths: from the config file's folder
        (tmp_path / "tls" / name).write_bytes((pki / name).read_bytes())
    tls = ", tls: {cert: tls/server.pem, key: tls/server.key, client_ca: tls/ca.pem, client_cert: false}"
    async with running_gateway(gateway_yaml(port, sim(), metrics=tls), path=tmp_path / "gw.yaml"):
        for with_cert in (True, False):
            reply = await http_get(f"https://127.0.0.1:{port}/healthz", context=client_context(pki, with_cert))
            assert reply.status == 200


def test_a_missing_certificate_is_a_config_error(tmp_path: Path) -> None:
    config = tmp_path / "gw.yaml"
    config.write_text(gateway_yaml(free_port(), sim(), metrics=", tls: {cert: nope.pem, key: nope.key}"))
    res = subprocess.run([*CLI, "validate", str(config)], capture_output=True, text=True)
    assert res.returncode == 1
    assert "metrics.tls.cert" in res.stderr and f"no such file: {tmp_path}/nope.pem" in res.stderr


async def test_not_ready_until_the_router_it_connects_to_is_up() -> None:
    port, router_port = free_port(), free_port()
    config = (
        gateway_yaml(port, sim())
        + f"bus: {{mode: peer, listen: [tcp/127.0.0.1:{free_port()}], connect: [tcp/127.0.0.1:{router_port}]}}\n"
    )
    async with running_gateway(config):
        status, ready = await probe(port, "/readyz")
        assert status == 503 and ready["problems"] == [f"bus: none of tcp/127.0.0.1:{router_port} connected"]
        assert ready["bus"] == {"open": True, "mode": "peer", "routers": 0, "peers": 0}
        router = Bus(BusConfig(mode="router", listen=[f"tcp/127.0.0.1:{router_port}"]))  # type: ignore[arg-type]
        async with router:

            async def ready_now() -> bool:
                return (await probe(port, "/readyz"))[0] == 200

            await wait_until(ready_now, message="connected to the router")
