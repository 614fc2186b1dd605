"""The dashboard's server over real HTTP and a real bus, without a browser: what it serves, what it refuses, and
hostile input (bodies, bus messages) refused clearly without harm."""

from __future__ import annotations

import asyncio
import json
import math
import re
import socket
import ssl
import sys
import tracemalloc
import urllib.error
import urllib.request
from datetime import UTC, datetime
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
import requests
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetmesh.dashboard.access import BusAccess
from fleetmesh.dashboard.server import Dashboard
from fleetmesh.dashboard.sitemap import compose
from fleetmesh.dashboard.view import TRAIL_POINTS, FleetView
from fleetmesh.gateway import keys
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.engine.runtime import StartError
from fleetmesh.gateway.infra.bus import Message
from fleetmesh.gateway.sdk import ServerTls
from fleetmesh.gateway.testing import client_context, consumer_bus, hostile_json, make_pki, running_gateway
from fleetmesh.schemas import Pose, RobotState, Transform2D

from .conftest import registration, room, state, wait_until
from .test_page import EMPTY_GATEWAY

FUZZ = settings(deadline=None, database=None, suppress_health_check=list(HealthCheck), max_examples=300)


def test_every_static_file_is_ours_no_cdn() -> None:
    folder = files("fleetmesh.dashboard") / "static"
    names = sorted(f.name for f in folder.iterdir())
    assert names == ["dashboard.css", "dashboard.js", "index.html"]
    for f in folder.iterdir():
        text = f.read_text()
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), f"{f.name} loads from elsewhere"
    html = (folder / "index.html").read_text()
    assert re.findall(r'(?:src|href)="([^"]+)"', html) == ["/static/dashboard.css", "/static/dashboard.js"]


def test_compose_places_a_rotated_map_exactly() -> None:
    # a 1 m x 0.5 m map turned a quarter turn at (2, 0): it covers x 1.5..2, y 0..1, its wall (x = 0 edge) at y 0..0.1
    grid = room(1.0, 0.5, res=0.05)
    site = compose([(grid, Transform2D(x=2.0, y=0.0, theta=math.pi / 2))])
    assert site is not None
    assert (site.width, site.height, site.resolution) == (10, 20, 0.05)
    assert site.origin_x == pytest.approx(1.5) and site.origin_y == pytest.approx(0.0)
    assert (site.cells[:2] == 100).all() and (site.cells[2:] == 0).all()
    assert compose([]) is None


@pytest.mark.parametrize("far", [1e5, 1e6, 5e6])
def test_compose_places_a_map_far_from_the_site_origin_exactly(far: float) -> None:
    # the cell centres were float32 site coordinates: at 1e6 m (0.06 m steps) a 0.05 m map's wall moved
    # one cell on every twentieth row, at 5e6 m (0.5 m steps) a quarter of it was gone
    site = compose([(room(2.0, 1.0, res=0.05), Transform2D(x=far, y=-far, theta=math.pi / 2))])
    assert site is not None and (site.width, site.height) == (20, 40)
    assert site.origin_x == pytest.approx(far - 1.0) and site.origin_y == pytest.approx(-far)
    assert (site.cells[:2] == 100).all() and (site.cells[2:] == 0).all()


def test_compose_holds_one_maps_cells_at_a_time() -> None:
    # every layer's cells were decoded before any was drawn: ten robots with maps at the schema's bound
    # (100,000,000 cells each) took a gigabyte at once in the gateway serving the page (zlib may hold two
    # copies of one while it inflates)
    grid = room(200.0, 200.0, res=0.05)  # 4000 x 4000 cells, 16 MB decoded
    size = grid.width * grid.height
    tracemalloc.start()
    try:
        site = compose([(grid, Transform2D(x=10.0 * i)) for i in range(6)], max_cells=10_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert site is not None and (site.cells == 100).any()
    assert peak < 3 * size, f"{peak / 1e6:.0f} MB at the peak for maps of {size / 1e6:.0f} MB"


def test_compose_keeps_walls_over_free_space_and_bounds_its_size() -> None:
    free = room(2.0, 2.0)
    walls = room(2.0, 2.0)
    site = compose([(free, Transform2D(x=0.05)), (walls, Transform2D())])
    assert site is not None
    assert (site.cells[:, :2] == 100).all()  # walls' edge kept where the other map is free or unknown
    big = compose([(room(100.0, 100.0, res=0.05), Transform2D())], max_cells=10_000)
    assert big is not None and big.width * big.height <= 10_000 and big.resolution > 0.05


@FUZZ
@given(
    payload=st.one_of(
        st.binary(max_size=300),
        hostile_json().map(lambda d: json.dumps(d).encode()),
        st.builds(
            lambda x, y, t: _state_json(state("f", "r", (0.0, 0.0, 0.0)), x, y, t),
            st.floats(),
            st.floats(),
            st.floats(),
        ),
    )
)
def test_hostile_bus_messages_are_counted_and_never_placed(payload: bytes) -> None:
    view = FleetView("site")
    for key, handler in (
        (keys.state("f", "r"), view.on_state),
        (keys.registration("site", "f", "r"), view.on_registration),
        (keys.map_("f", "r"), view.on_robot_map),
        (keys.presence("f", "r"), view.on_presence),
        (keys.telemetry("f", "r", "env"), view.on_telemetry),
    ):
        handler(Message(key, payload, "application/json"))
    placed, _ = view.robots(lambda f, r: True)
    for r in placed:
        p = r["site_pose"]
        assert all(math.isfinite(p[k]) for k in ("x", "y", "theta"))
    view.compose()()
    json.dumps(view.snapshot(lambda f, r: True), allow_nan=False)


def _state_json(template: RobotState, x: float, y: float, theta: float) -> bytes:
    """A state document whose site pose may hold what no model allows (NaN, Infinity): written as a peer could."""
    doc = template.model_dump(mode="json", exclude_none=True)
    doc["site_pose"].update(x=x, y=y, theta=theta)
    return json.dumps(doc).encode()


def test_a_snapshot_costs_per_robot_not_per_trail_point() -> None:
    # every poll (twice a second per open page, on the gateway's event loop) rounded every trail point again:
    # 500 robots with full trails took 200 ms a poll, 300,000 calls of round()
    view = FleetView("site")
    robots = 20
    for k in range(TRAIL_POINTS + 10):
        for i in range(robots):
            moved = state("f", f"r{i}", (k * 0.1, float(i), 0.0))
            view.on_state(Message(keys.state("f", f"r{i}"), moved.model_dump_json().encode(), ""))
    calls = 0

    def count(frame: object, event: str, arg: object) -> None:
        nonlocal calls
        calls += event in ("call", "c_call")

    sys.setprofile(count)
    try:
        placed, _ = view.robots(lambda f, r: True)
    finally:
        sys.setprofile(None)
    assert len(placed) == robots and all(len(r["trail"]) == TRAIL_POINTS for r in placed)
    assert placed[0]["trail"][-1] == [pytest.approx((TRAIL_POINTS + 9) * 0.1), 0.0]
    assert calls < 60 * robots, f"{calls} calls for {robots} robots"


def test_an_undecodable_bus_message_is_logged_on_one_line(caplog: pytest.LogCaptureFixture) -> None:
    view = FleetView("site", log_interval=0.0)
    for handler, key in ((view.on_state, keys.state("f", "r")), (view.on_robot_map, keys.map_("f", "r"))):
        handler(Message(key, b'{"fleet": 5, "robot_id": []}', "application/json"))
    lines = [r.getMessage() for r in caplog.records if "ignoring an undecodable" in r.getMessage()]
    assert len(lines) == 2 and all("\n" not in line for line in lines), lines
    assert view.rejected == {"state": 1, "map": 1}


def test_a_message_at_another_robots_key_is_refused() -> None:
    view = FleetView("site")
    view.on_state(Message(keys.state("f", "other"), state("f", "r", (1.0, 1.0, 0.0)).model_dump_json().encode(), ""))
    view.on_registration(
        Message(
            keys.registration("site", "f", "other"),
            registration("f", "r", Transform2D()).model_dump_json().encode(),
            "",
        )
    )
    assert view.table.states == {} and view.registrations == {} and view.rejected == {"state": 1}


def test_a_registration_from_the_future_cannot_pin_the_dashboards_transform() -> None:
    # the gateway's own checks (registration_fault): the newest wins, so one sample dated 2999 held its
    # transform on the dashboard's site map against every later, real registration
    view = FleetView("site")
    key = keys.registration("site", "f", "r")
    rogue = registration("f", "r", Transform2D(x=50.0)).model_copy(
        update={"timestamp": datetime(2999, 1, 1, tzinfo=UTC)}
    )
    view.on_registration(Message(key, rogue.model_dump_json().encode(), ""))
    assert view.registrations == {} and view.rejected == {"registration": 1}
    real = registration("f", "r", Transform2D(x=1.0))
    view.on_registration(Message(key, real.model_dump_json().encode(), ""))
    held = view.registrations[("f", "r")].transform
    assert held is not None and held.x == 1.0


async def test_one_bad_robot_map_or_registration_leaves_the_others_site_map_whole() -> None:
    # one registered map whose cells did not decode blanked the site map of every robot; one placed near the
    # largest double (or with a resolution near the smallest) stopped composing for good, an OverflowError
    # every 0.25 s; one placed 1e300 m away coarsened every other map into a handful of cells
    good = room(2.0, 1.0)
    bad = {
        "cells": (room(1.0, 1.0).model_copy(update={"width": 10, "height": 10}), Transform2D()),
        "overflow": (good, Transform2D(x=1.7e308)),
        "far": (good, Transform2D(x=1e300)),
        "tiny": (room(1.0, 1.0).model_copy(update={"resolution": 1e-308}), Transform2D()),
    }
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        dash = Dashboard(bus, BusAccess(bus, None, None), listen="127.0.0.1:0")
        url = await dash.start()
        try:
            for robot_id, (grid, t) in {"good": (good, Transform2D()), **bad}.items():
                pub.publish(keys.map_("f", robot_id), grid)
                pub.publish(keys.registration("site", "f", robot_id), registration("f", robot_id, t))
            await wait_until(lambda: len(dash.view.layers()) == 5, message="every layer")

            async def site_map() -> dict[str, Any] | None:
                m = (await asyncio.to_thread(requests.get, url + "api/map", timeout=10)).json()
                return m if m["cells"] is not None and m["version"] == dash.view.map_version else None

            m = await wait_until(site_map, message="the site map")
            assert (m["width"], m["height"], m["resolution"]) == (40, 20, 0.05)
            assert dash.stats()["rejected_messages"]["map_layer"] >= len(bad)
        finally:
            await dash.close()


async def test_a_republished_registration_or_map_does_not_recompose_the_site_map() -> None:
    # the site service republishes every registration (every 10 s by default) with a new timestamp, a connector
    # its map: each sample made a new map version, so the dashboard composed the site map again and every
    # open page fetched all of it again (a megabyte of cells), however little changed
    yaml_text = """
    gateway: {id: gw-dash-republish}
    bus: {mode: peer, listen: ["tcp/127.0.0.1:0"]}
    services:
      - {type: site, site: site, republish: 0.1, pins: {f/r1: {x: 1.0, y: 2.0}}}
    """
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        dash = Dashboard(bus, BusAccess(bus, None, None), listen="127.0.0.1:0")
        await dash.start()
        try:
            grid = room(2.0, 1.0)
            pub.publish(keys.map_("f", "r1"), grid)
            await wait_until(lambda: len(dash.view.layers()) == 1 and not dash.view.stale(), message="composed")
            version, seen = dash.view.map_version, dash.view.registrations[("f", "r1")].timestamp
            pub.publish(keys.map_("f", "r1"), grid.model_copy(update={"timestamp": datetime.now(UTC)}))
            await wait_until(lambda: dash.view.registrations[("f", "r1")].timestamp > seen, message="a republish")
            await wait_until(lambda: dash.view.robot_maps[("f", "r1")].timestamp > grid.timestamp, message="the map")
            assert dash.view.map_version == version
            moved = registration("f", "r1", Transform2D(x=3.0))
            pub.publish(keys.registration("site", "f", "r1"), moved)  # a real change still counts
            await wait_until(lambda: dash.view.map_version > version, message="a new version")
        finally:
            await dash.close()


async def test_a_gateway_answering_bad_stats_does_not_break_the_page() -> None:
    # one gateway (a buggy or hostile peer) whose stats had a list for its connectors, or texts for counts,
    # made every /api/view a 500 (render_stats raised), so the page showed nothing while it answered
    hostile: list[Any] = [
        {"gateway": "evil", "connectors": []},
        {"gateway": "evil", "connectors": {"c": {"rejected": {"x": "y"}, "commands": [1]}}},
        {"gateway": "evil", "connectors": {"c": 5, "d": {"received": {"a": 1}, "last_error": 7}}},
    ]
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        answer = [hostile[0]]

        def stats(query: Any) -> None:
            query.reply(keys.stats("evil"), json.dumps(answer[0]))

        pub.queryable(keys.stats("evil"), stats)
        dash = Dashboard(bus, BusAccess(bus, None, None), listen="127.0.0.1:0")
        url = await dash.start()
        try:
            for doc in hostile:
                answer[0] = doc
                seen = dash.view.rejected.get("stats", 0)

                def polled_twice(n: int = seen) -> bool:
                    return dash.view.rejected.get("stats", 0) > n + 1

                await wait_until(polled_twice, message="two polls")
                r = await asyncio.to_thread(requests.get, url + "api/view", timeout=10)
                assert r.status_code == 200, (doc, r.text)
                counters = r.json()["counters"]
                assert not any("evil" in line for line in counters), counters
            assert dash.stats()["rejected_messages"]["stats"] >= len(hostile)
        finally:
            await dash.close()


async def test_the_server_refuses_what_it_must() -> None:
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        dash = Dashboard(bus, BusAccess(bus, "ops", "t"), listen="127.0.0.1:0")
        url = await dash.start()
        try:
            pub.publish(keys.state("f", "placed"), state("f", "placed", (1.0, 2.0, 0.0)))
            pub.publish(keys.state("f", "lost"), RobotState(fleet="f", robot_id="lost", pose=Pose()))
            await wait_until(lambda: len(dash.view.table.states) == 2)
            await asyncio.to_thread(_refusals, url, dash.port)
        finally:
            await dash.close()


def _refusals(url: str, port: int) -> None:
    s = requests.Session()
    page = s.get(url, timeout=10)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert s.get(url + "static/dashboard.js", timeout=10).headers["content-type"].startswith("text/javascript")
    view = s.get(url + "api/view", timeout=10).json()
    assert [r["robot_id"] for r in view["robots"]] == ["placed"]
    assert [(r["robot_id"], r["reason"]) for r in view["unregistered"]] == [
        ("lost", "no registration in site 'site' yet")
    ]
    assert s.get(url + "api/map", timeout=10).json() == {"version": 0, "cells": None}
    assert s.get(url + "nowhere", timeout=10).status_code == 404
    assert s.put(url + "api/view", timeout=10).status_code == 405
    assert s.get(url + "api/command", timeout=10).status_code == 405
    # another name for this address (DNS rebinding): refused
    assert s.get(url, headers={"Host": f"evil.example:{port}"}, timeout=10).status_code == 421
    cmd = url + "api/command"

    def post(body: bytes, **headers: str) -> requests.Response:
        return s.post(cmd, data=body, headers={"Content-Type": "application/json", **headers}, timeout=10)

    ok = {"fleet": "f", "robot_id": "placed", "x": 1.0, "y": 1.0}
    assert post(json.dumps(ok).encode()).status_code == 202
    assert post(json.dumps(ok).encode(), Origin="http://evil.example").status_code == 403
    assert post(json.dumps({**ok, "robot_id": "lost"}).encode()).status_code == 409
    for bad in (
        b"{",
        b"[]",
        b'{"fleet": "f"}',
        b'{"fleet": "f", "robot_id": "placed", "x": NaN}',
        json.dumps({**ok, "x": 1e300}).encode(),
        json.dumps({**ok, "robot_id": "*"}).encode(),
        b"\xff\xfe",
        json.dumps({**ok, "y": "north"}).encode(),
        # a boolean or a numeric text was taken for a number (float(true) is 1.0), a number for a robot id
        json.dumps({**ok, "x": True}).encode(),
        json.dumps({**ok, "theta": "1.5"}).encode(),
        json.dumps({**ok, "fleet": 7}).encode(),
    ):
        r = post(bad)
        assert r.status_code == 400 and "error" in r.json(), (bad, r.status_code, r.text)
    assert post(b"x" * 5000).status_code == 413

    @FUZZ
    @given(
        st.dictionaries(
            st.sampled_from(["fleet", "robot_id", "x", "y", "theta", "other"]),
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=30),
            max_size=6,
        )
    )
    def fuzz(body: dict[str, object]) -> None:
        r = post(json.dumps(body).encode())
        assert r.status_code in (202, 400, 403, 409, 429), (body, r.status_code, r.text)
        assert ("id" if r.status_code == 202 else "error") in r.json()

    fuzz()


def test_a_bad_listen_address_fails_the_config_with_its_place() -> None:
    text = "platforms:\n  - id: viewer\n    egress: {type: dashboard, listen: nowhere}\n"
    with pytest.raises(ConfigError) as err:
        load_config("dash.yaml", registry(), text=text)
    assert "dash.yaml:3" in str(err.value) and "listen must be host:port" in str(err.value)


async def test_a_busy_port_stops_the_gateway_start_naming_the_platform() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(StartError, match=r"platform viewer: egress dashboard: .*in use"):
            async with running_gateway(
                EMPTY_GATEWAY
                + f"""
platforms:
  - id: viewer
    egress: {{type: dashboard, listen: "127.0.0.1:{port}"}}
"""
            ):
                pass


async def test_a_platform_dashboard_over_tls_with_client_certificates(tmp_path: Path) -> None:
    """``tls:`` serves the page over HTTPS like the gateway's other endpoints; with ``client_ca`` a client
    without a certificate signed by it gets no page."""
    pki = make_pki(tmp_path)
    config = (
        EMPTY_GATEWAY
        + f"""
platforms:
  - id: viewer
    read: ["**"]
    egress:
      type: dashboard
      listen: "127.0.0.1:0"
      tls: {{cert: {pki}/server.pem, key: {pki}/server.key, client_ca: {pki}/ca.pem}}
"""
    )
    async with running_gateway(config) as gw:
        [egress] = gw.extensions
        url = egress.dashboard.url  # type: ignore[attr-defined]
        assert url.startswith("https://127.0.0.1:")

        def fetch(with_cert: bool) -> bytes:
            with urllib.request.urlopen(url + "api/view", context=client_context(pki, with_cert), timeout=10) as r:
                return bytes(r.read())

        view = json.loads(await asyncio.to_thread(fetch, True))
        assert view["site"] == "site"
        with pytest.raises((urllib.error.URLError, ssl.SSLError, ConnectionError)):
            await asyncio.to_thread(fetch, False)


async def test_a_dashboard_over_tls_takes_commands_from_its_own_https_page(tmp_path: Path) -> None:
    """The page's own Origin was compared with ``http://<host>``: over TLS its ``https://`` origin made every
    command from the dashboard's own page a 403. The plain-http origin is another site's, and is refused."""
    pki = make_pki(tmp_path)
    tls = ServerTls(cert=pki / "server.pem", key=pki / "server.key", client_ca=pki / "ca.pem").context()
    async with running_gateway(EMPTY_GATEWAY) as gw, consumer_bus(gw) as bus, consumer_bus(gw) as pub:
        dash = Dashboard(bus, BusAccess(bus, "ops", "t"), listen="127.0.0.1:0", tls=tls)
        url = await dash.start()
        try:
            pub.publish(keys.state("f", "placed"), state("f", "placed", (1.0, 2.0, 0.0)))
            await wait_until(lambda: dash.view.table.states)
            own = url.rstrip("/")

            def post(origin: str) -> int:
                body = json.dumps({"fleet": "f", "robot_id": "placed", "x": 1.0, "y": 1.0}).encode()
                req = urllib.request.Request(
                    url + "api/command",
                    data=body,
                    method="POST",
                    headers={"Content-Type": "application/json", "Origin": origin},
                )
                try:
                    with urllib.request.urlopen(req, context=client_context(pki), timeout=10) as r:
                        return int(r.status)
                except urllib.error.HTTPError as err:
                    return int(err.code)

            assert await asyncio.to_thread(post, own) == 202
            assert await asyncio.to_thread(post, own.replace("https://", "http://")) == 403
            assert dash.counts["sent"] == 1 and dash.counts["refused"] == 1
        finally:
            await dash.close()
