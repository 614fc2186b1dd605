"""``/metrics`` of a large fleet under many scrapers at once, with real HTTP clients against a real gateway."""

from __future__ import annotations

import asyncio
import logging

import pytest
from prometheus_client.parser import text_string_to_metric_families

from fleetmesh.gateway.testing import free_port, running_gateway

from .conftest import http_get

ROBOTS = 3000
SCRAPERS = 7  # and the health probe: the 8 connections one address may hold at the metrics endpoint


@pytest.mark.timeout(300)
async def test_scrapers_at_once_of_a_large_fleet_each_get_their_answer_within_the_scrape_timeout(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # per_robot on 10,000 robots is 210,000 samples: collected and rendered on the event loop, about 3 s a
    # scrape on this machine, one scrape after the other, so seven scrapers at once waited up to 20 s (past
    # Prometheus's default 10 s scrape timeout) and the gateway's robots and commands waited with them.
    # Scrapes that come together now share one collection, rendered off the loop (3000 robots here: a
    # gateway of 10,000 takes minutes to stop)
    caplog.set_level(logging.ERROR)  # robots going offline at the stop: a line each
    port = free_port()
    config = f"""
        gateway: {{id: metrics-load}}
        metrics: {{listen: "127.0.0.1:{port}", per_robot: true}}
        connectors:
          - {{type: sim, name: big, fleet: demo, robots: {ROBOTS}, rate: 0.2}}
    """
    async with running_gateway(config) as gw:
        assert gw.ops is not None
        url = f"http://127.0.0.1:{port}"
        replies = await asyncio.gather(
            *[http_get(f"{url}/metrics") for _ in range(SCRAPERS)], http_get(f"{url}/healthz")
        )
        *scrapes, health = replies
        renders = gw.ops.exposition.renders
    assert [r.status for r in scrapes] == [200] * SCRAPERS
    assert health.status == 200
    online = [
        s
        for f in text_string_to_metric_families(scrapes[-1].body.decode())
        if f.name == "fleetmesh_robot_online"
        for s in f.samples
    ]
    assert len(online) == ROBOTS
    assert renders < SCRAPERS  # scrapes that came together shared one body
