"""The page in a real Chromium: the site map composed from registered robots' maps, every placed robot drawn at
the pixel its site pose gives, coloured by state, heading shown; unregistered robots listed with the reason."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from playwright.async_api import Browser

from fleetmesh.dashboard.access import BusAccess
from fleetmesh.dashboard.server import Dashboard
from fleetmesh.gateway import keys
from fleetmesh.gateway.testing import consumer_bus, running_gateway
from fleetmesh.schemas import Presence, PresenceStatus, Reading, Telemetry, Transform2D

from .conftest import (
    COLORS,
    close_to,
    drawn,
    expected_px,
    online,
    open_page,
    pixel,
    publish_site,
    room,
    screenshot,
    state,
)

EMPTY_GATEWAY = """
gateway: {id: gw-dash}
bus: {mode: peer, listen: ["tcp/127.0.0.1:0"]}
"""

# Robot a/a1's map (5 m x 4 m) is the site frame itself; b/b1's map (5 m x 4 m) sits rotated a quarter turn
# at (9, 3): its corners go to x in [5, 9], y in [3, 8]. The site map is therefore x 0..9, y 0..8.
EXTENT = (0.0, 0.0, 9.0, 8.0)
B_IN_SITE = Transform2D(x=9.0, y=3.0, theta=math.pi / 2)


async def test_robots_appear_at_their_site_poses(browser: Browser, tmp_path: Path) -> None:
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as pub, consumer_bus(gw) as bus:
        dash = Dashboard(bus, BusAccess(bus), listen="127.0.0.1:0")
        url = await dash.start()
        try:
            page = await open_page(browser, url)
            publish_site(pub, "a", "a1", room(5, 4), Transform2D(), (2.0, 1.0, 0.0), "idle")
            publish_site(
                pub, "b", "b1", room(5, 4, fleet="b", robot_id="b1"), B_IN_SITE, (6.0, 4.0, math.pi / 2), "moving"
            )
            publish_site(
                pub,
                "c",
                "c1",
                room(3, 3),
                None,
                None,
                "idle",
                reason="its map overlaps no other map <img src=x onerror=window.pwned=1>",
            )

            robots = await drawn(page, 2)
            view = await page.evaluate("window.fleetmesh.view")
            m = view["map"]
            # the site map: both registered maps, at the finer resolution, over the whole extent
            assert (m["width"], m["height"], m["resolution"]) == (180, 160, 0.05)
            assert (m["origin"]["x"], m["origin"]["y"]) == (0.0, 0.0)
            assert close_to((robots["a/a1"]["x"], robots["a/a1"]["y"]), expected_px(EXTENT, 2.0, 1.0))
            assert close_to((robots["b/b1"]["x"], robots["b/b1"]["y"]), expected_px(EXTENT, 6.0, 4.0))
            # what the canvas shows there: the state colour at the centre, the heading's white nose at the rim
            for key, op, theta in (("a/a1", "idle", 0.0), ("b/b1", "moving", math.pi / 2)):
                d = robots[key]
                assert await pixel(page, d["x"], d["y"]) == COLORS[op], key
                nose = (d["x"] + math.cos(theta) * d["radius"] * 0.75, d["y"] - math.sin(theta) * d["radius"] * 0.75)
                assert min(await pixel(page, *nose)) >= 235, key
            # the map under them: b1's wall (its x = 0 edge) is at site y 3..3.1; its free inside; unknown past a1
            assert await pixel(page, *expected_px(EXTENT, 7.5, 3.05)) == (0, 0, 0)
            assert await pixel(page, *expected_px(EXTENT, 7.0, 5.5)) == (254, 254, 254)
            assert await pixel(page, *expected_px(EXTENT, 2.0, 7.0)) == (205, 205, 205)
            # the unregistered robot is listed, with the registration service's reason, and not drawn
            assert "c/c1" not in robots
            listed = await page.inner_text("#unregistered")
            # bus text is shown as text, never run as HTML
            assert "c/c1: unregistered: its map overlaps no other map <img src=x onerror=window.pwned=1>" in listed
            assert await page.evaluate("window.pwned === undefined && !document.querySelector('#unregistered img')")
            assert len(await page.query_selector_all("#robots tr[data-key]")) == 3
            await screenshot(page, tmp_path, "site-map")

            # live: a1 moves, and its marker and trail follow
            publish_site(pub, "a", "a1", None, Transform2D(), (3.0, 2.0, math.pi), "paused")
            await page.wait_for_function(
                "window.fleetmesh.drawn.some(d => d.key === 'a/a1' && Math.abs(d.theta - Math.PI) < 1e-6)"
            )
            robots = await drawn(page, 2)
            assert close_to((robots["a/a1"]["x"], robots["a/a1"]["y"]), expected_px(EXTENT, 3.0, 2.0))
            assert await pixel(page, robots["a/a1"]["x"], robots["a/a1"]["y"]) == COLORS["paused"]
            trail = next(
                r["trail"] for r in (await page.evaluate("window.fleetmesh.view"))["robots"] if r["robot_id"] == "a1"
            )
            assert trail == [[2.0, 1.0], [3.0, 2.0]]
            # presence: b1 goes offline and is drawn grey, still at its last site pose
            pub.publish(
                keys.presence("b", "b1"),
                Presence(fleet="b", robot_id="b1", status=PresenceStatus.OFFLINE, reason="3 polls failed"),
            )
            await page.wait_for_function("window.fleetmesh.drawn.some(d => d.key === 'b/b1' && d.color === '#757575')")
            robots = await drawn(page, 2)
            assert await pixel(page, robots["b/b1"]["x"], robots["b/b1"]["y"]) == COLORS["offline"]
            assert await page.inner_text('tr[data-key="b/b1"] td.offline') == "offline"
            await screenshot(page, tmp_path, "site-map-moved")
            assert page.errors == []  # type: ignore[attr-defined]
        finally:
            await dash.close()


XSS = '<img src=x onerror="window.pwned=1"><script>window.pwned=2</script>'


async def test_text_from_the_bus_is_shown_as_text_and_never_runs(browser: Browser) -> None:
    # what robots, connectors and gateways put on the bus reaches the page in the robot table (task, protocol),
    # telemetry (reading names, values, units), the counters (a connector's last error) and the unplaced list
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as pub, consumer_bus(gw) as bus:

        def stats(query: Any) -> None:
            doc = {"gateway": "gw-x", "connectors": {"c": {"received": 1, "last_error": XSS}}}
            query.reply(keys.stats("gw-x"), json.dumps(doc))

        pub.queryable(keys.stats("gw-x"), stats)
        dash = Dashboard(bus, BusAccess(bus), listen="127.0.0.1:0")
        url = await dash.start()
        try:
            publish_site(pub, "a", "a1", room(5, 4), Transform2D(), (2.0, 1.0, 0.0), reason=XSS)
            placed = state("a", "a1", (2.0, 1.0, 0.0)).model_copy(update={"task_id": XSS})
            pub.publish(keys.state("a", "a1"), placed)
            pub.publish(keys.presence("a", "a1"), online("a", "a1").model_copy(update={"protocol": XSS}))
            publish_site(pub, "c", "c1", None, None, None, reason=XSS)
            readings = [Reading(name=XSS, value=XSS, unit=XSS), Reading(name="t", value=1.5, unit=XSS)]
            pub.publish(
                keys.telemetry("a", "a1", "env"), Telemetry(fleet="a", robot_id="a1", name="env", readings=readings)
            )
            page = await open_page(browser, url)
            await page.wait_for_function(
                "document.querySelector('#telemetry').textContent.includes('onerror')"
                " && document.querySelector('#counters').textContent.includes('onerror')"
                " && document.querySelector('#robots').textContent.includes('<script>')",
                timeout=15_000,
            )
            assert XSS in await page.inner_text("#unregistered")
            assert XSS[:60] in await page.inner_text("#counters")  # the last error, cut at 60
            assert XSS in await page.inner_text("#robots")
            assert await page.evaluate(
                "window.pwned === undefined && document.querySelectorAll('img').length === 0"
                " && document.querySelectorAll('script').length === 1"
            )
            assert page.errors == []  # type: ignore[attr-defined]
        finally:
            await dash.close()
