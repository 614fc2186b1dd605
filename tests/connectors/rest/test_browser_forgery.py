"""A web page an operator opens cannot reach the gateway's HTTP endpoints through the browser: a real headless
Chromium loads a hostile page that POSTs a forged state to the push endpoint and a command to the webhook's
command endpoint (``no-cors`` ``text/plain`` requests, which a browser sends without asking), and neither is
taken; the same requests from a plain HTTP client (a robot, a platform) are."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest
import requests
import yaml

from fleetmesh.dashboard.testing import chromium
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import WebhookPlatform, consumer_bus, free_port, running_gateway, wait_until

EVIL = """<!doctype html><title>cat pictures</title><script>
const post = (url, doc) => fetch(url, {method: 'POST', mode: 'no-cors', headers: {'Content-Type': 'text/plain'},
                                        body: JSON.stringify(doc)}).catch(() => null);
Promise.all([post(PUSH, {battery: 3}), post(HOOK, COMMAND)]).then(() => { document.title = 'sent'; });
</script>"""


class Site:
    """A web site of the attacker's, on 127.0.0.1: one page (``html``)."""

    def __init__(self, html: str):
        body = html.encode()

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/cats.html"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def platform() -> Iterator[WebhookPlatform]:
    with WebhookPlatform(status=204) as p:
        yield p


def _yaml(tmp_path: Any, push: int, hook: int, platform_url: str) -> str:
    doc = {
        "gateway": {"id": "csrf-gw", "log_interval": 0.5},
        "connectors": [
            {
                "type": "rest",
                "name": "pushers",
                "fleet": "p",
                "robots": ["r1"],
                "push": {"host": "127.0.0.1", "port": push, "state": {"battery.percent": "battery"}},
            },
            {"type": "sim", "fleet": "a", "robots": 1, "rate": 5},
        ],
        "platforms": [
            {
                "id": "wms",
                "insecure": True,
                "command": ["a/*"],
                "egress": {
                    "type": "webhook",
                    "url": platform_url,
                    "listen": f"127.0.0.1:{hook}",
                    "buffer": {"path": f"{tmp_path}/wms.sqlite"},
                },
            }
        ],
    }
    return yaml.safe_dump(doc)


async def test_a_hostile_web_page_can_neither_push_a_state_nor_send_a_command(tmp_path, platform):
    push, hook = free_port(), free_port()
    command = {"id": "csrf-1", "fleet": "a", "robot_id": "sim-0", "action": {"type": "pause"}}
    page_html = (
        EVIL.replace("PUSH", json.dumps(f"http://127.0.0.1:{push}/push/r1"))
        .replace("HOOK", json.dumps(f"http://127.0.0.1:{hook}/commands"))
        .replace("COMMAND", json.dumps(command))
    )
    site = Site(page_html)
    try:
        async with running_gateway(_yaml(tmp_path, push, hook, platform.url)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            rest, egress = gw.connectors[0], gw.extensions[0]
            await wait_until(lambda: rest.push_port and egress.port, message="both endpoints listening")
            async with chromium() as browser:
                page = await browser.new_page()
                await page.goto(site.url)
                await page.wait_for_function("document.title === 'sent'", timeout=15_000)
            await wait_until(
                lambda: rest.push_server.stats()["requests"] == 1 and egress.server.stats()["requests"] == 1,
                message="both forged requests reached the endpoints",
            )
            await asyncio.sleep(0.5)  # what a taken push would have published by now
            assert "fleetmesh/robot/p/r1/state" not in await client.states(), "the page forged a robot's state"
            assert rest.push_server.stats()["browser"] == 1 and egress.server.stats()["browser"] == 1

            # the control: the same requests from an HTTP client that is no browser are taken
            got = await asyncio.to_thread(
                requests.post, f"http://127.0.0.1:{push}/push/r1", data=json.dumps({"battery": 3}), timeout=5
            )
            assert got.status_code == 204
            reply = await asyncio.to_thread(
                requests.post, f"http://127.0.0.1:{hook}/commands", data=json.dumps(command), timeout=10
            )
            assert reply.status_code == 200 and reply.json()["id"] == "csrf-1", reply.text
            assert reply.json()["status"] in ("accepted", "succeeded"), reply.text

            async def pushed() -> bool:
                s = (await client.states()).get("fleetmesh/robot/p/r1/state")
                return s is not None and s.battery is not None and s.battery.percent == 3

            await wait_until(pushed, message="the plain client's push")
    finally:
        site.close()
