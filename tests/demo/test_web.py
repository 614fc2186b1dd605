"""The demo's web view is the dashboard: over real HTTP and a real bus, and in a real Chromium, it shows the
robots, the merged map, telemetry, the demo's script and the merging's progress; bad requests get 400."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np

from fleetmesh.dashboard.testing import chromium
from fleetmesh.gateway import keys
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.mapmerge.grid import GridMap, to_occupancy_grid
from fleetmesh.schemas import Presence, PresenceStatus, Reading, RobotState, Telemetry
from fleetmesh_demo.stack import Status
from fleetmesh_demo.web import MERGED_MAP, WebView

GATEWAY = """
gateway: {id: gw-demo-web}
bus: {mode: peer, listen: ["tcp/127.0.0.1:0"]}
"""


async def _request(url: str, method: str = "GET") -> tuple[int, dict[str, str], bytes]:
    host, port = url.removeprefix("http://").split("/", 1)[0].split(":")
    path = "/" + url.removeprefix("http://").split("/", 1)[1]
    reader, writer = await asyncio.open_connection(host, int(port))
    writer.write(f"{method} {path} HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    raw = await reader.read()
    writer.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, body


async def test_the_demo_page_is_the_dashboard_with_the_demos_panels(tmp_path: Path) -> None:
    status = Status()
    status.event("pause -> f/r1: succeeded")
    async with running_gateway(GATEWAY) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        web = WebView(bus, status, lambda: 0.25)
        url = await web.start(0)
        try:
            code, headers, page = await _request(url)
            assert code == 200 and headers["content-type"].startswith("text/html") and b"dashboard.js" in page
            pub.publish(keys.state("f", "r1"), RobotState(robot_id="r1", fleet="f", pose={"x": 1.5, "y": 2.0}))
            pub.publish(
                keys.presence("f", "r1"),
                Presence(robot_id="r1", fleet="f", status=PresenceStatus.ONLINE, protocol="rest"),
            )
            pub.publish(
                keys.telemetry("f", "r1", "env"),
                Telemetry(
                    robot_id="r1",
                    fleet="f",
                    name="env",
                    readings=[Reading(name="temperature", value=21.5, unit="degC")],
                ),
            )
            cells = np.full((40, 60), -1, np.int8)
            cells[10:30, 10:50] = 0
            cells[10, 10:50] = 100
            merged = to_occupancy_grid(GridMap(cells, 0.05, (0.0, 0.0, 0.0)))
            status.merged, status.merges, status.report = merged, 1, {"inputs": 2, "left_out": []}
            pub.publish(MERGED_MAP, merged)

            async def shown() -> dict | None:
                view = json.loads((await _request(url + "api/view"))[2])
                return view if view["map"] and view["telemetry"] and view["unregistered"] else None

            view = await wait_until(shown, message="the robot, its telemetry and the merged map")
            [robot] = view["unregistered"]  # no site registration in this demo bus: listed, not drawn
            assert (robot["row"]["FLEET"], robot["row"]["ROBOT"], robot["row"]["PROTOCOL"], robot["row"]["X [m]"]) == (
                "f",
                "r1",
                "rest",
                "1.50",
            )
            assert view["telemetry"] == ["f/r1 env: temperature 21.5 degC"]
            assert view["notes"]["Demo script"][0].endswith("pause -> f/r1: succeeded")
            assert view["notes"]["Map merging"] == [
                "60x40 cells at 0.05 m, 2 robot maps merged, 1 merges, exploration 25%"
            ]
            assert (view["map"]["width"], view["map"]["height"], view["map"]["source"]) == (60, 40, MERGED_MAP)
            assert view["commands"] is True and view["title"] == "fleetmesh demo"
            assert (await _request(url + "nowhere"))[0] == 404
            assert (await _request(url, "POST"))[0] == 405

            async with chromium() as browser:
                page_ = await browser.new_page(viewport={"width": 1500, "height": 900})
                await page_.goto(url)
                await page_.wait_for_function("window.fleetmesh && window.fleetmesh.map", timeout=15_000)
                assert "temperature 21.5 degC" in await page_.inner_text("#telemetry")
                assert "pause -> f/r1: succeeded" in await page_.inner_text("#notes")
                assert "f/r1: no registration in site 'site' yet" in await page_.inner_text("#unregistered")
                assert (await page_.inner_text("#mapinfo")).startswith(f"{MERGED_MAP}: 60x40 cells")
                path = tmp_path / "demo-page.png"
                await page_.screenshot(path=str(path), full_page=True)
                print(f"screenshot: {path}")
        finally:
            await web.close()


async def test_a_malformed_request_gets_400_and_the_view_goes_on() -> None:
    async with running_gateway(GATEWAY) as gw, consumer_bus(gw) as bus:
        web = WebView(bus, Status(), lambda: 0.0)
        url = await web.start(0)
        port = int(url.split(":")[2].strip("/"))
        try:
            for bad in (
                b"GET / HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\nContent-Length: 1\r\n\r\n",
                b"GET / HTTP/1.1\r\nHost : x\r\n\r\n",
                b"GET / HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: xchunked\r\n\r\n0\r\n\r\n",
            ):
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(bad)
                async with asyncio.timeout(5):
                    raw = await reader.read()  # read() returns: the server closed
                writer.close()
                assert raw.startswith(b"HTTP/1.1 400 ") and b"malformed request" in raw
            assert (await _request(url + "api/view"))[0] == 200
        finally:
            await web.close()
