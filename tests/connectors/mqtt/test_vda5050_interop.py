"""fleetmesh's VDA 5050 against an implementation nobody here wrote: vda-5050-lib (npm, Node.js).

* Its virtual AGV (AgvController + VirtualAgvAdapter, vda_js/agv.js) is driven by our ingest (the mqtt
  connector's vda5050 profile): multi-node orders with a horizon released by order updates, instant
  actions, its factsheet read. It validates every message we send; it must drop none.
* Its master controller (vda_js/master.js) drives a sim robot through our egress: an initPosition, then a
  four-node order, then an order with a horizon and the update that releases it, each completing with
  no message dropped on its side.

Both run as subprocesses against a real Mosquitto on a free port; every message we publish is also
validated against the official 2.0.0 schema (the library speaks 1.1 and 2.0, not 2.1).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest

from fleetmesh.connectors.mqtt.broker import Broker, start_broker
from fleetmesh.connectors.mqtt.connector import MQTTConnector
from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus
from fleetmesh.schemas.models import (
    Cancel,
    Custom,
    FollowRoute,
    InitPosition,
    MoveTo,
    Pause,
    Pose,
    Resume,
    Teleop,
    Waypoint,
)

from .conftest import Publisher, processes, vda_egress_config

JS = Path(__file__).resolve().parent / "vda_js"


@pytest.fixture
def mosquitto() -> Iterator[Broker]:
    """A Mosquitto on a free port (the interop runs against the real broker only)."""
    with start_broker(prefer="mosquitto") as b:
        assert b.kind == "mosquitto"
        yield b


@pytest.fixture
def node() -> Iterator[Any]:
    """Start a vda_js script (``node("agv.js", *args)``); every one is stopped after the test."""
    assert shutil.which("node"), "node is not installed"
    assert (JS / "node_modules" / "vda-5050-lib").is_dir(), "vda-5050-lib is missing: run the tests with ./run test"
    with processes() as start:
        yield lambda script, *args: start(
            ["node", str(JS / script), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=JS
        )


def lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


async def read_line(proc: subprocess.Popen[str], timeout: float = 30) -> dict[str, Any]:
    assert proc.stdout is not None
    async with asyncio.timeout(timeout):
        line = await asyncio.to_thread(proc.stdout.readline)
    assert line, f"the script ended: {proc.stderr.read() if proc.stderr else ''}"
    return dict(json.loads(line))


def ingest_config(url: str) -> str:
    return f"""
    gateway: {{command_timeout: 40}}
    connectors:
      - type: mqtt
        name: vda
        fleet: agv
        broker: {url}
        backoff: {{initial: 0.1, maximum: 0.5}}
        profile: vda5050
        vda5050:
          manufacturer: coaty
          version: "2.0.0"
          map_id: hall
          release_ahead: 2
          instant_actions_key: both
          timeout: 30
    """


async def test_our_ingest_drives_the_libs_virtual_agv(
    mosquitto: Broker, node: Any, vda_schemas: Any, record: Any
) -> None:
    agv = node("agv.js", mosquitto.url, "coaty", "virt-1")
    assert (await read_line(agv)).get("ready") is True
    wire = Publisher(mosquitto)
    wire.subscribe("uagv/v2/coaty/virt-1/#")
    try:
        async with running_gateway(ingest_config(mosquitto.url)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            factsheet = record(bus, keys.telemetry("agv", "virt-1", "factsheet"))
            pose_stream = record(bus, keys.telemetry("agv", "virt-1", "pose"))
            handle = await wait_until(
                lambda: gw.contexts["vda"].robots.get(("agv", "virt-1")), timeout=60, message="virt-1 seen"
            )
            await wait_until(
                lambda: handle.online and handle.last_state is not None and handle.last_state.pose is not None,
                timeout=60,
                message="virt-1 online with a pose",
            )
            profile = cast(MQTTConnector, gw.contexts["vda"].connector).profile
            assert profile is not None
            # Its factsheet, asked for when it came online: the virtual adapter's actions.
            actions = await wait_until(lambda: profile.factsheets.get("virt-1"), message="factsheet")
            assert {"pick", "drop", "initPosition", "startPause", "stopPause", "noop"} <= set(actions)

            # Five stops with two released at a time: the rest goes out in stitched order updates.
            stops = [(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 4.0), (1.0, 4.0)]
            route = FollowRoute(
                waypoints=[Waypoint(node_id=f"s{i}", pose=Pose(x=x, y=y)) for i, (x, y) in enumerate(stops)]
            )
            r = await client.send("agv", "virt-1", route)
            assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "reached node s4"), r.message
            s = handle.last_state
            assert s.extra["last_node_id"] == "s4" and s.extra["last_node_sequence_id"] == 10
            assert s.extra["node_states"] == [] and s.pose is not None
            assert (round(s.pose.x, 3), round(s.pose.y, 3)) == (1.0, 4.0)
            orders = [json.loads(m.payload) for m in wire.messages("uagv/v2/coaty/virt-1/order")]
            assert [o["orderUpdateId"] for o in orders] == [0, 1, 2, 3]
            assert [sum(n["released"] for n in o["nodes"]) for o in orders] == [3, 2, 2, 2]
            for before, after in itertools.pairwise(orders):  # each update starts at the base end
                base_end = [n for n in before["nodes"] if n["released"]][-1]
                assert (after["nodes"][0]["nodeId"], after["nodes"][0]["sequenceId"]) == (
                    base_end["nodeId"],
                    base_end["sequenceId"],
                )

            r = await client.send("agv", "virt-1", MoveTo(pose=Pose(x=0.0, y=0.0)))
            assert r.status is CommandStatus.SUCCEEDED, r.message

            assert (await client.send("agv", "virt-1", Pause())).status is CommandStatus.SUCCEEDED
            await wait_until(lambda: handle.last_state.extra["paused"], message="paused")
            assert (await client.send("agv", "virt-1", Resume())).status is CommandStatus.SUCCEEDED

            r = await client.send(
                "agv", "virt-1", InitPosition(pose=Pose(x=5.0, y=1.0, frame_id="hall"), node_id="dock")
            )
            assert r.status is CommandStatus.SUCCEEDED, r.message
            await wait_until(lambda: handle.last_state.extra["last_node_id"] == "dock", message="re-localised")
            assert (handle.last_state.pose.x, handle.last_state.pose.y) == (5.0, 1.0)

            for name in ("stateRequest", "factsheetRequest"):
                r = await client.send("agv", "virt-1", Custom(name=name))
                assert r.status is CommandStatus.SUCCEEDED, f"{name}: {r.message}"
            fs = await wait_until(lambda: factsheet.last(), message="the factsheet stream")
            readings = {r["name"]: r["value"] for r in fs["readings"]}
            assert readings["series_name"] == "VirtualAgvAdapter" and "pick" in readings["actions"].split(",")
            pose = await wait_until(lambda: pose_stream.last(), message="the pose stream")
            assert {r["name"] for r in pose["readings"]} >= {"x", "y", "theta", "map_id"}

            # Cancelling a long drive: the cancel succeeds, the drive fails.
            move = asyncio.create_task(client.send("agv", "virt-1", MoveTo(pose=Pose(x=80.0, y=1.0))))
            await wait_until(lambda: handle.last_state.extra["driving"], message="driving")
            assert (await client.send("agv", "virt-1", Cancel())).status is CommandStatus.SUCCEEDED
            r = await move
            assert r.status is CommandStatus.FAILED

            # Refused here, never sent: what its factsheet does not list, what VDA 5050 cannot say.
            r = await client.send("agv", "virt-1", Custom(name="liftUp"))
            assert r.status is CommandStatus.REJECTED and "factsheet does not list 'liftUp'" in r.message
            assert (await client.send("agv", "virt-1", Teleop(linear=0.3))).status is CommandStatus.REJECTED

            # The lib's headers pass our checks: its topic's AGV, each topic counting up.
            robot, connector = gw.stats.robot("vda", "agv", "virt-1"), gw.stats.connectors["vda"]
            assert (robot.rejected["stale_header"], connector.rejected["header_mismatch"]) == (0, 0)
    finally:
        wire.close()
    agv.terminate()
    out, err = agv.communicate(timeout=15)
    report = lines(out)[-1]
    assert report.get("dropped") == [], f"vda-5050-lib refused our messages: {report}\n{err[-2000:]}"
    sent = [m for m in wire.messages("uagv/v2/coaty/virt-1/") if m.topic.endswith(("/order", "/instantActions"))]
    assert vda_schemas.check_messages("2.0.0", sent) >= 12


async def test_the_libs_master_controller_drives_a_sim_robot_through_our_egress(
    mosquitto: Broker, node: Any, vda_schemas: Any, tmp_path: Path
) -> None:
    wire = Publisher(mosquitto)
    wire.subscribe("uagv/v2/acme/sim-0/#")
    try:
        async with running_gateway(vda_egress_config(mosquitto.url, "2.0.0", tmp_path / "mc.sqlite")):
            await wait_until(lambda: wire.messages("uagv/v2/acme/sim-0/state"), message="sim-0 state")
            master = node("master.js", mosquitto.url, "acme", "sim-0")
            assert (await read_line(master, 40)).get("positioned") is True
            result = await read_line(master, 70)
            assert "done" in result, result
            done = result["done"]
            assert done["traversed"] == ["n0", "n1", "n2", "n3"] and done["edges"] == ["e0", "e1", "e2"]
            assert done["byCancelation"] is False and done["active"] is False and done["lastNodeId"] == "n3"
            assert (round(done["position"]["x"], 3), round(done["position"]["y"], 3)) == (0.0, 2.0)
            assert done["dropped"] == [], f"vda-5050-lib refused our messages: {done['dropped']}"
            base = (await read_line(master, 70)).get("base")
            assert base is not None and base["active"] is True and base["newBaseRequest"] is True  # at the base end
            assert base["lastNodeId"] == "n4"
            update = (await read_line(master, 70)).get("update")
            assert update is not None and update["active"] is False and update["lastNodeId"] == "n5"
            assert update["traversed"][-3:] == ["n3", "n4", "n5"] and update["dropped"] == []
            assert (round(update["position"]["x"], 3), round(update["position"]["y"], 3)) == (2.0, 0.0)
            master.wait(10)
            assert master.returncode == 0
    finally:
        wire.close()
    ours = [
        m
        for m in wire.messages("uagv/v2/acme/sim-0/")
        if m.topic.rsplit("/", 1)[-1] in ("state", "visualization", "connection", "factsheet")
    ]
    assert vda_schemas.check_messages("2.0.0", ours) > 20
