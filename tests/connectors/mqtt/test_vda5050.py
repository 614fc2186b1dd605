"""The VDA 5050 profile end to end: a real broker, crafted AGV messages and the AGV simulator."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import signal
from typing import Any

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, OperationalState, RobotState, Severity
from fleetmesh.schemas.models import (
    Cancel,
    Custom,
    Dock,
    FollowRoute,
    InitPosition,
    MoveTo,
    MoveToGoal,
    Pause,
    Pose,
    Resume,
    Teleop,
    Waypoint,
)


def config(broker_url: str, extra: str = "") -> str:
    return f"""
    gateway: {{command_timeout: 20}}
    connectors:
      - type: mqtt
        name: vda
        fleet: agv
        vendor: acme
        broker: {broker_url}
        offline_after: 1
        backoff: {{initial: 0.1, maximum: 0.5}}
        profile: vda5050
        vda5050:
          manufacturer: acme
          timeout: 15
{extra}
    """


_HEADER_IDS = itertools.count(1)


def vda_state(**over: Any) -> dict[str, Any]:
    """A state of t1 with the next headerId (an AGV counts them up per topic; a repeated one is stale)."""
    doc: dict[str, Any] = {
        "headerId": next(_HEADER_IDS),
        "timestamp": "2024-01-01T00:00:00.000Z",
        "version": "2.0.0",
        "manufacturer": "acme",
        "serialNumber": "t1",
        "orderId": "",
        "orderUpdateId": 0,
        "lastNodeId": "",
        "lastNodeSequenceId": 0,
        "driving": False,
        "paused": False,
        "operatingMode": "AUTOMATIC",
        "nodeStates": [],
        "edgeStates": [],
        "agvPosition": {"x": 1.5, "y": -2.25, "theta": math.pi / 2, "mapId": "hall-3", "positionInitialized": True},
        "velocity": {"vx": 0.0, "vy": 0.0, "omega": 0.0},
        "actionStates": [],
        "errors": [],
        "loads": [],
        "information": [],
        "batteryState": {"batteryCharge": 76.5, "batteryVoltage": 48.2, "charging": False},
        "safetyState": {"eStop": "NONE", "fieldViolation": False},
    }
    doc.update(over)
    return doc


STATE = "uagv/v2/acme/t1/state"


async def test_states_are_normalized(broker: Any, publisher: Any, record: Any) -> None:
    async with running_gateway(config(broker.url)) as gw, consumer_bus(gw) as bus:
        states = record(bus, keys.state("agv", "t1"))
        await asyncio.sleep(0.3)  # the connector subscribes once connected

        async def publish_and_get(**over: Any) -> RobotState:
            n = len(states.messages)
            publisher.publish(STATE, vda_state(**over), qos=1)
            await wait_until(lambda: len(states.messages) > n, message="a state on the bus")
            return RobotState.model_validate(states.last())

        s = await publish_and_get()
        assert s.vendor == "acme" and s.robot_id == "t1" and s.fleet == "agv"
        assert s.pose is not None and (s.pose.x, s.pose.y, s.pose.frame_id) == (1.5, -2.25, "hall-3")
        assert s.pose.theta == pytest.approx(math.pi / 2)
        assert s.battery is not None and (s.battery.percent, s.battery.voltage, s.battery.charging) == (
            76.5,
            48.2,
            False,
        )
        assert s.operational_state is OperationalState.IDLE and s.task_id is None and s.errors == []
        assert s.extra["operating_mode"] == "AUTOMATIC"

        s = await publish_and_get(
            driving=True,
            velocity={"vx": 0.8, "vy": 0.1, "omega": -0.2},
            orderId="o-7",
            nodeStates=[{"nodeId": "n1", "sequenceId": 0, "released": True}],
        )
        assert s.operational_state is OperationalState.MOVING and s.task_id == "o-7"
        assert s.velocity is not None and (s.velocity.linear, s.velocity.lateral, s.velocity.angular) == (
            0.8,
            0.1,
            -0.2,
        )
        assert s.extra["nodes_left"] == 1

        s = await publish_and_get(driving=True, paused=True)
        assert s.operational_state is OperationalState.PAUSED

        s = await publish_and_get(batteryState={"batteryCharge": 12.0, "charging": True})
        assert s.operational_state is OperationalState.CHARGING
        assert s.battery is not None and s.battery.charging is True and s.battery.voltage is None

        s = await publish_and_get(
            errors=[
                {"errorType": "lowBattery", "errorLevel": "WARNING", "errorDescription": "battery below 15 %"},
                {"errorType": "laserFault", "errorLevel": "FATAL"},
            ]
        )
        assert [(e.code, e.severity, e.message) for e in s.errors] == [
            ("lowBattery", Severity.WARNING, "battery below 15 %"),
            ("laserFault", Severity.FATAL, ""),
        ]
        assert s.operational_state is OperationalState.ERROR

        s = await publish_and_get(safetyState={"eStop": "MANUAL", "fieldViolation": False})
        assert s.operational_state is OperationalState.EMERGENCY_STOP
        s = await publish_and_get(operatingMode="MANUAL")
        assert s.operational_state is OperationalState.MANUAL

        # A state without the mandatory batteryState is rejected and counted; the next good one passes.
        counters = gw.stats.robot("vda", "agv", "t1")
        publisher.publish(STATE, vda_state(batteryState=None), qos=1)
        await wait_until(lambda: counters.rejected["mapping"] == 1, message="a mapping rejection")
        assert "batteryState.batteryCharge" in (counters.last_error or "")
        s = await publish_and_get(agvPosition={"x": 0, "y": 0, "theta": -3.0, "mapId": "m"})
        assert s.pose is not None and s.pose.theta == -3.0


async def test_presence_follows_connection_messages_and_the_last_will(
    broker: Any, publisher: Any, spawn: Any, record: Any
) -> None:
    # Listed serials: t1 (crafted messages) and agv-1 (the simulator); agv-2 runs but is not ours.
    extra = "          serials: [t1, agv-1]"
    async with running_gateway(config(broker.url, extra)) as gw, consumer_bus(gw) as bus:
        presence = record(bus, "fleetmesh/robot/agv/*/presence")
        await asyncio.sleep(0.3)
        conn = "uagv/v2/acme/t1/connection"

        def last(robot: str) -> Any:
            return presence.last(f"/{robot}/presence")

        publisher.publish(conn, {"headerId": 0, "connectionState": "ONLINE"}, retain=True)
        await wait_until(lambda: (last("t1") or {}).get("status") == "online", message="t1 online")
        publisher.publish(conn, {"headerId": 1, "connectionState": "OFFLINE"}, retain=True)
        await wait_until(lambda: (last("t1") or {}).get("status") == "offline", message="t1 offline")
        assert "OFFLINE" in last("t1")["reason"]

        agv = spawn("vda5050_agv.py", "--broker", broker.url, "--count", "2", "--rate", "5")
        await wait_until(lambda: (last("agv-1") or {}).get("status") == "online", message="agv-1 online")
        await wait_until(
            lambda: gw.contexts["vda"].robots[("agv", "agv-1")].last_state is not None,
            timeout=60,
            message="agv-1 state",
        )
        agv.send_signal(signal.SIGKILL)  # no clean OFFLINE: the broker publishes the last will
        agv.wait()
        await wait_until(
            lambda: (last("agv-1") or {}).get("status") == "offline",
            timeout=60,
            message="agv-1 offline by its last will",
        )
        assert "CONNECTIONBROKEN" in last("agv-1")["reason"]
        assert ("agv", "agv-2") not in gw.contexts["vda"].robots
        state = (await FleetClient(bus).states())[keys.state("agv", "agv-1")]
        assert state.operational_state is OperationalState.OFFLINE


async def test_commands_reach_the_agv_and_its_state_decides_the_reply(
    broker: Any, publisher: Any, spawn: Any, record: Any, vda_schemas: Any
) -> None:
    spawn("vda5050_agv.py", "--broker", broker.url, "--rate", "5", "--speed", "4")
    publisher.subscribe("uagv/v2/acme/agv-1/#")
    async with running_gateway(config(broker.url)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        handle = await wait_until(lambda: gw.contexts["vda"].robots.get(("agv", "agv-1")), message="agv-1")
        await wait_until(lambda: handle.online and handle.last_state is not None, message="agv-1 state")

        r = await client.send("agv", "agv-1", Pause())
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "startPause finished")
        assert handle.last_state.operational_state is OperationalState.PAUSED
        r = await client.send("agv", "agv-1", Resume())
        assert r.status is CommandStatus.SUCCEEDED

        r = await client.send("agv", "agv-1", MoveTo(pose=Pose(x=3.0, y=2.0, theta=1.0)))
        assert r.status is CommandStatus.SUCCEEDED, r.message
        assert r.message.startswith("reached node fm-")
        pose = handle.last_state.pose
        assert (pose.x, pose.y, pose.theta, pose.frame_id) == (3.0, 2.0, 1.0, "warehouse")

        r = await client.send("agv", "agv-1", MoveToGoal(goal="B"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "reached node B")
        r = await client.send("agv", "agv-1", MoveToGoal(goal="nowhere"))
        assert r.status is CommandStatus.FAILED and "noRouteError" in r.message

        # Cancelling a running order: the cancel succeeds, the order fails.
        move = asyncio.create_task(client.send("agv", "agv-1", MoveTo(pose=Pose(x=-40.0, y=0.0))))
        await wait_until(
            lambda: handle.last_state.operational_state is OperationalState.MOVING, timeout=60, message="driving"
        )
        r = await client.send("agv", "agv-1", Cancel())
        assert r.status is CommandStatus.SUCCEEDED
        r = await move
        assert r.status is CommandStatus.FAILED and "ended before node" in r.message

        r = await client.send("agv", "agv-1", Cancel())  # nothing left to cancel: the AGV says FAILED
        assert r.status is CommandStatus.FAILED and "noOrderToCancel" in r.message
        # The AGV's factsheet (asked for when it came online) does not list liftUp: refused before sending.
        r = await client.send("agv", "agv-1", Custom(name="liftUp", params={"height": 0.2}))
        assert r.status is CommandStatus.REJECTED and "factsheet does not list 'liftUp'" in r.message
        r = await client.send("agv", "agv-1", Teleop(linear=0.5))
        assert r.status is CommandStatus.REJECTED and "no equivalent" in r.message
        r = await client.send("agv", "agv-1", Dock())
        assert r.status is CommandStatus.SUCCEEDED
        await wait_until(
            lambda: handle.last_state.operational_state is OperationalState.CHARGING, timeout=60, message="charging"
        )

    # What went over the wire: headerIds count up per topic, the order has one positioned node.
    sent = [json.loads(m.payload) for m in publisher.messages("uagv/v2/acme/agv-1/instantActions")]
    assert [m["headerId"] for m in sent] == [0, 1, 2, 3, 4, 5]
    assert [a["actionType"] for m in sent for a in m["actions"]] == [
        "factsheetRequest",
        "startPause",
        "stopPause",
        "cancelOrder",
        "cancelOrder",
        "startCharging",
    ]
    orders = [json.loads(m.payload) for m in publisher.messages("uagv/v2/acme/agv-1/order")]
    assert [m["headerId"] for m in orders] == [0, 1, 2, 3]
    first = orders[0]
    assert first["orderUpdateId"] == 0 and first["serialNumber"] == "agv-1" and first["manufacturer"] == "acme"
    # The first node is where the AGV stands, the second the goal, joined by one edge.
    assert [n["sequenceId"] for n in first["nodes"]] == [0, 2] and first["edges"][0]["sequenceId"] == 1
    assert first["nodes"][1]["nodePosition"] == {
        "x": 3.0,
        "y": 2.0,
        "theta": 1.0,
        "mapId": "warehouse",
        "allowedDeviationXY": 0.5,
    }
    assert orders[1]["nodes"][-1]["nodeId"] == "B" and "nodePosition" not in orders[1]["nodes"][-1]
    assert orders[1]["nodes"][0]["nodeId"] == first["nodes"][-1]["nodeId"]  # it stood on the last goal
    assert len({o["orderId"] for o in orders}) == 4
    # Every message the ingest sent validates against the official 2.0.0 schema.
    assert (
        vda_schemas.check_messages(
            "2.0.0",
            publisher.messages("uagv/v2/acme/agv-1/order") + publisher.messages("uagv/v2/acme/agv-1/instantActions"),
        )
        == 10
    )


async def test_custom_actions_outside_the_schema_are_refused_before_they_reach_the_agv(
    broker: Any, publisher: Any, vda_schemas: Any
) -> None:
    """A custom action's ``blockingType`` was sent as any text (``str(params["blockingType"])``) and a null
    parameter as is: instantActions the official schema forbids (an AGV refuses the whole message), and the
    command waited out its timeout. Now such a command is rejected at once, saying why, and nothing is sent."""
    extra = "          request_factsheet: false"
    publisher.subscribe("uagv/v2/acme/t1/instantActions")
    async with running_gateway(config(broker.url, extra)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await asyncio.sleep(0.3)  # the connector subscribes once connected
        publisher.publish(STATE, vda_state(), qos=1)
        handle = await wait_until(lambda: gw.contexts["vda"].robots.get(("agv", "t1")), message="t1")
        await wait_until(lambda: handle.online, message="t1 online")
        refused = {
            "FOO": ("beep", {"blockingType": "FOO"}, "blockingType must be NONE, SOFT or HARD, not 'FOO'"),
            "lower": ("beep", {"blockingType": "soft"}, "blockingType must be NONE, SOFT or HARD, not 'soft'"),
            "number": ("beep", {"blockingType": 1}, "blockingType must be NONE, SOFT or HARD, not 1"),
            "null": ("beep", {"volume": None}, "VDA 5050 action parameters cannot be null: 'volume'"),
            "unnamed": ("", {}, "a VDA 5050 action needs a name (actionType)"),
        }
        for case, (name, params, why) in refused.items():
            r = await client.send("agv", "t1", Custom(name=name, params=params))
            assert (r.status, r.message) == (CommandStatus.REJECTED, why), case
        assert publisher.messages("uagv/v2/acme/t1/instantActions") == []
        beep = asyncio.create_task(
            client.send("agv", "t1", Custom(name="beep", params={"blockingType": "SOFT", "volume": 3}))
        )
        await wait_until(lambda: publisher.messages("uagv/v2/acme/t1/instantActions"), message="the beep")
        [sent] = publisher.messages("uagv/v2/acme/t1/instantActions")
        [action] = json.loads(sent.payload)["actions"]
        done = {"actionId": action["actionId"], "actionType": "beep", "actionStatus": "FINISHED"}
        publisher.publish(STATE, vda_state(actionStates=[done]), qos=1)
        r = await beep
        assert r.status is CommandStatus.SUCCEEDED, r.message
    assert (action["actionType"], action["blockingType"]) == ("beep", "SOFT")
    assert action["actionParameters"] == [{"key": "volume", "value": 3}]
    assert vda_schemas.check_messages("2.0.0", [sent]) == 1


async def test_version_2_1_routes_and_init_position(broker: Any, publisher: Any, spawn: Any, vda_schemas: Any) -> None:
    """With version 2.1.0 configured, a route, an initPosition and a pause go out as 2.1.0 messages."""
    spawn("vda5050_agv.py", "--broker", broker.url, "--rate", "5", "--speed", "5")
    publisher.subscribe("uagv/v2/acme/agv-1/#")
    extra = '          version: "2.1.0"\n          release_ahead: 1'
    async with running_gateway(config(broker.url, extra)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        handle = await wait_until(lambda: gw.contexts["vda"].robots.get(("agv", "agv-1")), message="agv-1")
        await wait_until(lambda: handle.online and handle.last_state is not None, message="agv-1 state")
        r = await client.send(
            "agv", "agv-1", InitPosition(pose=Pose(x=1.0, y=1.0, frame_id="warehouse"), node_id="home")
        )
        assert r.status is CommandStatus.SUCCEEDED, r.message
        await wait_until(lambda: handle.last_state.extra["last_node_id"] == "home", message="localised")
        route = FollowRoute(
            waypoints=[
                Waypoint(pose=Pose(x=3.0, y=1.0)),
                Waypoint(node_id="B"),
                Waypoint(pose=Pose(x=0.0, y=0.0, theta=1.0)),
            ]
        )
        r = await client.send("agv", "agv-1", route)
        assert r.status is CommandStatus.SUCCEEDED, r.message
        assert handle.last_state.pose is not None and (handle.last_state.pose.x, handle.last_state.pose.y) == (0, 0)
        r = await client.send("agv", "agv-1", Pause())
        assert r.status is CommandStatus.SUCCEEDED
    orders = [json.loads(m.payload) for m in publisher.messages("uagv/v2/acme/agv-1/order")]
    # release_ahead 1: the start and one stop released, then one more per update, each stitched at the base end.
    assert [o["orderUpdateId"] for o in orders] == [0, 1, 2]
    assert orders[0]["nodes"][0]["nodeId"] == "home" and [n["nodeId"] for n in orders[1]["nodes"]][1] == "B"
    sent = publisher.messages("uagv/v2/acme/agv-1/order") + publisher.messages("uagv/v2/acme/agv-1/instantActions")
    assert vda_schemas.check_messages("2.1.0", sent) == len(sent) >= 6
    assert {json.loads(m.payload)["version"] for m in sent} == {"2.1.0"}


async def test_the_horizon_is_released_after_an_accepted_reply(broker: Any, publisher: Any, spawn: Any) -> None:
    """wait_for_completion false: the reply comes once the AGV has the order; its updates keep coming."""
    spawn("vda5050_agv.py", "--broker", broker.url, "--rate", "5", "--speed", "5")
    publisher.subscribe("uagv/v2/acme/agv-1/order")
    extra = "          release_ahead: 1\n          wait_for_completion: false"
    async with running_gateway(config(broker.url, extra)) as gw, consumer_bus(gw) as bus:
        handle = await wait_until(lambda: gw.contexts["vda"].robots.get(("agv", "agv-1")), message="agv-1")
        await wait_until(lambda: handle.online and handle.last_state is not None, message="agv-1 state")
        route = FollowRoute(waypoints=[Waypoint(node_id=f"w{i}", pose=Pose(x=float(i), y=1.0)) for i in range(4)])
        r = await FleetClient(bus).send("agv", "agv-1", route)
        assert r.status is CommandStatus.ACCEPTED, r.message
        await wait_until(
            lambda: handle.last_state.extra.get("last_node_id") == "w3" and handle.last_state.extra["nodes_left"] == 0,
            timeout=60,
            message="w3 reached",
        )
    orders = [json.loads(m.payload) for m in publisher.messages("uagv/v2/acme/agv-1/order")]
    assert [o["orderUpdateId"] for o in orders] == [0, 1, 2, 3]  # one more node released per update


async def test_another_manufacturers_agv_with_the_same_serial_number_cannot_take_its_place(
    broker: Any, publisher: Any
) -> None:
    """Without vda5050.manufacturer the manufacturer is learned from the topic. The first one seen for a
    serial number keeps it: messages of that serial number under another manufacturer are refused
    (counted under manufacturer), so they neither change the AGV's state nor redirect its commands. Before,
    the last message's manufacturer won: a state or connection message published as evil/t1 moved t1 on
    the bus and sent its next commands to uagv/v2/evil/t1."""
    text = config(broker.url).replace("          manufacturer: acme\n", "").replace("timeout: 15", "timeout: 1")
    publisher.subscribe("uagv/v2/+/t1/instantActions")
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(
            lambda: publisher.publish(STATE, vda_state()) or gw.contexts["vda"].robots.get(("agv", "t1")),
            timeout=60,
            interval=0.2,
            message="t1 seen",
        )
        handle = gw.contexts["vda"].robots[("agv", "t1")]
        await wait_until(lambda: handle.last_state is not None, message="t1's state")
        spoofed = vda_state(manufacturer="evil", agvPosition={"x": 99.0, "y": 0.0, "theta": 0.0, "mapId": "hall-3"})
        publisher.publish("uagv/v2/evil/t1/state", spoofed)
        publisher.publish("uagv/v2/evil/t1/connection", {"connectionState": "ONLINE", "manufacturer": "evil"})
        connector = gw.stats.connectors["vda"]
        await wait_until(lambda: connector.rejected["manufacturer"] >= 2, message="both refused")
        state = handle.last_state
        assert state is not None and state.pose is not None and state.pose.x == 1.5
        r = await client.send("agv", "t1", Pause())
        assert r.status is CommandStatus.TIMEOUT  # nobody answers here; where it went is the point
        await wait_until(lambda: publisher.messages("uagv/v2/acme/t1/instantActions"), message="the pause sent")
        assert not publisher.messages("uagv/v2/evil/t1/instantActions")
        sent = json.loads(publisher.messages("uagv/v2/acme/t1/instantActions")[-1].payload)
        assert sent["manufacturer"] == "acme" and sent["actions"][0]["actionType"] == "startPause"


async def t1_online(gw: Any, publisher: Any) -> Any:
    """t1's handle once its connection said ONLINE (published until the connector, subscribing, has it)."""

    def online() -> bool:
        publisher.publish("uagv/v2/acme/t1/connection", {"connectionState": "ONLINE"})
        handle = gw.contexts["vda"].robots.get(("agv", "t1"))
        return handle is not None and handle.online

    await wait_until(online, timeout=60, interval=0.2, message="t1 online")
    return gw.contexts["vda"].robots[("agv", "t1")]


def poses(states: Any) -> list[float]:
    """The x of each state on the bus with a pose, repeats (a presence change re-sends the state) once."""
    xs = [s["pose"]["x"] for s in states.json() if s.get("pose")]
    return [x for i, x in enumerate(xs) if i == 0 or xs[i - 1] != x]


def at(x: float) -> dict[str, Any]:
    """An agvPosition at (x, 0)."""
    return {"x": x, "y": 0.0, "theta": 0.0, "mapId": "hall-3"}


async def test_a_header_naming_another_agv_than_its_topic_is_refused(broker: Any, publisher: Any, record: Any) -> None:
    """The header's serialNumber and manufacturer were not read: a state on t1's topic whose header said t2
    (or the other way round) moved t1. Now a header naming another AGV than its topic is refused on any
    topic, counted under header_mismatch (on the connector: it is no AGV's own message); an absent or
    empty field names no other AGV and is tolerated; nothing else of t1 is lost."""
    async with running_gateway(config(broker.url)) as gw, consumer_bus(gw) as bus:
        states = record(bus, keys.state("agv", "t1"))
        handle = await t1_online(gw, publisher)
        publisher.publish(STATE, vda_state(agvPosition=at(1.0)))
        await wait_until(lambda: handle.last_state is not None, message="t1's state")
        publisher.publish(STATE, vda_state(serialNumber="t2", agvPosition=at(99.0)))  # t1's topic, t2's header
        publisher.publish("uagv/v2/acme/t2/state", vda_state(agvPosition=at(99.0)))  # t2's topic, t1's header
        publisher.publish(STATE, vda_state(manufacturer="evil", agvPosition=at(99.0)))
        publisher.publish(STATE, vda_state(serialNumber=7, agvPosition=at(99.0)))
        conn = {"headerId": 5, "serialNumber": "t2", "connectionState": "OFFLINE"}
        publisher.publish("uagv/v2/acme/t1/connection", conn)
        connector = gw.stats.connectors["vda"]
        await wait_until(lambda: connector.rejected["header_mismatch"] == 5, timeout=20, message="all five refused")
        assert "the header's serialNumber 't2' is not the topic's 't1'" in (connector.last_error or "")
        publisher.publish(STATE, vda_state(serialNumber="", manufacturer="", agvPosition=at(2.0)))
        await wait_until(lambda: handle.last_state.pose.x == 2.0, message="t1's next state, empty header fields")
        assert handle.online and not any(handle.counters.rejected.values())
        assert poses(states) == [1.0, 2.0]
        t2 = gw.contexts["vda"].robots.get(("agv", "t2"))
        assert t2 is None or t2.last_state is None


async def test_stale_and_replayed_states_are_dropped_and_a_restarted_agv_is_followed(
    broker: Any, publisher: Any, record: Any
) -> None:
    """headerId and timestamp were ignored: a delayed or replayed state (an older headerId) was applied over
    a newer one. Now a state whose headerId is not above the last admitted one of that AGV and topic, and
    whose timestamp is not later either, is dropped and counted on the AGV (stale_header). An AGV that restarted
    counts from 0 again: its later timestamp admits it; one whose clock also went back is admitted after
    its connection says ONLINE."""

    def state(header_id: int, second: int, x: float) -> dict[str, Any]:
        return vda_state(headerId=header_id, timestamp=f"2024-01-01T00:00:{second:02d}.000Z", agvPosition=at(x))

    async with running_gateway(config(broker.url, "          request_factsheet: false")) as gw, consumer_bus(gw) as bus:
        states = record(bus, keys.state("agv", "t1"))
        handle = await t1_online(gw, publisher)
        counters = gw.stats.robot("vda", "agv", "t1")

        async def applied(x: float) -> None:
            await wait_until(lambda: handle.last_state is not None and handle.last_state.pose.x == x, message=f"{x}")

        publisher.publish(STATE, state(10, 10, 10.0))
        publisher.publish(STATE, state(8, 8, 8.0))  # delayed: an older headerId and timestamp
        publisher.publish(STATE, state(10, 10, 10.5))  # replayed: the same header again
        publisher.publish(STATE, state(11, 11, 11.0))
        await applied(11.0)
        assert counters.rejected["stale_header"] == 2
        assert "headerId 10 is not above 10" in (counters.last_error or "")
        # A restart: headerId 0 again, the clock later.
        publisher.publish(STATE, state(0, 20, 20.0))
        await applied(20.0)
        publisher.publish(STATE, state(1, 21, 21.0))
        await applied(21.0)
        # A restart with the clock gone back: stale until the AGV's connection says ONLINE.
        publisher.publish(STATE, state(0, 5, 5.0))
        await wait_until(lambda: counters.rejected["stale_header"] == 3, timeout=20, message="held back")
        conn = "uagv/v2/acme/t1/connection"
        publisher.publish(conn, {"headerId": 0, "timestamp": "2024-01-01T00:00:05Z", "connectionState": "OFFLINE"})
        await wait_until(lambda: not handle.online, message="t1 offline")
        publisher.publish(conn, {"headerId": 1, "timestamp": "2024-01-01T00:00:05Z", "connectionState": "ONLINE"})
        await wait_until(lambda: handle.online, message="t1 online again")
        publisher.publish(STATE, state(1, 6, 6.0))
        await applied(6.0)
        assert poses(states) == [10.0, 11.0, 20.0, 21.0, 6.0]
        assert counters.rejected["stale_header"] == 3
