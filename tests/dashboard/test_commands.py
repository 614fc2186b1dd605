"""Commands from the page, in a real Chromium, to real sim robots of a real gateway on a real Zenoh session:
a click sends a site move_to as the dashboard's platform and the reply shows; a read-only platform's page has no
controls and the server refuses a forged command anyway."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
from playwright.async_api import Browser, Page

from fleetmesh.dashboard.egress import DashboardEgress
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.testing import consumer_bus, running_gateway
from fleetmesh.schemas import Pose, RobotState, Transform2D
from fleetmesh.schemas.models import InitPosition

from .conftest import expected_px, open_page, registration, room, screenshot

TOKEN = "dash-ops-secret-7781"
SITE_SHIFT = Transform2D(x=3.0, y=2.0, theta=0.0)
"""Where the sim robots' own frame sits in the site."""

# The gateway follows site "site": from the registrations the test publishes (as the site registration service
# would) it adds each sim robot's site_pose, and turns a site move_to into the robot's own frame.
SIM_GATEWAY = """
gateway: {id: gw-dash-sim, sites: [site]}
bus: {mode: peer, listen: ["tcp/127.0.0.1:0"]}
connectors:
  - type: sim
    fleet: sim
    robots: 2
    rate: 5
    state:
      pose.x: {path: pos.x_mm, unit: mm}
      pose.y: {path: pos.y_mm, unit: mm}
      pose.theta: {path: pos.heading_deg, unit: deg}
      operational_state: {path: status, map: {RUNNING: moving, IDLE: idle, PAUSED: paused}, default: unknown}
platforms:
  - id: ops
    token_env: DASH_OPS_TOKEN
    command: ["sim/sim-0"]
    egress: {type: dashboard, listen: "127.0.0.1:0"}
  - id: viewer
    read: ["**"]
    egress: {type: dashboard, listen: "127.0.0.1:0"}
"""


def dashboard_url(gw: Gateway, platform: str) -> str:
    [egress] = [e for e in gw.extensions if isinstance(e, DashboardEgress) and e.platform.id == platform]
    return egress.dashboard.url


async def publish_registrations(gw: Gateway) -> None:
    """The sim robots' maps and registrations, as the site registration service would publish them."""
    async with consumer_bus(gw) as pub:
        for rid in ("sim-0", "sim-1"):
            pub.publish(keys.map_("sim", rid), room(8, 7, origin=(-4.0, -3.5), fleet="sim", robot_id=rid))
            pub.publish(keys.registration("site", "sim", rid), registration("sim", rid, SITE_SHIFT))
        await asyncio.sleep(0.3)


async def post(page: Page, body: Any, content_type: str = "application/json") -> tuple[int, Any]:
    """A command POST from inside the page (same origin), bypassing its controls."""
    res = await page.evaluate(
        """async ([body, ctype]) => {
        const r = await fetch('/api/command', {method: 'POST', headers: {'content-type': ctype}, body});
        return [r.status, await r.json()];
    }""",
        [json.dumps(body), content_type],
    )
    return int(res[0]), res[1]


async def extent(page: Page) -> tuple[float, float, float, float]:
    m = (await page.evaluate("window.fleetmesh.view"))["map"]
    x0, y0 = m["origin"]["x"], m["origin"]["y"]
    return x0, y0, x0 + m["width"] * m["resolution"], y0 + m["height"] * m["resolution"]


async def test_a_click_on_the_map_sends_a_site_move_to_and_the_reply_shows(
    browser: Browser, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DASH_OPS_TOKEN", TOKEN)
    async with running_gateway(SIM_GATEWAY) as gw, consumer_bus(gw) as bus:
        await publish_registrations(gw)
        # sim-0 stands still at its own origin (site (3, 2)), so the test can see where it is
        placed = await FleetClient(bus, "ops", TOKEN).send("sim", "sim-0", InitPosition(pose=Pose()), timeout=10)
        assert placed.status.value == "succeeded", placed
        page = await open_page(browser, dashboard_url(gw, "ops"))
        await page.wait_for_function(
            """window.fleetmesh.drawn.length === 2 && window.fleetmesh.map &&
            window.fleetmesh.view.robots.some(r => r.robot_id === 'sim-0' && r.state === 'idle')""",
            timeout=15_000,
        )
        assert await page.inner_text("#who") == "site site · commands as ops"

        await page.click('tr[data-key="sim/sim-0"]')
        assert "sim/sim-0 selected: click the map" in await page.inner_text("#hint")
        box = await page.locator("#map").bounding_box()
        assert box is not None
        px, py = expected_px(await extent(page), 1.0, 1.5)
        await page.mouse.click(box["x"] + px, box["y"] + py)
        await page.wait_for_function(
            "document.querySelector('#replies li.reply b') && "
            "document.querySelector('#replies li.reply b').textContent !== 'sent'",
            timeout=30_000,
        )
        [record] = (await page.evaluate("window.fleetmesh.view"))["replies"]
        target = record["target"]
        assert (record["fleet"], record["robot_id"], record["action"], target["frame_id"]) == (
            "sim",
            "sim-0",
            "move_to",
            "site",
        )
        assert abs(target["x"] - 1.0) < 0.05 and abs(target["y"] - 1.5) < 0.05, target
        # the sim robot itself answered, once it got there (not a permission refusal, not unreachable)
        assert record["status"] == "succeeded" and record["message"].startswith("reached ("), record
        # where it went, in its own frame: the clicked site point less the site shift (site (1, 1.5) is own (-2, -0.5))
        [state] = [m.model(RobotState) for m in await bus.get(keys.state("sim", "sim-0"), timeout=5)]
        assert state.pose is not None and state.site_pose is not None
        assert abs(state.pose.x - (1.0 - SITE_SHIFT.x)) < 0.1 and abs(state.pose.y - (1.5 - SITE_SHIFT.y)) < 0.1, state
        assert abs(state.site_pose.x - 1.0) < 0.1 and abs(state.site_pose.y - 1.5) < 0.1, state
        shown = await page.inner_text("#replies")
        assert "sim/sim-0" in shown and record["status"] in shown and record["message"] in shown
        # the gateway's counters, read from its stats queryable, count the commands the robot took
        await page.wait_for_function(
            "document.getElementById('counters').textContent.includes('commands: succeeded 2')", timeout=10_000
        )
        assert "gw-dash-sim/sim: received" in await page.inner_text("#counters")
        await screenshot(page, tmp_path, "command-reply")

        # sim-1 is shown, but ops may not command it: no command offered, and a forged one is refused
        await page.click('tr[data-key="sim/sim-1"]')
        assert "platform ops may not command it" in await page.inner_text("#hint")
        await page.mouse.click(box["x"] + px, box["y"] + py)
        await asyncio.sleep(0.3)
        assert len((await page.evaluate("window.fleetmesh.view"))["replies"]) == 1
        status, body = await post(page, {"fleet": "sim", "robot_id": "sim-1", "x": 1.0, "y": 1.0, "theta": 0.0})
        assert status == 403 and "may not command sim/sim-1" in body["error"]
        # a cross-site form can only post text/plain: refused
        status, _ = await post(page, {"fleet": "sim", "robot_id": "sim-0", "x": 1.0, "y": 1.0}, "text/plain")
        assert status == 403
        assert page.errors == []  # type: ignore[attr-defined]


async def test_a_read_only_platform_sees_no_controls_and_a_forged_command_is_refused(
    browser: Browser, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DASH_OPS_TOKEN", TOKEN)
    async with running_gateway(SIM_GATEWAY) as gw:
        await publish_registrations(gw)
        url = dashboard_url(gw, "viewer")
        page = await open_page(browser, url)
        await page.wait_for_function("window.fleetmesh.drawn.length === 2", timeout=15_000)
        assert await page.inner_text("#who") == "site site · read-only (platform viewer)"
        assert await page.locator("#commandbar").is_hidden()
        assert await page.query_selector("#hint") is None and await page.query_selector("#deselect") is None
        # selecting a robot and clicking the map sends nothing
        await page.click('tr[data-key="sim/sim-0"]')
        box = await page.locator("#map").bounding_box()
        assert box is not None
        await page.mouse.click(box["x"] + 100, box["y"] + 100)
        await asyncio.sleep(0.3)
        assert await page.evaluate("window.fleetmesh.lastPost === undefined")
        assert (await page.evaluate("window.fleetmesh.view"))["replies"] == []
        await screenshot(page, tmp_path, "read-only")
        # forged, from the page and from outside it: 403, and nothing reaches the robot
        status, body = await post(page, {"fleet": "sim", "robot_id": "sim-0", "x": 1.0, "y": 1.0, "theta": 0.0})
        assert status == 403 and "read-only" in body["error"]
        host, port = url.removeprefix("http://").strip("/").split(":")
        raw = await _http(
            host,
            int(port),
            b"POST /api/command HTTP/1.1\r\nHost: %s:%s\r\n"
            b"Content-Type: application/json\r\nContent-Length: 47\r\nConnection: close\r\n\r\n"
            b'{"fleet":"sim","robot_id":"sim-0","x":1,"y":1} ' % (host.encode(), port.encode()),
        )
        assert raw.startswith(b"HTTP/1.1 403 ")
        stats = gw.stats_dict()
        assert stats["connectors"]["sim"]["commands"] == {}, stats["connectors"]["sim"]
        assert stats["egress"]["viewer"]["refused"] == 2


async def _http(host: str, port: int, request: bytes) -> bytes:
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(request)
    await writer.drain()
    async with asyncio.timeout(10):
        raw = await reader.read()
    writer.close()
    return raw
