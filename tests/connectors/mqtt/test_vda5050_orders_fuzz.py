"""Whatever Command reaches a VDA 5050 AGV, what the master side publishes validates against the official schema.

A real gateway (the ``vda5050`` profile of the mqtt connector) on a real broker; the AGV is a client that
published one connection and one state and answers nothing. Hypothesis draws commands (poses anywhere,
routes, custom actions with any parameters, 2.0.0 and 2.1.0); each one is either refused before anything
is sent or published as an order or instantActions the schema of its version accepts, with the
instant action the spec names for it.
"""

from __future__ import annotations

import json
import time
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.mqtt.connector import MQTTConnector
from fleetmesh.gateway.testing import GatewayThread
from fleetmesh.schemas import CommandStatus
from fleetmesh.schemas.models import (
    Cancel,
    Command,
    Custom,
    Dock,
    FollowRoute,
    InitPosition,
    MoveTo,
    MoveToGoal,
    Pause,
    Pose,
    Resume,
    Waypoint,
)

from .test_vda5050 import config, vda_state

pytestmark = [pytest.mark.brokers("mosquitto"), pytest.mark.timeout(300)]

BASE = "uagv/v2/acme/t1"

finite = st.floats(allow_nan=False, allow_infinity=False)
texts = st.text(max_size=6)
ids = st.text(min_size=1, max_size=6)
poses = st.builds(Pose, x=finite, y=finite, theta=finite, frame_id=st.none() | ids)
params = st.dictionaries(
    texts, st.booleans() | finite | texts | st.lists(finite, max_size=2) | st.dictionaries(texts, finite, max_size=2)
)
actions = st.one_of(
    st.builds(MoveTo, pose=poses),
    st.builds(MoveToGoal, goal=ids),
    st.builds(
        FollowRoute,
        waypoints=st.lists(st.builds(Waypoint, node_id=st.none() | ids, pose=poses), min_size=1, max_size=6),
    ),
    st.builds(Custom, name=texts, params=params),
    st.builds(InitPosition, pose=poses, node_id=st.none() | ids),
    st.sampled_from([Pause(), Resume(), Cancel(), Dock()]),
)

SPEC_ACTION = {Pause: "startPause", Resume: "stopPause", Cancel: "cancelOrder", Dock: "startCharging"}
"""The instant action VDA 5050 (2.0.0 and 2.1.0, predefined actions) names for each fleetmesh action."""


@pytest.mark.parametrize("version", ["2.0.0", "2.1.0"])
def test_every_command_is_refused_or_published_as_a_message_the_schema_accepts(
    broker: Any, publisher: Any, vda_schemas: Any, version: str
) -> None:
    publisher.subscribe(f"{BASE}/#")
    extra = f'          version: "{version}"\n          release_ahead: 2\n          timeout: 0.05'
    gw = GatewayThread(config(broker.url, extra).replace("          timeout: 15\n", ""))
    try:
        publisher.publish(f"{BASE}/connection", {**vda_state(), "connectionState": "ONLINE"}, retain=True)
        deadline = time.monotonic() + 30
        handle = None
        while handle is None or handle.last_state is None:  # until the connector subscribed and took one
            assert time.monotonic() < deadline, "no state of t1"
            publisher.publish(f"{BASE}/state", vda_state(lastNodeId="n0"))
            time.sleep(0.2)
            handle = gw.gateway.contexts["vda"].robots.get(("agv", "t1"))
        connector = gw.gateway.contexts["vda"].connector
        assert isinstance(connector, MQTTConnector)
        seen = [0]

        def sent() -> list[Any]:
            """The order and instantActions messages published since the last call."""
            out = [m for m in publisher.messages(BASE) if m.topic.rsplit("/", 1)[-1] in ("order", "instantActions")]
            new, seen[0] = out[seen[0] :], len(out)
            return new

        sent()  # the factsheetRequest sent when t1 came online

        @given(actions)
        @example(Pause())
        @example(Resume())
        @example(Cancel())
        @example(Dock())
        @example(Custom(name="lift", params={"height": 0.5, "blockingType": "SOFT", "load": {"id": "x"}}))
        @example(Custom(name="lift", params={"blockingType": "BLOCK"}))
        @settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
        def check(action: Any) -> None:
            command = Command(id="c", robot_id="t1", fleet="agv", action=action)
            result = gw.call(connector.handle_command(handle, command))
            messages = sent()
            if result.status is CommandStatus.REJECTED:
                assert not messages, result.message  # one sent anyway would also show with the next example
                return
            until = time.monotonic() + 10
            while not messages and time.monotonic() < until:  # the broker hands our own message back
                time.sleep(0.01)
                messages = sent()
            assert result.status is CommandStatus.TIMEOUT, result.message  # sent; the AGV answers nothing
            assert len(messages) == 1
            topic, doc = messages[0].topic.rsplit("/", 1)[-1], json.loads(messages[0].payload)
            vda_schemas.check(version, topic, doc)
            assert doc["version"] == version and doc["serialNumber"] == "t1"
            if type(action) in SPEC_ACTION:
                assert [a["actionType"] for a in doc["actions"]] == [SPEC_ACTION[type(action)]]
            if isinstance(action, MoveTo | MoveToGoal | FollowRoute):
                assert topic == "order" and doc["nodes"][0]["nodeId"] == "n0"

        check()
    finally:
        gw.close()
