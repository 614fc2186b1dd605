"""Hostile VDA 5050 input: the egress's order checks and message handling, the ingest's factsheet reading.

Whatever JSON a master control or an AGV sends, the code answers with the spec's error or ignores it;
nothing else escapes, and what the egress then publishes still validates against the schema.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
from typing import Any

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.mqtt.vda5050 import OrderRun, agv_actions, derive_factsheet
from fleetmesh.connectors.mqtt.vda5050_agv import VDA5050EgressConfig, VDA5050Encoder, check_order
from fleetmesh.connectors.mqtt.vda5050_common import HeaderOrder, header_mismatch, timestamp
from fleetmesh.gateway.testing import hostile_json
from fleetmesh.schemas import CommandReply, CommandStatus, OperationalState, RobotState
from fleetmesh.schemas.models import Command, Pose

from .conftest import VDA5050Schemas

SCHEMAS = VDA5050Schemas()

json_values = hostile_json(max_leaves=30)

huge_position = {"x": 0.0, "y": 0.0, "mapId": "m", "theta": 10**400}

node_like: st.SearchStrategy[dict[str, Any]] = st.fixed_dictionaries(
    {
        "nodeId": st.one_of(st.sampled_from(["a", "b", "c"]), json_values),
        "sequenceId": st.one_of(st.integers(-2, 8), json_values),
        "released": st.one_of(st.booleans(), json_values),
        "actions": st.one_of(st.just([]), json_values),
    },
    optional={
        "nodePosition": st.one_of(
            st.fixed_dictionaries(
                {"x": st.floats(allow_nan=True, allow_infinity=True), "y": st.floats(-5, 5), "mapId": st.just("m")},
                optional={"theta": json_values | st.floats(), "allowedDeviationXY": json_values | st.floats(0, 1)},
            ),
            json_values,
        )
    },
)

orders = st.fixed_dictionaries(
    {
        "orderId": st.one_of(st.sampled_from(["o", "p"]), json_values),
        "orderUpdateId": st.one_of(st.integers(-1, 3), json_values),
        "nodes": st.one_of(st.lists(node_like, max_size=4), json_values),
        "edges": st.one_of(
            st.lists(
                st.dictionaries(
                    st.sampled_from(["edgeId", "sequenceId", "startNodeId", "endNodeId", "released", "actions"]),
                    json_values,
                ),
                max_size=3,
            ),
            json_values,
        ),
    }
)


actions_like = st.lists(
    st.fixed_dictionaries(
        {
            "actionId": st.one_of(st.text(min_size=1, max_size=4), json_values),
            "actionType": st.sampled_from(
                ["startPause", "stopPause", "cancelOrder", "initPosition", "factsheetRequest", "stateRequest", "lift"]
            ),
            "blockingType": st.sampled_from(["NONE", "SOFT", "HARD"]),
            "actionParameters": st.one_of(
                json_values,
                st.lists(
                    st.fixed_dictionaries(
                        {"key": st.sampled_from(["x", "y", "theta", "mapId", "lastNodeId"]), "value": json_values}
                    ),
                    max_size=5,
                ),
            ),
        }
    ),
    max_size=2,
)


@st.composite
def well_formed_orders(draw: st.DrawFn) -> dict[str, Any]:
    """Orders that pass check_order (a chain of nodes and edges), with anything in the free parts."""
    count = draw(st.integers(1, 4))
    released = draw(st.integers(1, count))
    ids = draw(st.lists(st.sampled_from(["a", "b", "c", "d"]), min_size=count, max_size=count))
    first = draw(st.integers(0, 2)) * 2
    nodes = []
    for i, node_id in enumerate(ids):
        n: dict[str, Any] = {
            "nodeId": node_id,
            "sequenceId": first + 2 * i,
            "released": i < released,
            "actions": draw(actions_like),
        }
        if draw(st.booleans()):
            n["nodePosition"] = {
                "x": draw(st.floats(-3, 3)),
                "y": draw(st.floats(-3, 3)),
                "mapId": "m",
                "theta": draw(st.floats(-10, 10)),
            }
        nodes.append(n)
    edges = [
        {
            "edgeId": f"e{i}",
            "sequenceId": a["sequenceId"] + 1,
            "startNodeId": a["nodeId"],
            "endNodeId": b["nodeId"],
            "released": b["released"],
            "actions": draw(actions_like),
        }
        for i, (a, b) in enumerate(itertools.pairwise(nodes))
    ]
    return {
        "orderId": draw(st.sampled_from(["o", "p"])),
        "orderUpdateId": draw(st.integers(0, 2)),
        "nodes": nodes,
        "edges": edges,
    }


@given(st.one_of(orders, json_values))
@example(  # JSON takes an integer no float holds
    {
        "orderId": "o",
        "orderUpdateId": 0,
        "nodes": [{"nodeId": "a", "sequenceId": 0, "released": True, "actions": [], "nodePosition": huge_position}],
        "edges": [],
    }
)
@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
def test_check_order_says_why_or_none_and_never_raises(doc: Any) -> None:
    why = check_order(doc)
    assert why is None or (isinstance(why, str) and why)
    if why is None:  # an accepted order is the shape the driver relies on
        assert doc["nodes"] and len(doc["edges"]) == len(doc["nodes"]) - 1
        assert all(isinstance(n["nodeId"], str) and isinstance(n["sequenceId"], int) for n in doc["nodes"])
        for n in doc["nodes"]:
            if "nodePosition" in n:
                pos = n["nodePosition"]
                assert all(math.isfinite(pos[k]) for k in ("x", "y", "theta", "allowedDeviationXY") if k in pos)
        for item in [*doc["nodes"], *doc["edges"]]:  # each action has the fields the state's actionStates need
            for a in item["actions"]:
                assert isinstance(a["actionId"], str) and a["actionId"] and isinstance(a["actionType"], str)


@given(
    st.lists(
        st.tuples(
            st.sampled_from(["order", "order", "instantActions", "state", "x/y"]),
            st.one_of(
                orders,
                well_formed_orders(),
                well_formed_orders(),
                json_values,
                st.fixed_dictionaries({"actions": json_values}),
                st.fixed_dictionaries(
                    {
                        "instantActions": st.lists(
                            st.dictionaries(
                                st.sampled_from(["actionId", "actionType", "actionParameters"]), json_values
                            ),
                            max_size=3,
                        )
                    }
                ),
            ),
        ),
        min_size=1,
        max_size=4,
    )
)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_the_egress_survives_any_message_and_keeps_valid_state(messages: list[tuple[str, Any]]) -> None:
    published: list[tuple[str, bytes]] = []

    async def robot(command: Command) -> CommandReply:  # a robot that does what it is told at once
        return CommandReply(id=command.id, status=CommandStatus.SUCCEEDED, message="done")

    async def run() -> None:
        enc = VDA5050Encoder(VDA5050EgressConfig(), emit=published.extend, send=robot)
        published.extend(
            enc.on_state(RobotState(robot_id="r", fleet="f", pose=Pose(), operational_state=OperationalState.IDLE))
        )
        for kind, doc in messages:
            with contextlib.suppress(ValueError):  # unusable: counted and answered by the egress
                await enc.handle(f"uagv/v2/f/r/{kind}", doc)
            for _ in range(5):  # let the driver and the actions run
                await asyncio.sleep(0)
        agv = enc.agvs[("f", "r")]
        # every instant action taken has ended (the robot answers at once): none is left RUNNING
        assert all(a["actionStatus"] in ("FINISHED", "FAILED") for a in agv.instant)
        for task in (agv.driver, *agv.tasks):  # nothing the messages did may have crashed a task
            if task is not None and task.done():
                assert task.exception() is None
        await enc.close()

    asyncio.run(run())
    for topic, payload in published:
        SCHEMAS.check("2.0.0", topic.rsplit("/", 1)[-1], json.loads(payload))


@given(json_values)
@settings(max_examples=300)
def test_any_factsheet_reads_as_actions_or_nothing(doc: Any) -> None:
    actions = agv_actions(doc)
    assert all(isinstance(k, str) and isinstance(v, set) for k, v in actions.items())
    assert derive_factsheet(doc)["vda"]["actions"] == ",".join(sorted(actions))


states = st.fixed_dictionaries(
    {},
    optional={
        "orderId": st.one_of(st.just("o"), json_values),
        "orderUpdateId": st.one_of(st.integers(0, 3), json_values),
        "lastNodeId": st.one_of(st.sampled_from(["a", "o-n1", "o-n3"]), json_values),
        "lastNodeSequenceId": st.one_of(st.integers(-2, 10), json_values),
        "nodeStates": st.one_of(st.just([]), json_values),
        "errors": json_values,
        "actionStates": json_values,
    },
)


@given(st.lists(states, min_size=1, max_size=6))
@settings(max_examples=300)
def test_an_order_run_reads_any_state_sequence(docs: list[dict[str, Any]]) -> None:
    """The ingest's order tracking: updates only ever release more, stitched at the base end."""
    run = OrderRun("o", [(f"o-n{i}", None) for i in range(5)], release_ahead=1, wait=True)
    sent = [run.body()]
    for doc in docs:
        update = run.progress(doc)
        run(doc)
        if update is not None:
            before = [n for n in sent[-1]["nodes"] if n["released"]][-1]
            assert update["nodes"][0]["nodeId"] == before["nodeId"]
            assert update["orderUpdateId"] == sent[-1]["orderUpdateId"] + 1
            sent.append(update)
    assert [n["sequenceId"] for n in sent[0]["nodes"]] == [0, 2, 4, 6, 8]


header_fields = st.one_of(st.sampled_from(["t1", "t2", "acme", "evil", ""]), st.none(), json_values)
headers = st.fixed_dictionaries(
    {},
    optional={
        "headerId": st.one_of(st.integers(-2, 6), st.booleans(), json_values),
        "timestamp": st.one_of(
            st.sampled_from(["2024-01-01T00:00:01Z", "2024-01-01T00:00:02.500Z", "2024-01-01T00:00:03+00:00"]),
            st.sampled_from(["2024-01-01T00:00:02", "yesterday", "2024-13-01T00:00:00Z"]),
            json_values,
        ),
        "serialNumber": header_fields,
        "manufacturer": header_fields,
    },
)


@given(st.one_of(headers, json_values))
@settings(max_examples=300)
def test_a_header_names_the_topics_agv_or_no_other(doc: Any) -> None:
    """Refused exactly when serialNumber or manufacturer is there, not empty, and not the topic's."""
    why = header_mismatch(doc, "acme", "t1")
    fields = doc if isinstance(doc, dict) else {}
    other = any(fields.get(k) not in (None, "", want) for k, want in (("serialNumber", "t1"), ("manufacturer", "acme")))
    assert (why is not None) == other


@given(st.lists(st.tuples(st.sampled_from(["state", "visualization"]), headers), max_size=12), st.data())
@settings(max_examples=300)
def test_only_newer_headers_are_admitted(messages: list[tuple[str, dict[str, Any]]], data: st.DataObject) -> None:
    """Per topic, an admitted header has a higher headerId or a later timestamp than the last admitted one;
    a repeat of the last is stale; after forget() anything is admitted."""
    order = HeaderOrder()
    last: dict[str, tuple[int, Any]] = {}
    for topic, doc in messages:
        if data.draw(st.booleans(), label="forget first"):
            order.forget("t1")
            last.clear()
        admitted = order.stale("t1", topic, doc) is None
        header_id, stamp = doc.get("headerId"), timestamp(doc.get("timestamp"))
        if not isinstance(header_id, int) or isinstance(header_id, bool):
            assert admitted
            continue
        before = last.get(topic)
        newer = before is None or header_id > before[0] or (None not in (stamp, before[1]) and stamp > before[1])
        assert admitted == newer
        if admitted:
            last[topic] = (header_id, stamp)
            assert order.stale("t1", topic, doc) is not None  # the same message again
