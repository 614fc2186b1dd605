"""Robots' own maps over a real MQTT broker: the VDA 5050 example AGV's growing map through the ``map:``
section of examples/configs/vda5050.yaml, and maps as cell arrays, changed, repeated and hostile."""

from __future__ import annotations

import base64
import functools
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from fleetmesh.gateway.infra.counters import Counters
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import OccupancyGrid

from .conftest import Publisher

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "configs" / "vda5050.yaml"

pytestmark = pytest.mark.brokers("mosquitto")


def _grids(recorder: Any, robot: str) -> list[OccupancyGrid]:
    return [m.model(OccupancyGrid) for m in recorder.messages if m.key.endswith(f"/{robot}/map")]


def _more_rejected(counters: Counters, category: str, before: int) -> bool:
    return counters.rejected[category] > before


def _more_unchanged(counters: Counters, before: int) -> bool:
    return counters.unchanged > before


def _cells(grid: OccupancyGrid) -> np.ndarray:
    return np.frombuffer(grid.cells(), np.int8).reshape(grid.height, grid.width)


def _png_cells(text: str) -> np.ndarray:
    """A served PNG read independently (OpenCV; map_saver's grey levels), in ROS row order."""
    img = cv2.imdecode(np.frombuffer(base64.b64decode(text), np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None
    cells = np.full(img.shape, -1, np.int8)
    cells[img == 254] = 0
    cells[img == 0] = 100
    return np.flipud(cells)


async def test_the_example_agv_publishes_its_growing_map_in_its_own_frame(broker: Any, spawn: Any, record: Any) -> None:
    doc = yaml.safe_load(EXAMPLE.read_text())
    doc.pop("bus")
    doc["connectors"][0].update(broker=broker.url)
    wire = Publisher(broker)
    wire.subscribe("uagv/v2/acme/+/map")
    try:
        async with running_gateway(yaml.safe_dump(doc)) as gw, consumer_bus(gw) as bus:
            maps = record(bus, "fleetmesh/robot/agv/*/map")
            spawn(
                "vda5050_agv.py",
                "--broker",
                broker.url,
                "--count",
                "2",
                "--map-robots",
                "1",
                "--map-bands",
                "3",
                "--explore-speed",
                "2",
                "--map-period",
                "0.5",
            )
            await wait_until(lambda: len(_grids(maps, "agv-1")) >= 3, message="agv-1's growing map")
            grids = _grids(maps, "agv-1")
            known = [int((_cells(g) != -1).sum()) for g in grids]
            assert known[-1] > known[0], known
            state = (await bus.get("fleetmesh/robot/agv/agv-1/state", timeout=2))[0].json()
            assert {g.map_id for g in grids} == {state["pose"]["frame_id"]}  # the map the AGV says it is on
            # each grid on the bus is exactly one the AGV sent
            sent = [json.loads(m.payload) for m in wire.messages("uagv/v2/acme/agv-1/map")]
            for grid in grids[-2:]:
                assert any(
                    _png_cells(s["map"]).shape == _cells(grid).shape
                    and np.array_equal(_png_cells(s["map"]), _cells(grid))
                    and (s["origin"]["x"], s["origin"]["y"]) == (grid.origin.x, grid.origin.y)
                    for s in sent
                ), "a grid the AGV never sent"
            assert not _grids(maps, "agv-2")  # it does not explore: no map
            assert not gw.stats.robots["agv/agv-1"].rejected
    finally:
        wire.close()


CONFIG = """
gateway: {{id: maps-test, log_interval: 0.5}}
connectors:
  - type: mqtt
    name: maps
    fleet: lab
    broker: {url}
    map:
      topic: lab/+/map
      robot_id: {{topic_level: 1}}
      max_payload: 200000
      max_pixels: 1000000
      fields:
        map_id: id
        stamp: {{path: version, optional: true}}
        data: cells
        resolution: resolution
        origin.x: {{path: origin.x, default: 0.0}}
        origin.y: {{path: origin.y, default: 0.0}}
        origin.theta: {{path: origin.theta, default: 0.0}}
        width: {{path: width, optional: true}}
        height: {{path: height, optional: true}}
"""


def _doc(cells: np.ndarray, map_id: str = "m1", version: Any = 1, **extra: Any) -> dict[str, Any]:
    return {
        "id": map_id,
        "version": version,
        "resolution": 0.1,
        "origin": {"x": -1.5, "y": 2.0, "theta": 0.3},
        "width": int(cells.shape[1]),
        "height": int(cells.shape[0]),
        "cells": cells.ravel().tolist(),
        **extra,
    }


def _png_b64(shape: tuple[int, int]) -> str:
    ok, buf = cv2.imencode(".png", np.full(shape, 254, np.uint8))
    assert ok
    return base64.b64encode(buf.tobytes()).decode()


async def test_cell_maps_change_repeat_and_hostile_input(broker: Any, publisher: Any, record: Any) -> None:
    rng = np.random.default_rng(3)
    first = rng.choice(np.array([-1, 0, 100], np.int8), size=(30, 40))
    grown = first.copy()
    grown[grown == -1] = 0
    other = rng.choice(np.array([-1, 0, 100], np.int8), size=(12, 9))
    async with running_gateway(CONFIG.format(url=broker.url)) as gw, consumer_bus(gw) as bus:
        maps = record(bus, "fleetmesh/robot/lab/*/map")

        def count() -> int:
            return len(_grids(maps, "r1"))

        publisher.publish("lab/r1/map", _doc(first), retain=True)  # whenever the gateway subscribes
        grid = await wait_until(lambda: (g := _grids(maps, "r1")) and g[-1], message="r1's map")
        assert np.array_equal(_cells(grid), first) and grid.map_id == "m1" and grid.fleet == "lab"
        assert (grid.resolution, grid.origin.x, grid.origin.y, grid.origin.theta) == (0.1, -1.5, 2.0, 0.3)
        counters = gw.stats.robots["lab/r1"]

        # the same version again: not decoded, not published; the same cells as a new version: not published
        for version in (1, 2):
            before = counters.unchanged
            publisher.publish("lab/r1/map", _doc(first, version=version))
            await wait_until(
                functools.partial(_more_unchanged, counters, before), timeout=60, message="an unchanged map"
            )
        assert count() == 1
        publisher.publish("lab/r1/map", _doc(grown, version=3))  # grown: published
        await wait_until(lambda: count() == 2, message="the grown map")
        assert np.array_equal(_cells(_grids(maps, "r1")[-1]), grown)

        # a list of rows, a new map id: it replaces the old map
        publisher.publish("lab/r1/map", {**_doc(other, map_id="m2"), "cells": other.tolist()})
        await wait_until(lambda: count() == 3, message="map m2")
        latest = _grids(maps, "r1")[-1]
        assert latest.map_id == "m2" and np.array_equal(_cells(latest), other)
        cached = await bus.get("fleetmesh/robot/lab/r1/map", timeout=2)
        assert [m.model(OccupancyGrid).map_id for m in cached] == ["m2"]

        hostile: list[tuple[str, Any]] = [
            ("map_bad_json", b"{not json"),
            ("map_too_large", b"[" + b"0," * 150_000 + b"0]"),  # over max_payload
            ("map_fields", json.dumps(_doc(first)).replace('"resolution": 0.1', '"resolution": NaN')),
            ("map_fields", {**_doc(first), "resolution": 0}),
            ("map_size", {**_doc(first), "width": 41}),
            ("map_cells", {**_doc(first), "cells": [[0, 1], [2]]}),
            ("map_cells", {**_doc(first), "cells": [0.5] * 1200}),
            ("map_cells", {**_doc(first), "cells": [True] * 1200}),
            ("map_cells", {**_doc(first), "cells": [[[0]]]}),
            ("map_cells", {**_doc(first), "cells": [-2] * 1200}),
            ("map_base64", {**_doc(first), "cells": "@@@ not base64"}),
            ("map_image", {**_doc(first), "cells": base64.b64encode(b"P5 bogus").decode()}),
            (
                "map_too_large",
                {**_doc(first, version=9), "cells": _png_b64((1100, 1000)), "width": None, "height": None},
            ),
            ("map_fields", {**_doc(first), "origin": {"x": "far"}}),
        ]
        for category, payload in hostile:
            before = counters.rejected[category]
            publisher.publish("lab/r1/map", payload)
            await wait_until(
                functools.partial(_more_rejected, counters, category, before),
                timeout=60,
                message=f"a {category} rejection of {str(payload)[:60]}",
            )
        assert count() == 3  # nothing bad reached the bus
        publisher.publish("lab/r1/map", _doc(first, map_id="m3", version=1))
        await wait_until(lambda: count() == 4, message="a good map after the bad ones")
        assert _grids(maps, "r1")[-1].map_id == "m3"


def _striped_png(shape: tuple[int, int], row: int) -> str:
    """A free map with one wall across row ``row``: every row a map of its own."""
    img = np.full(shape, 254, np.uint8)
    img[row] = 0
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return base64.b64encode(buf.tobytes()).decode()


async def test_a_robot_flooding_its_map_topic_delays_no_other_robots_map(
    broker: Any, publisher: Any, record: Any
) -> None:
    """r1 sends many large maps at once, then r2 one: r2's map is decoded after at most the one of r1's in
    hand, r1's overtaken maps are dropped and counted, and r1's newest map is the one on the bus. Before,
    every map queued for the one decoding thread, in the order it came: r2 waited for all of r1's (and a
    flood held every queued document in memory)."""
    shape, flood = (2000, 2000), 60
    config = CONFIG.format(url=broker.url).replace("max_pixels: 1000000", f"max_pixels: {shape[0] * shape[1]}")
    docs = [{"id": "m1", "version": i, "resolution": 0.05, "cells": _striped_png(shape, i)} for i in range(flood)]
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        maps = record(bus, "fleetmesh/robot/lab/*/map")
        small = {"id": "m0", "version": 1, "resolution": 0.05, "cells": _striped_png((20, 30), 3)}
        publisher.publish("lab/r0/map", small, retain=True)  # whenever the gateway subscribes
        await wait_until(lambda: _grids(maps, "r0"), message="the gateway subscribed")
        for doc in docs:
            publisher.publish("lab/r1/map", doc)
        publisher.publish("lab/r2/map", small)
        stats = gw.stats.robots

        def r2_published() -> list[int] | None:
            """[r1's maps published so far], once r2's is."""
            r2 = stats.get("lab/r2")
            return [stats["lab/r1"].normalized] if r2 is not None and r2.normalized else None

        [r1_before] = await wait_until(r2_published, timeout=60, message="r2's map published")
        assert r1_before < flood // 2, f"r2's map waited for {r1_before} of r1's"
        r1 = stats["lab/r1"]
        await wait_until(
            lambda: r1.received == flood and r1.normalized + r1.rejected["map_superseded"] == flood,
            timeout=60,
            message="every map of r1 published or counted as overtaken",
        )
        assert r1.rejected["map_superseded"] > 0 and set(r1.rejected) == {"map_superseded"}
        await wait_until(lambda: len(_grids(maps, "r1")) == r1.normalized, message="r1's maps on the bus")
        latest = _grids(maps, "r1")[-1]
        walls = np.flatnonzero((_cells(latest) == 100).any(axis=1))
        assert list(walls) == [shape[0] - 1 - (flood - 1)]  # the last map r1 sent (ROS rows run bottom up)


async def test_maps_of_robots_past_max_robots_are_counted_once_as_such(
    broker: Any, publisher: Any, record: Any
) -> None:
    """A map from one robot too many is the context's max_robots rejection, and only that (it was also
    counted as an internal error of the connector: the refusal escaped the map route)."""
    config = CONFIG.format(url=broker.url).replace("fleet: lab", "fleet: lab\n    max_robots: 1")
    small = {"id": "m0", "version": 1, "resolution": 0.05, "cells": _striped_png((20, 30), 3)}
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        maps = record(bus, "fleetmesh/robot/lab/*/map")
        publisher.publish("lab/r0/map", small, retain=True)  # whenever the gateway subscribes
        await wait_until(lambda: _grids(maps, "r0"), message="r0's map")
        for i in range(1, 4):
            publisher.publish(f"lab/r{i}/map", small)
            publisher.publish(f"lab/r{i}/map", b"{not json")
        connector = gw.stats.connectors["maps"]
        await wait_until(lambda: connector.rejected["max_robots"] >= 6, message="six maps refused")
        publisher.publish("lab/r0/map", {**small, "version": 2, "cells": _striped_png((20, 30), 4)})
        await wait_until(lambda: len(_grids(maps, "r0")) == 2, message="r0 still served")
        assert dict(connector.rejected) == {"max_robots": 6}
