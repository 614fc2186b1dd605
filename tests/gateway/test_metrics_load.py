"""``/metrics`` of a large fleet under many scrapers at once and a scraper on a slow link, with real HTTP clients
(urllib, and a raw socket reading slowly) against a real gateway."""

from __future__ import annotations

import asyncio
import gzip
import logging
import socket
import time

import pytest
from prometheus_client.parser import text_string_to_metric_families

from fleetmesh.gateway.testing import free_port, running_gateway

from .conftest import http_get

ROBOTS = 3000
SCRAPERS = 7  # and the health probe: the 8 connections one address may hold at the metrics endpoint


@pytest.fixture
def large_fleet(caplog: pytest.LogCaptureFixture) -> str:
    """The config of a gateway with per_robot metrics on ROBOTS robots."""
    caplog.set_level(logging.ERROR)  # robots going offline at the stop: a line each
    return f"""
        gateway: {{id: metrics-load}}
        metrics: {{listen: "127.0.0.1:{free_port()}", per_robot: true}}
        connectors:
          - {{type: sim, name: big, fleet: demo, robots: {ROBOTS}, rate: 0.2}}
    """


def online_samples(body: bytes) -> int:
    families = text_string_to_metric_families(body.decode())
    return sum(len(f.samples) for f in families if f.name == "fleetmesh_robot_online")


@pytest.mark.timeout(300)
async def test_scrapers_at_once_of_a_large_fleet_each_get_their_answer_within_the_scrape_timeout(
    large_fleet: str,
) -> None:
    # per_robot on 10,000 robots is 210,000 samples: collected and rendered on the event loop, about 3 s a
    # scrape on this machine, one scrape after the other, so seven scrapers at once waited up to 20 s (past
    # Prometheus's default 10 s scrape timeout) and the gateway's robots and commands waited with them.
    # Scrapes that come together now share one collection, rendered off the loop (3000 robots here: a
    # gateway of 10,000 takes minutes to stop)
    async with running_gateway(large_fleet) as gw:
        assert gw.ops is not None
        url = gw.ops.url
        replies = await asyncio.gather(
            *[http_get(f"{url}/metrics") for _ in range(SCRAPERS)], http_get(f"{url}/healthz")
        )
        *scrapes, health = replies
        renders = gw.ops.exposition.renders
    assert [r.status for r in scrapes] == [200] * SCRAPERS
    assert health.status == 200
    assert online_samples(scrapes[-1].body) == ROBOTS
    assert renders < SCRAPERS  # scrapes that came together shared one body


def slow_get(url: str, path: str, rate: int) -> tuple[bytes, bytes]:
    """GET ``path`` with ``Accept-Encoding: gzip`` (as Prometheus asks) on a socket with a small receive buffer,
    reading about ``rate`` bytes a second: a scraper on a slow link. Returns the head and the body as read."""
    host, port = url.removeprefix("http://").rsplit(":", 1)
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        sock.connect((host, int(port)))
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\nAccept-Encoding: gzip\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := sock.recv(8192):
            data += chunk
            time.sleep(len(chunk) / rate)
    head, _, body = data.partition(b"\r\n\r\n")
    return head, body


@pytest.mark.timeout(300)
async def test_a_scraper_on_a_slow_link_gets_the_whole_body_gzipped(large_fleet: str) -> None:
    # 6 MB of text were sent whatever the scraper accepted: at 100 kB/s a minute's reading, past Prometheus's
    # 10 s scrape timeout (every scrape lost), the 6 MB held in the gateway's memory all along. Prometheus asks
    # for gzip; the body is now a tenth of that, read here in a few seconds, whole
    async with running_gateway(large_fleet) as gw:
        assert gw.ops is not None
        head, body = await asyncio.to_thread(slow_get, gw.ops.url, "/metrics", 100_000)
    assert head.startswith(b"HTTP/1.1 200")
    length = next(int(h.split(b":")[1]) for h in head.split(b"\r\n") if h.lower().startswith(b"content-length:"))
    assert len(body) == length
    assert b"content-encoding: gzip" in head.lower()
    assert online_samples(gzip.decompress(body)) == ROBOTS
