"""A non-VDA robot (the sim) presented as a VDA 5050 AGV by the mqtt egress, against a real broker.

Every message the egress publishes is validated against the official schema of the configured version.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import pytest
import yaml

from fleetmesh.gateway import keys
from fleetmesh.gateway.engine.sim import SimConnector
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import RegistrationSource, RegistrationStatus, SiteRegistration, Transform2D

from .conftest import REPO, vda_egress_config

BASE = "uagv/v2/acme/sim-0"


def header(n: int, version: str) -> dict[str, Any]:
    return {
        "headerId": n,
        "timestamp": "2026-01-01T00:00:00.000Z",
        "version": version,
        "manufacturer": "acme",
        "serialNumber": "sim-0",
    }


def node(
    node_id: str, seq: int, x: float, y: float, released: bool = True, actions: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    return {
        "nodeId": node_id,
        "sequenceId": seq,
        "released": released,
        "actions": actions or [],
        "nodePosition": {"x": x, "y": y, "theta": 0.0, "mapId": "hall"},
    }


def edge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    return {
        "edgeId": f"{a['nodeId']}-{b['nodeId']}",
        "sequenceId": a["sequenceId"] + 1,
        "startNodeId": a["nodeId"],
        "endNodeId": b["nodeId"],
        "released": b["released"],
        "actions": [],
    }


def order(order_id: str, update: int, nodes: list[dict[str, Any]], version: str, n: int) -> dict[str, Any]:
    return {
        **header(n, version),
        "orderId": order_id,
        "orderUpdateId": update,
        "nodes": nodes,
        "edges": [edge(a, b) for a, b in itertools.pairwise(nodes)],
    }


def instant(actions: list[dict[str, Any]], version: str, n: int, key: str = "actions") -> dict[str, Any]:
    return {**header(n, version), key: [{"blockingType": "HARD", **a} for a in actions]}


def init_at_origin(last_node_id: str) -> dict[str, Any]:
    """The instant action ``init``: initPosition to (0, 0, 0) on map ``hall`` at ``last_node_id``."""
    params = {"x": 0.0, "y": 0.0, "theta": 0.0, "mapId": "hall", "lastNodeId": last_node_id}
    return {
        "actionId": "init",
        "actionType": "initPosition",
        "actionParameters": [{"key": k, "value": v} for k, v in params.items()],
    }


class AGVView:
    """What a master control sees of sim-0: the egress's messages, decoded."""

    def __init__(self, publisher: Any):
        self.p = publisher
        publisher.subscribe(f"{BASE}/#")

    def docs(self, topic: str) -> list[dict[str, Any]]:
        return [json.loads(m.payload) for m in self.p.messages(f"{BASE}/{topic}")]

    def state(self) -> dict[str, Any]:
        states = self.docs("state")
        return states[-1] if states else {}

    def action(self, action_id: str) -> dict[str, Any]:
        return next((a for a in self.state().get("actionStates", []) if a["actionId"] == action_id), {})

    def error(self, kind: str) -> dict[str, Any] | None:
        return next((e for e in self.state().get("errors", []) if e["errorType"] == kind), None)


@pytest.mark.parametrize("version", ["2.0.0", "2.1.0"])
async def test_sim_robot_as_agv_drives_orders_node_by_node(
    broker: Any, publisher: Any, vda_schemas: Any, tmp_path: Path, version: str
) -> None:
    view = AGVView(publisher)
    async with running_gateway(vda_egress_config(broker.url, version, tmp_path / "mc.sqlite")) as gw:
        await wait_until(lambda: view.state().get("agvPosition"), message="a state with a position")
        sim = cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"]
        assert view.docs("connection")[-1]["connectionState"] == "ONLINE"
        fs = await wait_until(lambda: view.docs("factsheet"), message="the factsheet")
        assert fs[-1]["typeSpecification"]["seriesName"] == "sim-carrier"
        assert fs[-1]["physicalParameters"]["speedMax"] == 4.0
        listed = {a["actionType"] for a in fs[-1]["protocolFeatures"]["agvActions"]}
        assert {
            "startPause",
            "stopPause",
            "cancelOrder",
            "initPosition",
            "stateRequest",
            "factsheetRequest",
        } <= listed and "startCharging" not in listed  # the sim cannot dock
        shown = await wait_until(lambda: view.docs("visualization"), message="a visualization")  # its own topic
        assert shown[-1]["agvPosition"]["mapId"] == "hall"

        # initPosition (sent under 'instantActions', as vda-5050-lib does): the robot stands at (0, 0) on n0.
        publisher.publish(
            f"{BASE}/instantActions",
            instant(
                [init_at_origin("n0")],
                version,
                0,
                key="instantActions",
            ),
        )
        await wait_until(lambda: view.action("init").get("actionStatus") == "FINISHED", message="initPosition")
        assert view.state()["lastNodeId"] == "n0" and not sim.looping
        # FINISHED comes with the new position, never with one from before (an order sent on FINISHED is
        # checked against it: vda-5050-lib's master controller does exactly that).
        finished = next(
            s
            for s in view.docs("state")
            for a in s["actionStates"]
            if a["actionId"] == "init" and a["actionStatus"] == "FINISHED"
        )
        assert math.hypot(finished["agvPosition"]["x"], finished["agvPosition"]["y"]) < 1e-6

        # A three-node order: driven node by node, each reported as reached.
        nodes = [node("n0", 0, 0.0, 0.0), node("n1", 2, 2.0, 0.0), node("n2", 4, 2.0, 2.0)]
        publisher.publish(f"{BASE}/order", order("o-1", 0, nodes, version, 0))
        at_n1 = await wait_until(lambda: view.state().get("lastNodeId") == "n1" and view.state(), message="n1 reached")
        assert [n["nodeId"] for n in at_n1["nodeStates"]] == ["n2"] and at_n1["orderId"] == "o-1"
        halfway = await wait_until(
            lambda: (
                view.state().get("lastNodeId") == "n1" and view.state()["distanceSinceLastNode"] > 0.5 and view.state()
            ),
            message="halfway",
        )
        assert halfway["distanceSinceLastNode"] < 2.5  # n1 to n2 is 2 m (and the next state may be at n2)
        assert [e["edgeId"] for e in at_n1["edgeStates"]] == ["n1-n2"]
        done = await wait_until(lambda: view.state().get("lastNodeId") == "n2" and view.state(), message="n2 reached")
        assert (done["nodeStates"], done["edgeStates"], done["lastNodeSequenceId"]) == ([], [], 4)
        assert any(s["driving"] for s in view.docs("state"))
        await wait_until(lambda: not view.state()["driving"], message="standing at n2")
        assert (sim.x, sim.y) == pytest.approx((2000.0, 2000.0))

        # The spec's rejections: a lower orderUpdateId, a first node away from the robot, a malformed order.
        publisher.publish(
            f"{BASE}/order", order("o-1", 1, [node("n2", 4, 2.0, 2.0), node("n3", 6, 0.0, 2.0)], version, 1)
        )
        await wait_until(lambda: view.state().get("lastNodeId") == "n3", message="the update driven")
        publisher.publish(f"{BASE}/order", order("o-1", 0, nodes, version, 2))
        err = await wait_until(lambda: view.error("orderUpdateError"), message="orderUpdateError")
        assert "lower than the current 1" in err["errorDescription"]
        assert {"referenceKey": "orderId", "referenceValue": "o-1"} in err["errorReferences"]
        publisher.publish(f"{BASE}/order", order("o-2", 0, [node("far", 0, 9.0, 9.0)], version, 3))
        err = await wait_until(lambda: view.error("noRouteError"), message="noRouteError")
        assert "far" in err["errorDescription"]
        bad = order("o-3", 0, nodes, version, 4)
        bad["edges"][0]["endNodeId"] = "elsewhere"
        publisher.publish(f"{BASE}/order", bad)
        err = await wait_until(lambda: view.error("validationError"), message="validationError")
        assert "edge n0-n1 must join n0 and n1" in err["errorDescription"]
        assert view.state()["orderId"] == "o-1"  # none of them replaced the order
        assert gw.stats_dict()["egress"]["mc"]["commands"]["rejected"] == 3
        long = order("o-6", 0, [node(f"k{i}", 2 * i, 2.0, 0.0) for i in range(6)], version, 5)
        publisher.publish(f"{BASE}/order", long)  # the factsheet says 5 nodes at most
        err = await wait_until(
            lambda: "6 nodes" in (view.error("validationError") or {}).get("errorDescription", ""),
            message="too many nodes",
        )
        assert fs[-1]["protocolLimits"]["maxArrayLens"]["order.nodes"] == 5

        # Base and horizon: the robot stops at the base end and asks for more; the update releases the rest.
        base = [
            node("n3", 0, 0.0, 2.0),
            node(
                "m1",
                2,
                0.0,
                0.0,
                actions=[{"actionId": "pause-at-m1", "actionType": "startPause", "blockingType": "HARD"}],
            ),
            node("m2", 4, 2.0, 0.0, released=False),
        ]
        publisher.publish(f"{BASE}/order", order("o-4", 0, base, version, 5))
        wait_base = await wait_until(lambda: view.state().get("newBaseRequest") and view.state(), message="base end")
        assert wait_base["lastNodeId"] == "m1" and wait_base["nodeStates"][0]["released"] is False
        await wait_until(lambda: view.action("pause-at-m1").get("actionStatus") == "FINISHED", message="node action")
        assert sim.paused
        publisher.publish(
            f"{BASE}/instantActions", instant([{"actionId": "go", "actionType": "stopPause"}], version, 6)
        )
        await wait_until(lambda: view.action("go").get("actionStatus") == "FINISHED", message="stopPause")
        update = [node("m1", 2, 0.0, 0.0), node("m2", 4, 2.0, 0.0)]
        publisher.publish(f"{BASE}/order", order("o-4", 1, update, version, 7))
        await wait_until(
            lambda: view.state().get("lastNodeId") == "m2" and not view.state()["nodeStates"],
            message="the horizon driven after its release",
        )

        # Cancelling a running order; cancelling with none left; stateRequest and factsheetRequest.
        publisher.publish(
            f"{BASE}/order", order("o-5", 0, [node("m2", 0, 2.0, 0.0), node("z", 2, -30.0, 0.0)], version, 8)
        )
        await wait_until(lambda: view.state().get("driving"), message="driving o-5")
        publisher.publish(
            f"{BASE}/instantActions", instant([{"actionId": "stop", "actionType": "cancelOrder"}], version, 9)
        )
        await wait_until(lambda: view.action("stop").get("actionStatus") == "FINISHED", message="cancelOrder")
        await wait_until(lambda: not view.state()["driving"] and not view.state()["nodeStates"], message="stopped")
        assert view.state()["lastNodeId"] == "m2"
        n_facts = len(view.docs("factsheet"))
        publisher.publish(
            f"{BASE}/instantActions",
            instant(
                [
                    {"actionId": "again", "actionType": "cancelOrder"},
                    {"actionId": "st", "actionType": "stateRequest"},
                    {"actionId": "fs", "actionType": "factsheetRequest"},
                    {"actionId": "lift", "actionType": "liftUp"},
                ],
                version,
                10,
            ),
        )
        await wait_until(
            lambda: all(
                view.action(a).get("actionStatus") in ("FINISHED", "FAILED") for a in ("again", "st", "fs", "lift")
            ),
            message="four actions",
        )
        assert [view.action(a)["actionStatus"] for a in ("again", "st", "fs", "lift")] == [
            "FAILED",
            "FINISHED",
            "FINISHED",
            "FAILED",
        ]
        assert view.error("noOrderToCancel") is not None and len(view.docs("factsheet")) == n_facts + 1

    # Header ids count up per topic; every message validates against the official schema.
    states = view.docs("state")
    assert [s["headerId"] for s in states] == list(range(states[0]["headerId"], states[0]["headerId"] + len(states)))
    checked = sum(
        vda_schemas.check_messages(version, [m for m in publisher.messages(f"{BASE}/{t}")])
        for t in ("state", "visualization", "connection", "factsheet")
    )
    assert checked > 50
    assert {m["version"] for m in states} == {version}
    # theta in the spec's range [-pi, pi] (the schemas leave it open; the sim's heading runs 0..2 pi)
    thetas = [s["agvPosition"]["theta"] for s in states + view.docs("visualization") if "agvPosition" in s]
    assert all(-math.pi <= t <= math.pi for t in thetas) and min(thetas) < 0
    assert view.docs("connection")[-1]["connectionState"] == "OFFLINE"  # a clean stop says so


async def test_a_killed_gateway_leaves_connectionbroken_by_last_will(
    broker: Any, publisher: Any, vda_schemas: Any, tmp_path: Path
) -> None:
    cfg = tmp_path / "gw.yaml"
    cfg.write_text(vda_egress_config(broker.url, "2.1.0", tmp_path / "mc.sqlite").replace("\n        ", "\n"))
    view = AGVView(publisher)
    fleetmesh = Path(sys.executable).parent / "fleetmesh"
    proc = subprocess.Popen([str(fleetmesh), "run", str(cfg)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        await wait_until(
            lambda: view.docs("connection") and view.docs("connection")[-1]["connectionState"] == "ONLINE",
            timeout=60,
            message="ONLINE",
        )
        await asyncio.sleep(1.0)  # the robot's own connection (with the will) is up by now
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        last = await wait_until(
            lambda: (
                view.docs("connection")[-1]["connectionState"] == "CONNECTIONBROKEN" and view.docs("connection")[-1]
            ),
            timeout=60,
            message="CONNECTIONBROKEN",
        )
        assert last["serialNumber"] == "sim-0" and last["manufacturer"] == "acme"
        vda_schemas.check("2.1.0", "connection", last)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_a_mir_like_rest_robot_drives_an_order_whose_moves_are_only_accepted(
    broker: Any, publisher: Any, vda_schemas: Any, tmp_path: Path
) -> None:
    """The MiR connector answers a move 'accepted' (a queued mission): the egress waits for the robot to
    report standing at each node before it sends the next."""
    port = free_port()
    sim = subprocess.Popen(
        [
            sys.executable,
            str(REPO / "examples" / "robots" / "rest_robot.py"),
            "--port",
            str(port),
            "--robots",
            "1",
            "--speed",
            "4",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    mir = yaml.safe_load((REPO / "examples" / "configs" / "mir.yaml").read_text())["connectors"][0]
    mir.pop("auth")
    mir.update(base_url=f"http://127.0.0.1:{port}/robots/${{n}}", robots={"count": 1, "id": "mir-${n}"})
    mir["endpoints"][0]["period"] = 0.1
    cfg = {
        "gateway": {"command_timeout": 30},
        "connectors": [mir],
        "platforms": [
            {
                "id": "mc",
                "insecure": True,
                "command": ["**"],
                "egress": {
                    "type": "mqtt",
                    "url": broker.url,
                    "format": "vda5050",
                    "buffer": {"path": str(tmp_path / "mc.sqlite")},
                    "vda5050": {"version": "2.1.0", "map_id": "floor"},
                },
            }
        ],
    }
    base = "uagv/v2/mir/mir-1"
    publisher.subscribe(f"{base}/#")

    def state() -> dict[str, Any]:
        states = publisher.messages(f"{base}/state")
        return json.loads(states[-1].payload) if states else {}

    try:
        async with running_gateway(yaml.safe_dump(cfg)):
            here = await wait_until(lambda: state().get("agvPosition"), message="a MiR state")

            def factsheet() -> dict[str, Any]:
                sheets = publisher.messages(f"{base}/factsheet")
                return json.loads(sheets[-1].payload) if sheets else {}

            # the series is the robot's model, from its state (a first poll that failed knew only the fleet)
            fs = await wait_until(
                lambda: factsheet().get("typeSpecification", {}).get("seriesName") == "MiR250" and factsheet(),
                message="the factsheet naming the model",
            )
            listed = {a["actionType"] for a in fs["protocolFeatures"]["agvActions"]}
            assert {"startPause", "stopPause", "cancelOrder", "startCharging"} <= listed  # its configured commands
            assert "initPosition" not in listed
            x, y = here["x"], here["y"]
            nodes = [node("p0", 0, x, y), node("p1", 2, x + 2.0, y), node("p2", 4, x + 2.0, y + 2.0)]
            for n in nodes:
                n["nodePosition"]["mapId"] = "floor"
            publisher.publish(
                f"{base}/order",
                order("mir-o1", 0, nodes, "2.1.0", 0) | {"manufacturer": "mir", "serialNumber": "mir-1"},
            )
            done = await wait_until(
                lambda: state().get("lastNodeId") == "p2" and state(), timeout=60, message="p2 reached"
            )
            assert done["nodeStates"] == [] and done["errors"] == []
            at = done["agvPosition"]
            assert math.hypot(at["x"] - (x + 2.0), at["y"] - (y + 2.0)) <= 0.5
            reached = [json.loads(m.payload)["lastNodeId"] for m in publisher.messages(f"{base}/state")]
            assert reached.index("p1") < reached.index("p2")  # node by node
    finally:
        sim.terminate()
        sim.wait(10)
    assert (
        vda_schemas.check_messages(
            "2.1.0", [m for m in publisher.messages(f"{base}/") if not m.topic.endswith(("/order", "/instantActions"))]
        )
        > 10
    )


async def test_site_frame_positions_and_orders(broker: Any, publisher: Any, vda_schemas: Any, tmp_path: Path) -> None:
    """With ``frame: site`` the AGV reports its site pose (mapId = the site) once registered, nothing before; an
    order node given in the site frame is driven in the robot's own frame."""
    view = AGVView(publisher)
    shift = Transform2D(x=10.0, y=-5.0, theta=math.pi / 2)
    config = vda_egress_config(broker.url, "2.0.0", tmp_path / "mc.sqlite").replace(
        "map_id: hall", "map_id: hall\n                frame: site"
    )
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: view.docs("visualization"), message="a visualization")
        assert all("agvPosition" not in d for d in view.docs("state"))  # unregistered: no position is guessed
        bus.publish(
            keys.registration("plant", "acme", "sim-0"),
            SiteRegistration(
                site="plant",
                fleet="acme",
                robot_id="sim-0",
                status=RegistrationStatus.REGISTERED,
                transform=shift,
                score=0.99,
                source=RegistrationSource.PINNED,
            ),
        )
        pos = await wait_until(lambda: view.state().get("agvPosition"), message="a site position")
        assert pos["mapId"] == "plant"
        vda_schemas.check("2.0.0", "state", view.state())
        # the robot stands at its own (0, 0), site (10, -5); a node at site (10, -3) is own (2, 0):
        # site = R(90 deg) own + (10, -5)
        publisher.publish(
            f"{BASE}/instantActions",
            instant(
                [init_at_origin("start")],
                "2.0.0",
                1,
            ),
        )
        await wait_until(lambda: view.action("init").get("actionStatus") == "FINISHED", message="initPosition")
        site_node = {"x": 10.0, "y": -3.0, "theta": 0.0, "mapId": "plant"}
        start = {**node("start", 0, 10.0, -5.0), "nodePosition": {**site_node, "y": -5.0}}
        publisher.publish(
            f"{BASE}/order", order("o-site", 0, [start, {**node("a", 2, 0, 0), "nodePosition": site_node}], "2.0.0", 2)
        )
        sim = cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"]
        try:
            await wait_until(lambda: view.state().get("lastNodeId") == "a", message="the site node")
        except AssertionError:
            raise AssertionError(json.dumps(view.state())[:3000]) from None
        assert abs(sim.x - 2000.0) < 100 and abs(sim.y) < 100, (sim.x, sim.y)  # the sim counts in mm
        last = view.state()["agvPosition"]
        assert abs(last["x"] - 10.0) < 0.1 and abs(last["y"] + 3.0) < 0.1, last
