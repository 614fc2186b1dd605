"""Robots' own maps over real HTTP: the MiR-like simulator explores and serves growing maps, the
``map:`` section of examples/configs/mir.yaml fetches them, and they arrive on the bus as OccupancyGrids."""

from __future__ import annotations

import asyncio
import base64
import functools
import json
import urllib.request
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.infra.bus import Message
from fleetmesh.gateway.infra.counters import Counters
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import OccupancyGrid

from .conftest import PASSWORD, SimFleet

MAPPING = ("--map-robots", "2", "--map-bands", "3", "--explore-speed", "2")


def _map_yaml(gw_yaml: Any, port: int, **changes: Any) -> str:
    doc = yaml.safe_load(gw_yaml(port))
    block = doc["connectors"][0]
    block["map"].update({"period": 0.3, "min_interval": 0.0, "retry": 0.3, **changes})
    return json.dumps(doc)


def _more_rejected(counters: Counters, category: str, before: int) -> bool:
    return counters.rejected[category] > before


def _served(sim: SimFleet, n: int) -> dict[str, Any]:
    """The map robot ``n`` serves now, read directly."""
    guid = sim.status(n)["map_id"]
    req = urllib.request.Request(f"{sim.url}/robots/{n}/api/v2.0.0/maps/{guid}")
    req.add_header("Authorization", "Basic " + base64.b64encode(f"admin:{PASSWORD}".encode()).decode())
    with urllib.request.urlopen(req, timeout=5) as resp:
        return json.loads(resp.read())


def _cells_of(doc: dict[str, Any]) -> np.ndarray:
    """The served PNG read independently (OpenCV; map_saver's grey levels), in ROS row order."""
    img = cv2.imdecode(np.frombuffer(base64.b64decode(doc["map"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None
    cells = np.full(img.shape, -1, np.int8)
    cells[img == 254] = 0
    cells[img == 0] = 100
    return np.flipud(cells)


class Maps:
    """Every map message seen on the bus, by robot."""

    def __init__(self) -> None:
        self.by_robot: dict[str, list[OccupancyGrid]] = {}

    def __call__(self, m: Message) -> None:
        grid = m.model(OccupancyGrid)
        self.by_robot.setdefault(str(grid.robot_id), []).append(grid)

    def last(self, robot: str) -> OccupancyGrid | None:
        got = self.by_robot.get(robot)
        return got[-1] if got else None


def _grid_cells(grid: OccupancyGrid) -> np.ndarray:
    return np.frombuffer(grid.cells(), np.int8).reshape(grid.height, grid.width)


@pytest.fixture
def mapping_sim(sim_factory: Any) -> SimFleet:
    fleet: SimFleet = sim_factory(robots=3, extra=MAPPING)
    return fleet


async def test_growing_maps_arrive_decoded_exactly_and_are_republished_only_when_they_change(
    mapping_sim: SimFleet, gw_yaml: Any
) -> None:
    sim = mapping_sim
    maps = Maps()
    async with running_gateway(_map_yaml(gw_yaml, sim.port)) as gw, consumer_bus(gw) as bus:
        bus.subscribe("fleetmesh/robot/mir/*/map", maps)
        await wait_until(
            lambda: len(maps.by_robot.get("mir-1", [])) >= 2 and maps.last("mir-2"),
            timeout=60,
            message=f"growing maps of mir-1 and mir-2 ({maps.by_robot.keys()})",
        )
        grown = maps.by_robot["mir-1"]
        known = [int((_grid_cells(g) != -1).sum()) for g in grown]
        assert known[-1] > known[0], known  # the map grows as the robot drives
        assert len({g.map_id for g in grown}) == 1 and grown[0].map_id == sim.status(1)["map_id"]

        # stopped robots: their maps stay as they are; what the bus has is exactly what they serve
        for n in (1, 2):
            sim.admin(n, state_id=10)
        for n, rid in ((1, "mir-1"), (2, "mir-2")):
            served = _served(sim, n)

            def same(served: dict[str, Any] = served, rid: str = rid) -> bool:
                g = maps.last(rid)
                return (
                    g is not None
                    and g.width * g.height == _cells_of(served).size
                    and bool(np.array_equal(_grid_cells(g), _cells_of(served)))
                )

            await wait_until(same, message=f"{rid}'s served map on the bus")
            grid = maps.last(rid)
            assert grid is not None and grid.fleet == "mir" and grid.map_id == served["guid"]
            assert (grid.resolution, grid.origin.x, grid.origin.y, grid.origin.theta) == (
                served["resolution"],
                served["origin_x"],
                served["origin_y"],
                0.0,
            )
        # each robot in its own frame: the same building seen turned 0 and 90 degrees
        assert maps.last("mir-1").origin != maps.last("mir-2").origin  # type: ignore[union-attr]

        watcher = gw.connectors[0].maps["mir-1"]  # type: ignore[attr-defined]
        counters = gw.stats.robots["mir/mir-1"]
        published, fetches, unchanged = len(maps.by_robot["mir-1"]), watcher.fetches, counters.unchanged
        await wait_until(lambda: watcher.fetches >= fetches + 5, message="more fetches")
        assert len(maps.by_robot["mir-1"]) == published  # fetched again, unchanged: not re-published
        assert counters.unchanged >= unchanged + 4
        assert "mir-3" not in maps.by_robot  # it serves no map: nothing fetched, nothing rejected
        assert not gw.stats.robots["mir/mir-3"].rejected


async def test_a_new_map_id_replaces_the_map(mapping_sim: SimFleet, gw_yaml: Any) -> None:
    sim = mapping_sim
    maps = Maps()
    # no period: fetched only when the status names another map
    async with running_gateway(_map_yaml(gw_yaml, sim.port, period=None)) as gw, consumer_bus(gw) as bus:
        bus.subscribe("fleetmesh/robot/mir/mir-1/map", maps)
        first = await wait_until(lambda: maps.last("mir-1"), message="mir-1's first map")
        watcher = gw.connectors[0].maps["mir-1"]  # type: ignore[attr-defined]
        await asyncio.sleep(1.5)  # the map grows, the status names the same map: not fetched again
        assert watcher.fetches == 1 and len(maps.by_robot["mir-1"]) == 1
        sim.admin(1, new_map=True)
        new_id = sim.status(1)["map_id"]
        assert new_id != first.map_id
        second = await wait_until(
            lambda: (g := maps.last("mir-1")) and g.map_id == new_id and g, timeout=60, message="mir-1's new map"
        )
        assert _grid_cells(second).size <= _grid_cells(first).size or second.origin != first.origin
        cached = await bus.get("fleetmesh/robot/mir/mir-1/map", timeout=2)  # the gateway's cache: the new one
        assert [m.model(OccupancyGrid).map_id for m in cached] == [new_id]
        assert not gw.stats.robots["mir/mir-1"].rejected


async def test_a_new_stamp_in_the_status_fetches_the_map_again(mapping_sim: SimFleet, gw_yaml: Any) -> None:
    sim = mapping_sim
    maps = Maps()
    # the simulator's uptime (whole seconds) stands in for a map's update stamp; no period
    yaml_text = _map_yaml(gw_yaml, sim.port, period=None, stamp={"path": "uptime"})
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:
        bus.subscribe("fleetmesh/robot/mir/mir-1/map", maps)
        await wait_until(lambda: maps.last("mir-1"), message="mir-1's map")
        watcher = gw.connectors[0].maps["mir-1"]  # type: ignore[attr-defined]
        stamps = {watcher.wanted}
        await wait_until(lambda: watcher.fetches >= 3, message="fetches on new stamps")
        stamps.add(watcher.wanted)
        assert len(stamps) >= 2 and len({s[0] for s in stamps if s}) == 1  # the same map id, new stamps
        assert len(maps.by_robot["mir-1"]) >= 2  # it grew in between: published again


def _png(shape: tuple[int, int], value: int = 254) -> str:
    ok, buf = cv2.imencode(".png", np.full(shape, value, np.uint8))
    assert ok
    return base64.b64encode(buf.tobytes()).decode()


BAD_MAPS: list[tuple[str, dict[str, Any]]] = [
    ("map_base64", {"map": "not base64 at all!", "resolution": 0.05}),
    ("map_image", {"map": base64.b64encode(b"GIF89a and then nothing an image needs").decode(), "resolution": 0.05}),
    ("map_image", {"map": base64.b64encode(base64.b64decode(_png((40, 40), 7))[:60]).decode(), "resolution": 0.05}),
    ("map_too_large", {"map": _png((3000, 3000)), "resolution": 0.05}),
    ("map_size", {"map": _png((20, 30)), "resolution": 0.05, "width": 31}),
    ("map_fields", {"map": _png((20, 30)), "resolution": "NaN"}),
    ("map_fields", {"map": _png((20, 30)), "resolution": -0.05}),
    ("map_fields", {"map": _png((20, 30))}),
    ("map_cells", {"map": [[0, 1], [2]], "resolution": 0.05}),
    ("map_cells", {"map": [[0, 101], [2, 3]], "resolution": 0.05}),
]


async def test_bad_maps_are_rejected_and_counted_and_the_good_map_stays(mapping_sim: SimFleet, gw_yaml: Any) -> None:
    sim = mapping_sim
    maps = Maps()
    fields = {
        "data": "map",
        "resolution": "resolution",
        "origin.x": {"path": "origin_x", "default": 0.0},
        "origin.y": {"path": "origin_y", "default": 0.0},
        "width": {"path": "width", "optional": True},
    }
    yaml_text = _map_yaml(gw_yaml, sim.port, fields=fields, max_pixels=4_000_000)
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:
        bus.subscribe("fleetmesh/robot/mir/mir-1/map", maps)
        good = await wait_until(lambda: maps.last("mir-1"), message="mir-1's map")
        sim.admin(1, state_id=10)
        counters = gw.stats.robots["mir/mir-1"]
        for category, doc in BAD_MAPS:
            before = counters.rejected[category]
            sim.admin(1, map_doc=doc)
            await wait_until(
                functools.partial(_more_rejected, counters, category, before),
                timeout=60,
                message=f"a {category} rejection of {str(doc)[:60]}",
            )
        sim.admin(1, map_doc=None, state_id=3)
        state = (await bus.get("fleetmesh/robot/mir/mir-1/state", timeout=2))[0].json()
        assert state["operational_state"] != "offline"
        assert all(g.map_id == good.map_id for g in maps.by_robot["mir-1"])
        assert all(g.width * g.height < 3000 * 3000 for g in maps.by_robot["mir-1"])
        # the robot's map grows again and comes through once the bad documents are gone
        count = len(maps.by_robot["mir-1"])
        await wait_until(lambda: len(maps.by_robot["mir-1"]) > count, message="a good map again")


@pytest.mark.parametrize(
    ("changes", "error"),
    [
        ({"id": None, "period": None}, "say when to fetch the map"),
        ({"id": None}, "uses \\$\\{map_id\\}: give 'id'"),
        ({"endpoint": "nowhere"}, "map.endpoint 'nowhere' is not one of the endpoints"),
        ({"fields": {"data": "map"}}, "need 'resolution'"),
        ({"fields": {"data": "map", "resolution": "r", "colour": "c"}}, "unknown map field 'colour'"),
        ({"image": {"free_thresh": 0.9}}, "free_thresh must not exceed occupied_thresh"),
        ({"max_pixels": 0}, "max_pixels"),
    ],
)
def test_a_map_section_that_cannot_work_is_refused_when_the_config_loads(
    gw_yaml: Any, changes: dict[str, Any], error: str
) -> None:
    from fleetmesh.gateway.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=error):
        load_config("t.yaml", registry(), text=_map_yaml(gw_yaml, 8081, **changes))
