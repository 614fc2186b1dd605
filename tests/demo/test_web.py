"""The demo's web view, over real HTTP: the page, the view as JSON, the merged map as PNG, and errors."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np

from fleetmesh.gateway.watch import RobotTable
from fleetmesh.mapmerge.grid import GridMap, to_occupancy_grid
from fleetmesh.schemas import Presence, PresenceStatus, RobotState
from fleetmesh_demo.stack import Status
from fleetmesh_demo.web import WebView


async def _request(url: str, method: str = "GET") -> tuple[int, dict[str, str], bytes]:
    host, port = url.removeprefix("http://").split("/", 1)[0].split(":")
    path = "/" + url.removeprefix("http://").split("/", 1)[1]
    reader, writer = await asyncio.open_connection(host, int(port))
    writer.write(f"{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    raw = await reader.read()
    writer.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, body


async def test_the_web_view_serves_page_view_and_map() -> None:
    table, status = RobotTable(), Status()
    table.on_state(RobotState(robot_id="r1", fleet="f", pose={"x": 1.5, "y": 2.0, "theta": 0.0}))
    table.on_presence(Presence(robot_id="r1", fleet="f", status=PresenceStatus.ONLINE, protocol="rest"))
    status.telemetry["f/r1 env"] = "temperature 21.5 degC"
    status.event("pause -> f/r1: succeeded")
    web = WebView(table, status, lambda: 0.25)
    url = await web.start(0)
    try:
        code, headers, page = await _request(url)
        assert code == 200 and headers["content-type"].startswith("text/html") and b"/api/view" in page

        code, headers, body = await _request(url + "api/view")
        view = json.loads(body)
        assert code == 200 and headers["content-type"] == "application/json"
        [robot] = view["robots"]
        assert (robot["FLEET"], robot["ROBOT"], robot["PROTOCOL"], robot["PRESENCE"], robot["X [m]"]) == (
            "f", "r1", "rest", "online", "1.50")
        assert view["telemetry"] == {"f/r1 env": "temperature 21.5 degC"}
        assert view["commands"][0].endswith("pause -> f/r1: succeeded")
        assert view["merged"] is None and view["exploration"] == 0.25

        code, _, body = await _request(url + "map.png")
        assert code == 404 and b"no merged map yet" in body

        cells = np.full((40, 60), -1, np.int8)
        cells[10:30, 10:50] = 0
        cells[10, 10:50] = 100
        status.merged = to_occupancy_grid(GridMap(cells, 0.05, (0.0, 0.0, 0.0)))
        status.merges = 1
        code, headers, png = await _request(url + "map.png")
        assert code == 200 and headers["content-type"] == "image/png"
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None
        assert img.shape == (40, 60)
        assert img[20, 20] == 254 and img[10, 20] == 0 and img[0, 0] == 205  # free, occupied, unknown
        view = json.loads((await _request(url + "api/view"))[2])
        assert view["merged"]["width"] == 60 and view["merged"]["merges"] == 1

        assert (await _request(url + "nowhere"))[0] == 404
        assert (await _request(url, "POST"))[0] == 405
    finally:
        await web.close()
