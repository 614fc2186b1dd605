"""``/metrics`` of a real gateway, scraped over HTTP and parsed with prometheus_client's own parsers."""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path

import pytest
from prometheus_client.metrics_core import Metric
from prometheus_client.openmetrics.parser import text_string_to_metric_families as parse_openmetrics
from prometheus_client.parser import text_string_to_metric_families

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import WebhookPlatform, consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, Dock, Pause

from .conftest import http_get

TOKEN = "metrics-test-secret"
Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def config(tmp_path: Path, port: int, platform: WebhookPlatform, per_robot: bool = False) -> str:
    return f"""
        gateway: {{id: metrics-test}}
        metrics: {{listen: "127.0.0.1:{port}", per_robot: {str(per_robot).lower()}}}
        connectors:
          - {{type: sim, name: good, fleet: demo, robots: 3, rate: 20}}
          - type: sim
            name: bad
            fleet: broken
            robots: 1
            rate: 20
            state: {{pose.x: {{path: nope}}, pose.y: {{path: pos.y_mm}}}}
        platforms:
          - id: wms
            token_env: METRICS_TEST_TOKEN
            command: ["demo/*"]
            egress:
              type: webhook
              url: {platform.url}
              backoff: {{initial: 0.05, maximum: 0.2}}
              buffer: {{path: {tmp_path}/wms.sqlite, flush_interval: 0.02}}
    """


async def scrape(port: int) -> tuple[Samples, dict[str, str]]:
    """Every sample of one scrape, by (name, labels); and each family's type."""
    reply = await http_get(f"http://127.0.0.1:{port}/metrics")
    assert reply.status == 200
    assert reply.headers["content-type"].startswith("text/plain; version=0.0.4")
    samples: Samples = {}
    types: dict[str, str] = {}
    for family in text_string_to_metric_families(reply.body.decode()):
        types[family.name] = family.type
        for s in family.samples:
            samples[(s.name, frozenset(s.labels.items()))] = s.value
    return samples, types


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples[(name, frozenset(labels.items()))]


@pytest.fixture(autouse=True)
def token(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("METRICS_TEST_TOKEN", TOKEN)


async def test_metrics_move_as_messages_flow_and_commands_are_answered(
    tmp_path: Path, platform: WebhookPlatform
) -> None:
    port = free_port()
    async with running_gateway(config(tmp_path, port, platform)) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: platform.messages, message="the platform's first batch")
        first, types = await scrape(port)
        assert value(first, "fleetmesh_gateway_info", gateway="metrics-test", version="0.1.0") == 1
        assert value(first, "fleetmesh_gateway_ready") == 1
        assert value(first, "fleetmesh_connector_info", connector="good", type="sim", protocol="sim", fleet="demo") == 1
        assert value(first, "fleetmesh_connector_robots", connector="good") == 3
        assert value(first, "fleetmesh_connector_robots_online", connector="good") == 3
        assert value(first, "fleetmesh_connector_robots_online", connector="bad") == 0
        assert types["fleetmesh_connector_messages_received"] == "counter"
        assert types["fleetmesh_connector_command_duration_seconds"] == "histogram"
        assert types["fleetmesh_egress_buffer_rows"] == "gauge"
        assert value(first, "fleetmesh_egress_info", platform="wms", type="webhook") == 1
        assert "process_resident_memory_bytes" in types and "fleetmesh_event_loop_lag_seconds" in types
        # low cardinality by default: no label names a robot
        assert not any("robot" in dict(labels) for _, labels in first)

        client = FleetClient(bus, "wms", TOKEN)
        assert (await client.send("demo", "sim-1", Pause())).status == CommandStatus.SUCCEEDED
        assert (await client.send("demo", "sim-1", Dock())).status == CommandStatus.REJECTED
        assert (await client.send("demo", "sim-2", Pause())).status == CommandStatus.SUCCEEDED
        delivered = value(first, "fleetmesh_egress_messages_delivered_total", platform="wms")
        await wait_until(lambda: len(platform.messages) > delivered + 10, message="more batches")
        second, _ = await scrape(port)

    def moved(name: str, **labels: str) -> float:
        return value(second, name, **labels) - value(first, name, **labels)

    assert moved("fleetmesh_connector_messages_received_total", connector="good") > 0
    assert moved("fleetmesh_connector_messages_published_total", connector="good") > 0
    assert moved("fleetmesh_connector_messages_rejected_total", connector="bad", category="mapping") > 0
    assert value(second, "fleetmesh_connector_messages_published_total", connector="bad") == 0
    assert value(second, "fleetmesh_connector_commands_total", connector="good", status="succeeded") == 2
    assert value(second, "fleetmesh_connector_commands_total", connector="good", status="rejected") == 1
    assert value(second, "fleetmesh_connector_command_duration_seconds_count", connector="good") == 3
    assert value(second, "fleetmesh_connector_command_duration_seconds_bucket", connector="good", le="+Inf") == 3
    assert 0 < value(second, "fleetmesh_connector_command_duration_seconds_sum", connector="good") < 30
    assert moved("fleetmesh_egress_messages_buffered_total", platform="wms") > 0
    assert moved("fleetmesh_egress_messages_delivered_total", platform="wms") > 0
    assert value(second, "fleetmesh_egress_connected", platform="wms") == 1
    assert value(second, "fleetmesh_egress_buffer_overflow_total", platform="wms", action="dropped") == 0


async def test_a_platform_away_fills_the_buffer_and_it_drains_when_back(
    tmp_path: Path, platform: WebhookPlatform
) -> None:
    port = free_port()
    platform.status = 503  # retried: messages stay buffered
    async with running_gateway(config(tmp_path, port, platform)) as gw:
        egress = gw.extensions[0]
        await wait_until(lambda: egress.buffer.rows > 20, message="messages held for the platform")
        held, _ = await scrape(port)
        assert value(held, "fleetmesh_egress_buffer_rows", platform="wms") > 20
        assert value(held, "fleetmesh_egress_buffer_bytes", platform="wms") > 20 * 100
        assert value(held, "fleetmesh_egress_connected", platform="wms") == 0
        platform.status = 204
        await wait_until(lambda: egress.connected and egress.buffer.stats.delivered > 20, message="delivery")
        drained, _ = await scrape(port)
    assert value(drained, "fleetmesh_egress_messages_delivered_total", platform="wms") > 20
    assert value(drained, "fleetmesh_egress_connected", platform="wms") == 1


async def test_per_robot_series_are_opt_in_and_openmetrics_is_negotiated(
    tmp_path: Path, platform: WebhookPlatform
) -> None:
    port = free_port()
    async with running_gateway(config(tmp_path, port, platform, per_robot=True)) as gw, consumer_bus(gw) as bus:
        await FleetClient(bus, "wms", TOKEN).send("demo", "sim-0", Pause())
        samples, _ = await scrape(port)
        reply = await http_get(
            f"http://127.0.0.1:{port}/metrics", headers={"Accept": "application/openmetrics-text; version=1.0.0"}
        )
        missing = await http_get(f"http://127.0.0.1:{port}/nope")
    assert value(samples, "fleetmesh_robot_online", connector="good", robot="demo/sim-0") == 1
    assert value(samples, "fleetmesh_robot_online", connector="bad", robot="broken/sim-0") == 0
    assert value(samples, "fleetmesh_robot_messages_received_total", connector="good", robot="demo/sim-2") > 0
    assert (
        value(
            samples,
            "fleetmesh_robot_messages_rejected_total",
            connector="bad",
            robot="broken/sim-0",
            category="mapping",
        )
        > 0
    )
    assert (
        value(samples, "fleetmesh_robot_commands_total", connector="good", robot="demo/sim-0", status="succeeded") == 1
    )
    assert reply.status == 200 and reply.headers["content-type"].startswith("application/openmetrics-text")
    names = {f.name for f in parse_openmetrics(reply.body.decode())}
    assert {"fleetmesh_connector_messages_received", "fleetmesh_robot_online"} <= names
    assert missing.status == 404


def _exported(families: Iterable[Metric]) -> set[str]:
    """Every sample name a family can have (counter _total/_created, histogram _bucket/_sum/_count, info _info)."""
    out = set()
    for f in families:
        suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count", ""), "info": ("_info",)}.get(
            f.type, ("",)
        )
        out |= {f.name + s for s in suffixes}
    return out


async def test_the_docs_and_the_dashboard_name_only_exported_metrics(
    repo: Path, tmp_path: Path, platform: WebhookPlatform
) -> None:
    port = free_port()
    async with running_gateway(config(tmp_path, port, platform, per_robot=True)):
        reply = await http_get(f"http://127.0.0.1:{port}/metrics")
    exported = _exported(text_string_to_metric_families(reply.body.decode()))
    dashboard = json.loads((repo / "docs" / "grafana" / "fleetmesh.json").read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p["targets"]]
    assert len(exprs) > 20
    in_dashboard = {m for e in exprs for m in re.findall(r"\b(?:fleetmesh|process)_[a-z_]+", e)}
    doc = (repo / "docs" / "metrics.md").read_text()
    in_docs = set(re.findall(r"`(fleetmesh_[a-z_]+)", doc))
    # the docs' shorthand "fleetmesh_egress_buffer_rows / _bytes" and the fleetmesh_service_* / robot_* families
    in_docs -= {"fleetmesh_service_", "fleetmesh_robot_"}
    assert in_dashboard and in_docs
    assert in_dashboard - exported == set()
    assert in_docs - exported == set()
