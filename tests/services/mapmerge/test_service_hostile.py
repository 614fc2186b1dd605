"""The map-merging bus service against hostile and unlucky senders, on a real gateway on loopback: maps put
on wildcard keys, made-up robot ids by the hundred, a robot whose map never stops changing, a query whose
keys match more maps than a merge takes; and the bus map decoder fuzzed with hypothesis."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import zlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fleetmesh.gateway import keys
from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.infra.bus import Bus, Message, QueryError
from fleetmesh.gateway.testing import GatewayThread, consumer_bus, hostile_json, running_gateway, wait_until
from fleetmesh.gateway.yamlsource import ConfigError
from fleetmesh.mapmerge import to_occupancy_grid
from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.service import MapMergeService, _decoded
from fleetmesh.schemas import OccupancyGrid

LOGGER = "fleetmesh.service.mapmerge"


@pytest.fixture(scope="module")
def robot_maps(synth, robots) -> list:
    _, parts = robots
    return [synth.view(part, angle).grid for part, angle in zip(parts, (0.0, 37.0, 200.0), strict=True)]


def service_of(gw: Any) -> MapMergeService:
    return next(s for s in gw.services if isinstance(s, MapMergeService))


async def following(gw: Any, bus: Any) -> tuple[MapMergeService, list[dict]]:
    """The gateway's mapmerge service, and the merge reports it publishes (a list that fills as they come)."""
    reports: list[dict] = []
    bus.subscribe(f"{keys.service('mapmerge')}/report", lambda m: reports.append(m.json()))
    await asyncio.sleep(0.3)  # let the subscription reach the gateway
    return service_of(gw), reports


def tiny(k: int) -> OccupancyGrid:
    cells = np.full((8, 8), -1, np.int8)
    cells[k % 8] = 100
    return OccupancyGrid.from_cells(cells.tobytes(), map_id=f"m{k}", resolution=0.05, width=8, height=8)


def lines(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


@pytest.mark.timeout(120)
async def test_a_map_put_on_a_wildcard_or_unprintable_key_names_no_robot_and_is_refused(
    robot_maps: list, caplog: pytest.LogCaptureFixture
) -> None:
    # a Zenoh put may name a wildcard key expression: it reaches every subscriber it intersects, and
    # the service held the map as a robot "fleetmesh/robot/*/*/map" (and merged it, and named it in reports);
    # Zenoh takes a newline or an escape sequence in a key, and the service's log line carried it
    caplog.set_level(logging.WARNING, LOGGER)
    async with running_gateway("services:\n  - {type: mapmerge, debounce: 600}\n") as gw, consumer_bus(gw) as bus:
        service = service_of(gw)
        await asyncio.sleep(0.3)
        grid = to_occupancy_grid(robot_maps[0])
        hostile = (
            "fleetmesh/robot/f/x\nWARNING forged line/map",
            "fleetmesh/robot/*/*/map",
            "fleetmesh/robot/f/$*x/map",
            "fleetmesh/robot/**/map",
            "fleetmesh/robot/f/a b/map",
            "fleetmesh/robot/f/\x1b[2J/map",
        )
        for key in hostile:
            bus.publish(key, grid)
        bus.publish(keys.map_("f", "good"), grid)
        await wait_until(lambda: keys.map_("f", "good") in service.maps, message="the good map")
        rejected = gw.stats.connectors["service:mapmerge"].rejected
        await wait_until(lambda: rejected["bad_map"] == len(hostile), message=lambda: f"every refusal, {rejected}")
        assert list(service.maps) == [keys.map_("f", "good")]
        [line] = lines(caplog, "ignoring the map at")
        assert "wildcard" in line and "\n" not in line and "\x1b" not in line
        assert "fleetmesh/robot/f/x\\nWARNING forged line/map" in line  # shown escaped


@pytest.mark.timeout(120)
async def test_made_up_robot_ids_cost_one_log_line_and_no_more_than_max_maps_maps(
    robot_maps: list, caplog: pytest.LogCaptureFixture
) -> None:
    # every robot map was held and merged in continuous mode, however many robots: 500 made-up ids were
    # 500 maps in memory and a merge whose time grows with the square of their number; each bad map of a
    # made-up id was a log line of its own (the log was keyed by the id), its pydantic error over many lines
    caplog.set_level(logging.WARNING, LOGGER)
    config = "services:\n  - {type: mapmerge, debounce: 0.3, max_maps: 3}\n"
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        service, reports = await following(gw, bus)
        rejected = gw.stats.connectors["service:mapmerge"].rejected
        for k in range(30):
            bus.put(keys.map_("x", f"fake{k}"), b'{"map_id": "m", "width": "\\n", "data": 5}')
        await wait_until(lambda: rejected["bad_map"] == 30, message=lambda: f"30 bad maps, {rejected}")
        [bad] = lines(caplog, "ignoring the map at")
        assert "\n" not in bad
        for k in range(2):
            bus.publish(keys.map_("f", f"r{k}"), to_occupancy_grid(robot_maps[k]))
        await wait_until(lambda: len(service.maps) == 2, message="the two robots' maps")
        for k in range(500):
            bus.publish(keys.map_("y", f"robot{k}"), tiny(k))
        await wait_until(
            lambda: rejected["too_many_maps"] + len(service.maps) == 502, message=lambda: f"every map, {rejected}"
        )
        assert len(service.maps) == 3 and rejected["too_many_maps"] == 499
        assert len(lines(caplog, "maps are held already (max_maps)")) == 1
        await wait_until(lambda: reports and reports[-1]["inputs"] == 3, timeout=60, message="a merge of three maps")
        held = set(service.maps)
        # a robot's map deleted frees its place: the next robot's map is taken, and merged in its stead
        gone = keys.map_("f", "r0")
        assert bus.session is not None
        bus.session.delete(gone)
        await wait_until(lambda: gone not in service.maps, message="the deleted map dropped")
        late = keys.map_("f", "r2")
        bus.publish(late, to_occupancy_grid(robot_maps[2]))
        await wait_until(lambda: late in service.maps, message="the late robot's map")
        assert set(service.maps) == held - {gone} | {late}
        await wait_until(
            lambda: reports and "f/r2" in {m["name"] for m in reports[-1]["maps"]}, timeout=60, message="r2 merged"
        )
        assert "f/r0" not in {m["name"] for m in reports[-1]["maps"]}


@pytest.mark.timeout(180)
async def test_a_robot_whose_map_never_stops_changing_does_not_hold_up_the_merge(robot_maps: list) -> None:
    # the merge waited for `debounce` seconds of quiet on every map: one robot publishing a new map every
    # few milliseconds (or every second, with the default 2 s) meant no merge ever, of anyone's maps
    config = "services:\n  - {type: mapmerge, debounce: 1.0, max_wait: 2.0}\n"
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        service, reports = await following(gw, bus)
        for k in range(2):
            bus.publish(keys.map_("f", f"r{k}"), to_occupancy_grid(robot_maps[k]))
        cells = robot_maps[2].cells.copy()
        stop = asyncio.Event()

        async def flood() -> int:
            n = 0
            while not stop.is_set():
                col = n % cells.shape[1]
                cells[0, col] = 0 if cells[0, col] == 100 else 100  # a new map every time
                bus.publish(keys.map_("f", "noisy"), to_occupancy_grid(GridMap(cells.copy(), 0.05)))
                n += 1
                await asyncio.sleep(0.005)
            return n

        flooding = asyncio.create_task(flood())
        try:
            await wait_until(
                lambda: reports and {"f/r0", "f/r1"} <= {m["name"] for m in reports[-1]["maps"]},
                timeout=60,
                message="a merge of the quiet robots' maps while the noisy one floods",
            )
            assert not flooding.done()
        finally:
            stop.set()
            sent = await flooding
        assert sent > 100 and service.merges >= 1


@pytest.mark.timeout(120)
async def test_a_query_whose_keys_match_more_than_max_maps_is_refused_before_any_is_decoded() -> None:
    # every map the key expression matched was decoded (100 M cells each at most) before the count was checked
    bomb = base64.b64encode(zlib.compress(bytes(40_000_000), 9)).decode()
    config = "services:\n  - {type: mapmerge, continuous: false, max_maps: 2}\n"
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:

        def answer(query: Any) -> None:
            for k in range(5):
                grid = OccupancyGrid(map_id=f"b{k}", resolution=0.05, width=10, height=10, data=bomb)
                query.reply(keys.map_("q", f"r{k}"), grid.model_dump_json())

        bus.queryable("fleetmesh/robot/q/*/map", answer)
        await asyncio.sleep(0.3)
        with pytest.raises(QueryError, match="5 maps match the keys: at most 2 maps"):
            await bus.get(f"{keys.service('mapmerge')}/merge", json.dumps({"keys": ["fleetmesh/robot/q/*/map"]}))
        assert gw.stats.connectors["service:mapmerge"].rejected.get("bad_map", 0) == 0


def _message(payload: bytes) -> Message:
    return Message(keys.map_("f", "r"), payload, "application/json")


grid_docs = st.fixed_dictionaries(
    {
        "map_id": st.text(max_size=5),
        "resolution": st.floats(allow_nan=True, allow_infinity=True) | st.integers(-5, 10**30),
        "width": st.integers(-2, 10**12) | st.sampled_from([0, 1, 3, 50_000]),
        "height": st.integers(-2, 10**12) | st.sampled_from([0, 1, 3, 50_000]),
        "origin": st.fixed_dictionaries(
            {}, optional={"x": hostile_json(), "y": hostile_json(), "theta": hostile_json()}
        ),
        "data": st.binary(max_size=40).map(lambda b: base64.b64encode(zlib.compress(b)).decode()) | st.text(max_size=8),
    },
    optional={"encoding": hostile_json(), "schema_version": hostile_json()},
)


@settings(max_examples=300, deadline=None)
@given(doc=grid_docs | hostile_json())
@example(doc={"map_id": "m", "resolution": 0.05, "width": 50_000, "height": 50_000, "data": ""})
@example(doc={"map_id": "m", "resolution": float("nan"), "width": 1, "height": 1, "data": "eJxjAAAAAQAB"})
@example(doc={"map_id": "m", "resolution": float("inf"), "width": 1, "height": 1, "data": "eJxjAAAAAQAB"})
def test_any_map_message_decodes_to_a_valid_grid_or_a_value_error(doc: Any) -> None:
    raw = json.dumps(doc, allow_nan=True).encode()
    for payload in (raw, raw[: len(raw) // 2], b"\xff\xfe" + raw):
        try:
            grid = _decoded(_message(payload))
        except ValueError:
            continue
        assert grid.cells.dtype == np.int8 and grid.cells.shape == (doc["height"], doc["width"])
        assert int(grid.cells.min()) >= -1 and int(grid.cells.max()) <= 100
        assert np.isfinite(grid.resolution) and grid.resolution > 0 and all(np.isfinite(grid.origin))
        assert grid.name == "f/r"


@settings(max_examples=100, deadline=None)
@given(cells=st.binary(min_size=12, max_size=12))
def test_any_cell_bytes_decode_to_cells_in_range(cells: bytes) -> None:
    grid = OccupancyGrid.from_cells(cells, map_id="m", resolution=0.05, width=4, height=3)
    decoded = _decoded(_message(grid.model_dump_json().encode()))
    ros = np.frombuffer(cells, np.int8).reshape(3, 4)
    expected = np.flipud(np.clip(np.where(ros < -1, -1, ros), -1, 100))
    assert np.array_equal(decoded.cells, expected)


@pytest.fixture(scope="module")
def merge_service() -> Iterator[tuple[GatewayThread, Bus]]:
    """A gateway with a (non-continuous) mapmerge service on a loop of its own, and a bus to query it."""
    thread = GatewayThread("services:\n  - {type: mapmerge, continuous: false, max_maps: 2}\n")
    bus = consumer_bus(thread.gateway)
    thread.call(bus.open())
    try:
        yield thread, bus
    finally:
        thread.call(bus.close())
        thread.close()


requests = (
    hostile_json()
    | st.fixed_dictionaries({}, optional={k: hostile_json() for k in ("maps", "keys", "detector", "scale", "rule")})
).map(lambda doc: json.dumps(doc, allow_nan=True).encode())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=requests | st.binary(max_size=64))
@example(payload=b"[" * 100_000)  # past the JSON parser's recursion limit: it was no refusal, a "queryable failed"
@example(payload=b'{"maps": ' + b"[" * 5000 + b"]" * 5000 + b"}")
@example(payload=b'{"keys": ["fleetmesh/robot/*/*/map"], "detector": {"a": 1}}')
def test_any_merge_query_is_answered_and_a_refusal_is_counted(
    merge_service: tuple[GatewayThread, Bus], payload: bytes
) -> None:
    thread, bus = merge_service
    rejected = thread.gateway.stats.connectors["service:mapmerge"].rejected
    before = rejected["bad_query"]
    try:
        (reply,) = thread.call(bus.get(f"{keys.service('mapmerge')}/merge", payload, timeout=20))
    except QueryError as err:
        assert json.loads(str(err))["error"]
        assert rejected["bad_query"] == before + 1
    else:  # nothing hostile_json makes merges; but if it did, the reply is a merge's
        assert "report" in reply.json()


@pytest.mark.parametrize("expr", ["fleetmesh/robot/#/map", "fleetmesh/robot//map", "a/b?c", "/fleetmesh/robot/*/*/map"])
def test_a_maps_keyexpr_zenoh_refuses_is_a_config_error_at_its_place(expr: str) -> None:
    # it crashed the service at every start, in a back-off loop, the gateway up all the same
    with pytest.raises(ConfigError, match=r"<test>\.yaml:2:\d+: services\[0\]\.maps_keyexpr: .*is not a Zenoh key"):
        load_config("<test>.yaml", registry(), text=f"services:\n  - {{type: mapmerge, maps_keyexpr: '{expr}'}}\n")
