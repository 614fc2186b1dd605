"""The map-merging bus service, on a real gateway on loopback."""

from __future__ import annotations

import asyncio
import json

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
