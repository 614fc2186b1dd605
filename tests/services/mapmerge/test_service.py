"""The map-merging bus service, on a real gateway on loopback."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import zlib

import numpy as np
import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import QueryError
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.mapmerge import from_occupancy_grid, to_occupancy_grid
from fleetmesh.mapmerge.service import MapMergeService
from fleetmesh.schemas import OccupancyGrid

CONFIG = """
    services:
      - {type: mapmerge, debounce: 0.3}
"""


@pytest.fixture(scope="module")
def robot_maps(synth, robots) -> list:
    _, parts = robots
    return [synth.view(part, angle).grid for part, angle in zip(parts, (0.0, 37.0, 200.0), strict=True)]


def test_service_is_registered() -> None:
    from fleetmesh.mapmerge import plugin

    assert MapMergeService in plugin.fleetmesh_services()
    assert MapMergeService.type_name == "mapmerge"


@pytest.mark.timeout(120)
async def test_continuous_merge_and_queries(robot_maps: list) -> None:
    base = keys.service("mapmerge")
    async with running_gateway(CONFIG) as gw, consumer_bus(gw) as bus:
        published: list[OccupancyGrid] = []
        reports: list[dict] = []
        bus.subscribe(f"{base}/map", lambda m: published.append(m.model(OccupancyGrid)))
        bus.subscribe(f"{base}/report", lambda m: reports.append(m.json()))
        await asyncio.sleep(0.3)  # let the subscriptions reach the gateway
        for k, grid in enumerate(robot_maps):
            bus.publish(keys.map_("f", f"r{k}"), to_occupancy_grid(grid, robot_id=f"r{k}", fleet="f"))
        await wait_until(lambda: reports and reports[-1]["inputs"] == 3, timeout=60, message="a merge of three maps")
        assert reports[-1]["left_out"] == []
        await wait_until(lambda: published, message="the global map")
        merged = from_occupancy_grid(published[-1])
        assert merged.known_cells() > max(g.known_cells() for g in robot_maps)
        assert {m["name"] for m in reports[-1]["maps"]} == {"f/r0", "f/r1", "f/r2"}

        # a query with maps inline
        payload = json.dumps({"maps": [to_occupancy_grid(g).model_dump(mode="json") for g in robot_maps[:2]]})
        (reply,) = await bus.get(f"{base}/merge", payload, timeout=60)
        doc = reply.json()
        assert doc["report"]["inputs"] == 2 and doc["report"]["left_out"] == []
        two = from_occupancy_grid(OccupancyGrid.model_validate(doc["map"]))
        assert two.known_cells() > robot_maps[0].known_cells()

        # a query naming robot maps by key expression (served from what the service has seen)
        (reply,) = await bus.get(f"{base}/merge", json.dumps({"keys": ["fleetmesh/robot/f/*/map"]}), timeout=60)
        assert reply.json()["report"]["inputs"] == 3

        # a bad request is an error reply
        with pytest.raises(QueryError, match="no maps"):
            await bus.get(f"{base}/merge", json.dumps({"maps": []}), timeout=30)
        assert np.isfinite(doc["report"]["seconds"])


def _bomb(robot: str, k: int) -> OccupancyGrid:
    # 40 MB of cells in about 40 kB of zlib, declared as a 10x10 map
    data = base64.b64encode(zlib.compress(bytes(40_000_000), 9)).decode()
    return OccupancyGrid(map_id=f"bomb{k}", robot_id=robot, fleet="f", resolution=0.05, width=10, height=10, data=data)


@pytest.mark.timeout(120)
async def test_hostile_maps_and_queries_are_refused_counted_and_logged_once(
    robot_maps: list, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, "fleetmesh.service.mapmerge")
    base = keys.service("mapmerge")
    config = """
        services:
          - {type: mapmerge, debounce: 0.3, max_maps: 2}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        reports: list[dict] = []
        bus.subscribe(f"{base}/report", lambda m: reports.append(m.json()))
        await asyncio.sleep(0.3)
        for k in range(20):  # a robot floods zlib bombs: each a new payload
            bus.publish(keys.map_("f", "bad"), _bomb("bad", k))
        for k, grid in enumerate(robot_maps[:2]):
            bus.publish(keys.map_("f", f"r{k}"), to_occupancy_grid(grid, robot_id=f"r{k}", fleet="f"))
        await wait_until(lambda: reports and reports[-1]["inputs"] == 2, timeout=60, message="a merge of the good maps")
        assert {m["name"] for m in reports[-1]["maps"]} == {"f/r0", "f/r1"}
        # each bomb was refused, or replaced by a newer one before it was decoded: none was inflated
        rejected = gw.stats.connectors["service:mapmerge"].rejected
        assert rejected["bad_map"] >= 1 and rejected["bad_map"] + rejected["map_superseded"] == 20
        ignored = [r for r in caplog.records if "ignoring the map at fleetmesh/robot/f/bad/map" in r.getMessage()]
        assert len(ignored) == 1

        async def refused(request: object) -> str:
            with pytest.raises(QueryError) as err:
                await bus.get(f"{base}/merge", json.dumps(request), timeout=30)
            return str(err.value)

        # a query may only name robot maps: not every key on the bus, not another robot's state
        for expr in ("**", "fleetmesh/**", "fleetmesh/robot/f/r0/state", "fleetmesh/robot/**/map", "a//b", 7):
            assert "is not a robot map key expression" in await refused({"keys": [expr]})
        assert "keys must be a list" in await refused({"keys": "fleetmesh/robot/f/r0/map"})
        assert "at most 2 maps" in await refused({"maps": [{}] * 3})
        assert "at most 2 maps" in await refused({"keys": ["fleetmesh/robot/f/*/map"] * 3})
        # a bomb inline is refused as a bad map, with the grid named
        assert "more than 100 cells" in await refused({"maps": [_bomb("x", 0).model_dump(mode="json")] * 2})
        refusals = [r for r in caplog.records if "refused a merge query" in r.getMessage()]
        assert len(refusals) == 1  # ten refusals, one line
        assert gw.stats.connectors["service:mapmerge"].rejected["bad_query"] == 10
        # and the service still answers a good query
        (reply,) = await bus.get(f"{base}/merge", json.dumps({"keys": ["fleetmesh/robot/f/*/map"]}), timeout=60)
        assert reply.json()["report"]["inputs"] == 2


@pytest.mark.timeout(120)
async def test_a_huge_map_is_decoded_off_the_loop_and_holds_up_no_other_map(robot_maps: list) -> None:
    # 36 M cells decode in about half a second: on the event loop, every other map (and every
    # command and reading of the gateway) waited for it
    cells = np.full((6000, 6000), -1, np.int8)
    cells[::9] = 100
    cells[1::9] = 0
    huge = OccupancyGrid.from_cells(cells.tobytes(), map_id="huge", resolution=0.05, width=6000, height=6000)
    small = to_occupancy_grid(robot_maps[0], robot_id="small", fleet="f")
    config = """
        services:
          - {type: mapmerge, debounce: 600}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        service = next(s for s in gw.services if isinstance(s, MapMergeService))
        await asyncio.sleep(0.3)
        bus.publish(keys.map_("f", "huge"), huge)
        bus.publish(keys.map_("f", "small"), small)
        await wait_until(lambda: keys.map_("f", "small") in service.maps, timeout=60, message="the small map")
        assert keys.map_("f", "huge") not in service.maps  # still decoding, in a worker thread
        await wait_until(lambda: keys.map_("f", "huge") in service.maps, timeout=60, message="the huge map")
        assert service.maps[keys.map_("f", "huge")].cells.shape == (6000, 6000)
