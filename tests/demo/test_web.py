"""The demo's web view, over real HTTP: the page, the view as JSON, the merged map as PNG, and errors."""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fleetmesh.gateway.watch import RobotTable
from fleetmesh.mapmerge.grid import GridMap, to_occupancy_grid
from fleetmesh.schemas import Presence, PresenceStatus, RobotState
from fleetmesh_demo.stack import Status
from fleetmesh_demo.web import PAGE, WebView

HARNESS = Path(__file__).with_name("page_harness.js")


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


async def test_a_malformed_request_gets_400_and_the_view_goes_on() -> None:
    web = WebView(RobotTable(), Status(), lambda: 0.0)
    url = await web.start(0)
    port = int(url.split(":")[2].strip("/"))
    try:
        for bad in (b"GET / HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\nContent-Length: 1\r\n\r\n",
                    b"GET / HTTP/1.1\r\nHost : x\r\n\r\n",
                    b"GET / HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: xchunked\r\n\r\n0\r\n\r\n"):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(bad)
            async with asyncio.timeout(5):
                raw = await reader.read()  # read() returns: the server closed
            writer.close()
            assert raw.startswith(b"HTTP/1.1 400 ") and b"malformed request" in raw
        assert (await _request(url + "api/view"))[0] == 200
    finally:
        await web.close()


async def test_the_page_script_renders_the_view(tmp_path: Path) -> None:
    """The page's own script, run by Node against the live server, shows the robots, telemetry and map."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    table, status = RobotTable(), Status()
    table.on_state(RobotState(robot_id="r1", fleet="f", pose={"x": 1.5, "y": 2.0, "theta": 0.0}))
    table.on_presence(Presence(robot_id="r1", fleet="f", status=PresenceStatus.OFFLINE, protocol="mqtt"))
    status.telemetry["f/r1 env"] = "temperature 21.5 degC"
    status.merged = to_occupancy_grid(GridMap(np.zeros((20, 30), np.int8), 0.05, (0.0, 0.0, 0.0)))
    status.merges, status.report = 3, {"inputs": 2, "left_out": []}
    web = WebView(table, status, lambda: 0.5)
    url = await web.start(0)
    script = tmp_path / "page.js"
    script.write_text(PAGE.split("<script>")[1].split("</script>")[0])
    try:
        proc = await asyncio.create_subprocess_exec(node, str(HARNESS), url, str(script),
                                                    stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        async with asyncio.timeout(30):
            out, err = await proc.communicate()
    finally:
        await web.close()
    assert proc.returncode == 0, err.decode()
    shown = json.loads(out)
    header, [row] = shown["rows"][0], shown["rows"][1:]
    assert [text for text, _ in header] == list(RobotTable.HEADER)
    cells = dict(zip(RobotTable.HEADER, row, strict=True))
    assert cells["ROBOT"] == ["r1", ""] and cells["PRESENCE"] == ["offline", "offline"]
    assert shown["summary"] == "1 robots, 0 online"
    assert shown["telemetry"] == "f/r1 env: temperature 21.5 degC"
    assert shown["mapinfo"].startswith("30x20 cells at 0.05 m, 2 robot maps merged, 3 merges, exploration 50%")
    assert shown["mapimg"] == "/map.png?n=3"
