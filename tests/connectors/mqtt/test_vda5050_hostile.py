"""A hostile or careless master control against the VDA 5050 egress (a sim robot as an AGV), on a real broker.

What it sends is answered the spec's way, in the AGV's state (``validationError``, an action FAILED), and
nothing it repeats grows the state without bound; the AGV still drives the next good order.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from fleetmesh.connectors.mqtt.vda5050_agv import MAX_ERRORS
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.testing import running_gateway, wait_until

from .conftest import vda_egress_config
from .test_vda5050_egress import BASE, AGVView, init_at_origin, instant, node, order

pytestmark = [pytest.mark.brokers("mosquitto"), pytest.mark.timeout(90)]


def beep(action_id: str) -> dict[str, Any]:
    return {"actionId": action_id, "actionType": "beep", "blockingType": "NONE", "actionParameters": []}


def refused(view: AGVView, text: str) -> bool:
    """Whether the AGV's state holds a validationError saying ``text``."""
    errors = view.state().get("errors", [])
    return any(e["errorType"] == "validationError" and text in e["errorDescription"] for e in errors)


@pytest.mark.parametrize("version", ["2.0.0", "2.1.0"])
async def test_a_hostile_master_gets_the_specs_errors_and_states_stay_bounded(
    broker: Any, publisher: Any, vda_schemas: Any, tmp_path: Path, version: str
) -> None:
    view = AGVView(publisher)
    n = iter(range(10_000))
    async with running_gateway(vda_egress_config(broker.url, version, tmp_path / "mc.sqlite")):
        await wait_until(lambda: view.state().get("agvPosition"), message="a state with a position")
        fs = await wait_until(lambda: view.docs("factsheet"), message="the factsheet")
        lens = fs[-1]["protocolLimits"]["maxArrayLens"]
        assert (lens["node.actions"], lens["edge.actions"], lens["instantActions"]) == (20, 20, 20)

        # A parameter the gateway's Command refuses ('nan' reads as a number that is not finite): the action
        # ends FAILED with the reason, it does not stay RUNNING.
        nan = {**beep("nan"), "actionParameters": [{"key": "height", "value": "nan"}]}
        publisher.publish(f"{BASE}/instantActions", instant([nan], version, next(n)))
        failed = await wait_until(lambda: view.action("nan").get("actionStatus") == "FAILED" and view.action("nan"))
        assert "not a valid command" in failed["resultDescription"] and "height" in failed["resultDescription"]

        # A master repeating refused messages: the state keeps the newest errors only.
        for i in range(40):
            publisher.publish(
                f"{BASE}/instantActions",
                instant([{"actionId": f"c{i}", "actionType": "cancelOrder"}, {"actionId": f"x{i}"}], version, next(n)),
            )
        await wait_until(lambda: view.action("c39").get("actionStatus") == "FAILED", message="the last cancel")
        errors = view.state()["errors"]
        assert 0 < len(errors) <= MAX_ERRORS
        assert any({"referenceKey": "actionId", "referenceValue": "c39"} in e["errorReferences"] for e in errors)

        # An action whose actionId is no text: the order is refused, not left half taken.
        start = instant([init_at_origin("n0")], version, next(n))
        publisher.publish(f"{BASE}/instantActions", start)
        await wait_until(lambda: view.action("init").get("actionStatus") == "FINISHED", message="initPosition")
        bad = order("o-bad", 0, [node("n0", 0, 0.0, 0.0), node("n1", 2, 1.0, 0.0, actions=[beep("b")])], version, 0)
        bad["nodes"][1]["actions"][0]["actionId"] = ["b"]
        publisher.publish(f"{BASE}/order", bad)
        await wait_until(lambda: refused(view, "an action needs an actionId"), message="validationError")
        assert view.state()["orderId"] == "" and view.state()["nodeStates"] == []

        # Too many actions on one node, or in one instantActions message: refused, none of them run.
        crowded = [node("n0", 0, 0.0, 0.0, actions=[beep(f"crowd-{i}") for i in range(21)]), node("n1", 2, 1.0, 0.0)]
        publisher.publish(f"{BASE}/order", order("o-crowded", 0, crowded, version, 1))
        await wait_until(lambda: refused(view, "n0: 21 actions"), message="too many node actions")
        publisher.publish(f"{BASE}/instantActions", instant([beep(f"many-{i}") for i in range(21)], version, next(n)))
        await wait_until(lambda: refused(view, "21 instant actions"), message="too many instant actions")
        assert not any(a["actionId"].startswith(("crowd-", "many-")) for a in view.state()["actionStates"])

        # Ids every state would send back, megabytes long: refused at the factsheet's idLen, the error's own
        # reference cut to it.
        assert fs[-1]["protocolLimits"]["maxStringLens"]["idLen"] == 256
        long_id = "o" * 300
        publisher.publish(f"{BASE}/order", order(long_id, 0, [node("n0", 0, 0.0, 0.0)], version, 4))
        await wait_until(lambda: refused(view, "orderId of 300 characters"), message="a long orderId")
        refs = [r for e in view.state()["errors"] for r in e["errorReferences"] if r["referenceKey"] == "orderId"]
        assert {"referenceKey": "orderId", "referenceValue": "o" * 256} in refs
        publisher.publish(f"{BASE}/order", order("o-node", 0, [node("n" * 100_000, 0, 0.0, 0.0)], version, 5))
        await wait_until(lambda: refused(view, "nodeId of 100000 characters"), message="a long nodeId")
        publisher.publish(f"{BASE}/instantActions", instant([beep("b" * 1000)], version, next(n)))
        await wait_until(lambda: refused(view, "actionId of 1000 characters"), message="a long actionId")
        far_node = {**init_at_origin("m" * 5000), "actionId": "far-init"}
        publisher.publish(f"{BASE}/instantActions", instant([far_node], version, next(n)))
        await wait_until(lambda: refused(view, "lastNodeId of 5000 characters"), message="a long lastNodeId")
        assert not view.action("far-init") and view.state()["lastNodeId"] == "n0"
        assert max(len(m.payload) for m in publisher.messages(f"{BASE}/state")[-3:]) < 20_000

        # A header naming another AGV than the topic: which one was meant is not known, so neither acts.
        other = order("o-other", 0, [node("n0", 0, 0.0, 0.0), node("n1", 2, 1.0, 0.0)], version, 3)
        other["serialNumber"] = "sim-1"
        publisher.publish(f"{BASE}/order", other)
        await wait_until(lambda: refused(view, "serialNumber 'sim-1' is not the topic's"), message="another serial")
        elsewhere = {**instant([beep("theirs")], version, next(n)), "manufacturer": "other"}
        publisher.publish(f"{BASE}/instantActions", elsewhere)
        await wait_until(lambda: refused(view, "manufacturer 'other' is not the topic's"), message="another maker")
        assert view.state()["orderId"] == "" and not view.action("theirs")

        # ...and a good order is still driven.
        good = [node("n0", 0, 0.0, 0.0), node("n1", 2, 1.0, 0.0, actions=[beep("ok")])]
        publisher.publish(f"{BASE}/order", order("o-good", 0, good, version, 2))
        await wait_until(lambda: view.state().get("lastNodeId") == "n1", message="the good order driven")
        assert view.state()["orderId"] == "o-good"

    states = view.docs("state")
    assert max(len(s["errors"]) for s in states) <= MAX_ERRORS
    vda_schemas.check_messages(version, publisher.messages(f"{BASE}/state"))
    vda_schemas.check_messages(version, publisher.messages(f"{BASE}/factsheet"))


@pytest.mark.parametrize(
    ("where", "value"),
    [
        ("egress manufacturer", "acme/hall-2"),
        ("egress interface_name", "#"),
        ("ingest serials", ["agv-1", "+"]),
        ("ingest serials", ["agv/1"]),
        ("ingest manufacturer", ""),
    ],
)
def test_a_topic_level_holding_a_wildcard_or_a_slash_is_a_load_error(where: str, value: Any, tmp_path: Path) -> None:
    """Without the check, ``manufacturer: acme/hall-2`` published every AGV one level deeper than the filters
    the orders come in on (none ever arrived), and a serial ``+`` subscribed to every AGV."""
    side, key = where.split()
    if side == "egress":
        text = vda_egress_config("mqtt://127.0.0.1:1883", "2.0.0", tmp_path / "b.sqlite")
        text = text.replace("map_id: hall", f"map_id: hall\n                {key}: {json.dumps(value)}")
    else:
        block = {"type": "mqtt", "broker": "mqtt://127.0.0.1:1883", "profile": "vda5050", "vda5050": {key: value}}
        text = yaml.safe_dump({"connectors": [block]})
    with pytest.raises(ConfigError) as err:
        load_config("t.yaml", registry(), text=text)
    # a serial is a robot id too: the key-segment check, stricter than one topic level, says it
    said = "not a valid key segment" if key == "serials" else "must be one topic level"
    assert said in str(err.value) and "t.yaml:" in str(err.value)
