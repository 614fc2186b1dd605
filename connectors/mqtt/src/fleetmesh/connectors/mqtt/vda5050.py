"""The built-in VDA 5050 v2 profile (``profile: vda5050``): fleetmesh as the master control of AGVs.

Topics are ``<interface>/<major>/<manufacturer>/<serial>/<topic>``; the robot id
is the serial number; ``vda5050.version`` (2.0.0 or 2.1.0) goes into every
header. The profile is built from the connector's own parts:

* ``state`` becomes a subscription whose mapping (:data:`STATE_MAPPING`, in the
  shared mapping language) fills RobotState: ``operational_state`` is a
  ``first`` over the fields in order of precedence (eStop, FATAL errors,
  operating mode, paused, charging, driving, nodes left); the order's progress
  (``lastNodeId``, ``lastNodeSequenceId``, ``nodeStates``, ``edgeStates``,
  ``actionStates``, ``newBaseRequest``) goes into ``extra``. :func:`derive`
  adds the number of nodes left as ``$vda.nodes_left``.
* ``connection`` (retained; the AGV's last will says CONNECTIONBROKEN) becomes
  a presence subscription: ONLINE online, OFFLINE and CONNECTIONBROKEN offline.
  An AGV that comes online without a known factsheet is sent a
  ``factsheetRequest``.
* ``factsheet`` becomes the ``factsheet`` telemetry stream, and its
  ``agvActions`` decide which instant actions the AGV is sent: one it does
  not list is refused here, with the factsheet as the reason.
* ``visualization`` becomes the ``pose`` telemetry stream.
* Before any of that, :meth:`VDA5050Profile.admit` checks the header: one naming another AGV than the
  topic is refused (``header_mismatch``), and a state, factsheet or visualization not newer than the
  last admitted one of its AGV and topic (:class:`~.vda5050_common.HeaderOrder`) is dropped
  (``stale_header``); a connection ONLINE starts the AGV's order afresh (it may have restarted).
* Commands become ``instantActions`` (pause: startPause, resume: stopPause,
  cancel: cancelOrder, dock: startCharging, init_position: initPosition, a
  custom action: its name with ``params`` as actionParameters) or an
  ``order``: move_to, move_to_goal and follow_route become a route whose first
  node is where the AGV stands (its lastNodeId at its agvPosition), then one
  node per stop, joined by edges. With ``release_ahead`` only that many nodes
  are released at first (the rest is the horizon); as the AGV reports
  progress, order updates (same orderId, orderUpdateId + 1, stitched at the
  last released node) release more. Each message has a headerId counted per
  topic per AGV. The outcome is read from later state messages: the action's
  actionStatus (FINISHED succeeded, FAILED failed with its
  resultDescription), or for an order: its last node reached with no
  nodeStates left is succeeded; an error that references the order, another
  order, or an order ended elsewhere is failed.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import json
import uuid
from collections import defaultdict
from collections.abc import Callable, Mapping
from typing import Any

from fleetmesh.connectors.mqtt.client import MQTTClient
from fleetmesh.connectors.mqtt.config import MQTTConfig, SubscriptionConfig, VDA5050Config
from fleetmesh.connectors.mqtt.errors import MQTTError, NotConnectedError, PublishError
from fleetmesh.connectors.mqtt.routes import Admit, Refusal
from fleetmesh.connectors.mqtt.vda5050_common import HeaderIds, HeaderOrder, angle, header_mismatch, param_list
from fleetmesh.gateway.sdk import RobotHandle, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus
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
)

__all__ = ["FACTSHEET_TELEMETRY", "POSE_TELEMETRY", "STATE_MAPPING", "VDA5050Profile", "derive", "derive_factsheet"]

STATE_MAPPING: dict[str, Any] = {
    "pose.x": {"path": "agvPosition.x", "unit": "m", "optional": True},
    "pose.y": {"path": "agvPosition.y", "unit": "m", "optional": True},
    "pose.theta": {"path": "agvPosition.theta", "unit": "rad", "optional": True},
    "pose.frame_id": {"path": "agvPosition.mapId", "optional": True},
    "velocity.linear": {"path": "velocity.vx", "unit": "m/s", "optional": True},
    "velocity.lateral": {"path": "velocity.vy", "unit": "m/s", "optional": True},
    "velocity.angular": {"path": "velocity.omega", "unit": "rad/s", "optional": True},
    "battery.percent": {"path": "batteryState.batteryCharge", "unit": "percent"},
    "battery.voltage": {"path": "batteryState.batteryVoltage", "unit": "V", "optional": True},
    "battery.charging": {"path": "batteryState.charging", "type": "bool", "default": False},
    "operational_state": {
        "first": [
            {"when": {"path": "safetyState.eStop", "not_in": ["NONE"]}, "const": "emergency_stop"},
            {"when": {"path": "errors", "any": {"path": "errorLevel", "equals": "FATAL"}}, "const": "error"},
            {"when": {"path": "operatingMode", "in": ["MANUAL", "SERVICE", "TEACHIN"]}, "const": "manual"},
            {"when": {"path": "paused"}, "const": "paused"},
            {"when": {"path": "batteryState.charging"}, "const": "charging"},
            {"when": {"path": "driving"}, "const": "moving"},
            {"when": {"path": "nodeStates"}, "const": "waiting"},
            {"const": "idle"},
        ]
    },
    "errors": {
        "path": "errors",
        "default": [],
        "each": {
            "code": {"path": "errorType", "type": "str", "default": "unknown"},
            "severity": {"path": "errorLevel", "map": {"WARNING": "warning", "FATAL": "fatal"}, "default": "warning"},
            "message": {"path": "errorDescription", "type": "str", "default": ""},
        },
    },
    "task_id": {"first": [{"when": {"path": "orderId"}, "path": "orderId"}], "optional": True},
    "extra.operating_mode": {"path": "operatingMode"},
    "extra.driving": {"path": "driving", "type": "bool"},
    "extra.paused": {"path": "paused", "type": "bool", "default": False},
    "extra.order_update_id": {"path": "orderUpdateId", "optional": True},
    "extra.last_node_id": {"path": "lastNodeId", "optional": True},
    "extra.last_node_sequence_id": {"path": "lastNodeSequenceId", "optional": True},
    "extra.nodes_left": {"path": "$vda.nodes_left"},
    "extra.node_states": {
        "path": "nodeStates",
        "default": [],
        "each": {
            "node_id": {"path": "nodeId", "type": "str", "default": ""},
            "sequence_id": {"path": "sequenceId", "type": "int", "optional": True},
            "released": {"path": "released", "type": "bool", "default": True},
        },
    },
    "extra.edge_states": {
        "path": "edgeStates",
        "default": [],
        "each": {
            "edge_id": {"path": "edgeId", "type": "str", "default": ""},
            "sequence_id": {"path": "sequenceId", "type": "int", "optional": True},
            "released": {"path": "released", "type": "bool", "default": True},
        },
    },
    "extra.action_states": {
        "path": "actionStates",
        "default": [],
        "each": {
            "action_id": {"path": "actionId", "type": "str", "default": ""},
            "action_type": {"path": "actionType", "type": "str", "default": ""},
            "status": {"path": "actionStatus", "type": "str", "default": ""},
            "result": {"path": "resultDescription", "type": "str", "default": ""},
        },
    },
    "extra.new_base_request": {"path": "newBaseRequest", "type": "bool", "default": False},
    "extra.distance_since_last_node": {"path": "distanceSinceLastNode", "unit": "m", "optional": True},
    "extra.e_stop": {"path": "safetyState.eStop", "optional": True},
}
"""VDA 5050 v2 ``state`` to RobotState, in the shared mapping language."""

POSE_TELEMETRY: dict[str, dict[str, Any]] = {
    "pose": {
        "x": {"path": "agvPosition.x", "unit": "m", "optional": True},
        "y": {"path": "agvPosition.y", "unit": "m", "optional": True},
        "theta": {"path": "agvPosition.theta", "unit": "rad", "optional": True},
        "map_id": {"path": "agvPosition.mapId", "type": "str", "optional": True},
        "vx": {"path": "velocity.vx", "unit": "m/s", "optional": True},
        "vy": {"path": "velocity.vy", "unit": "m/s", "optional": True},
        "omega": {"path": "velocity.omega", "unit": "rad/s", "optional": True},
    }
}
"""VDA 5050 ``visualization`` to the ``pose`` telemetry stream."""

FACTSHEET_TELEMETRY: dict[str, dict[str, Any]] = {
    "factsheet": {
        "series_name": {"path": "typeSpecification.seriesName", "type": "str", "optional": True},
        "agv_kinematic": {"path": "typeSpecification.agvKinematic", "type": "str", "optional": True},
        "agv_class": {"path": "typeSpecification.agvClass", "type": "str", "optional": True},
        "speed_max": {"path": "physicalParameters.speedMax", "unit": "m/s", "optional": True},
        "length": {"path": "physicalParameters.length", "unit": "m", "optional": True},
        "width": {"path": "physicalParameters.width", "unit": "m", "optional": True},
        "actions": {"path": "$vda.actions", "type": "str"},
    }
}
"""VDA 5050 ``factsheet`` to the ``factsheet`` telemetry stream (``actions``: the agvActions, comma-separated)."""

CONNECTION_PRESENCE: dict[str, Any] = {
    "path": "connectionState",
    "map": {"ONLINE": "online", "OFFLINE": "offline", "CONNECTIONBROKEN": "offline"},
}
"""VDA 5050 ``connection`` to presence."""


_INSTANT: dict[type, tuple[str, str]] = {
    Pause: ("startPause", "HARD"),
    Resume: ("stopPause", "HARD"),
    Cancel: ("cancelOrder", "NONE"),
    Dock: ("startCharging", "HARD"),
    InitPosition: ("initPosition", "HARD"),
}


_BLOCKING = ("NONE", "SOFT", "HARD")


def _custom_action(action: Custom) -> tuple[str, str, dict[str, Any]]:
    """A custom action as VDA 5050 ``(actionType, blockingType, parameters)``: its ``params`` less
    ``blockingType`` (default NONE). ValueError for what the schema forbids (the AGV would refuse the whole
    message): an unnamed action, a blockingType other than NONE, SOFT or HARD, a parameter that is null."""
    if not action.name:
        raise ValueError("a VDA 5050 action needs a name (actionType)")
    blocking = action.params.get("blockingType", "NONE")
    if blocking not in _BLOCKING:
        shown = repr(blocking)[:40]
        raise ValueError(f"blockingType must be NONE, SOFT or HARD, not {shown}")
    params = {k: v for k, v in action.params.items() if k != "blockingType"}
    nulls = [k for k, v in params.items() if v is None]
    if nulls:
        raise ValueError(f"VDA 5050 action parameters cannot be null: {', '.join(repr(k)[:40] for k in nulls[:5])}")
    return action.name, blocking, params


def derive(doc: Any) -> dict[str, Any]:
    """Context variables for :data:`STATE_MAPPING`: ``vda.nodes_left``, the length of ``nodeStates``."""
    nodes = doc.get("nodeStates") if isinstance(doc, dict) else None
    return {"vda": {"nodes_left": len(nodes) if isinstance(nodes, list) else 0}}


def agv_actions(doc: Any) -> dict[str, set[str]]:
    """A factsheet's ``protocolFeatures.agvActions``: actionType to its scopes (INSTANT, NODE, EDGE)."""
    features = doc.get("protocolFeatures") if isinstance(doc, dict) else None
    listed = features.get("agvActions") if isinstance(features, dict) else None
    out: dict[str, set[str]] = {}
    for a in listed if isinstance(listed, list) else []:
        if isinstance(a, dict) and isinstance(a.get("actionType"), str):
            scopes = a.get("actionScopes")
            out.setdefault(a["actionType"], set()).update(
                str(x).upper() for x in (scopes if isinstance(scopes, list) else [])
            )
    return out


def derive_factsheet(doc: Any) -> dict[str, Any]:
    """Context variables for :data:`FACTSHEET_TELEMETRY`: ``vda.actions``, the agvActions' types."""
    return {"vda": {"actions": ",".join(sorted(agv_actions(doc)))}}


def _items(doc: Mapping[str, Any], key: str) -> list[Any]:
    """A list field of a state (anything else: none)."""
    value = doc.get(key)
    return value if isinstance(value, list) else []


def _references(error: Any, key: str, value: str) -> bool:
    refs = error.get("errorReferences") if isinstance(error, dict) else None
    return isinstance(refs, list) and any(
        isinstance(r, dict) and r.get("referenceKey") == key and str(r.get("referenceValue")) == value for r in refs
    )


def _error_text(error: dict[str, Any]) -> str:
    desc = error.get("errorDescription") or ""
    return f"{error.get('errorType', 'error')}: {desc}" if desc else str(error.get("errorType", "error"))


Outcome = tuple[CommandStatus, str] | None


class ActionWatch:
    """Follows one instant action through actionStates."""

    def __init__(self, action_id: str, action_type: str, wait: bool):
        self.action_id = action_id
        self.action_type = action_type
        self.wait = wait

    def __call__(self, doc: Mapping[str, Any]) -> Outcome:
        for err in _items(doc, "errors"):
            if _references(err, "actionId", self.action_id) and err.get("errorLevel") in ("WARNING", "FATAL"):
                return CommandStatus.FAILED, _error_text(err)
        for state in _items(doc, "actionStates"):
            if not isinstance(state, dict) or state.get("actionId") != self.action_id:
                continue
            status = state.get("actionStatus")
            result = state.get("resultDescription") or ""
            if status == "FINISHED":
                return CommandStatus.SUCCEEDED, result or f"{self.action_type} finished"
            if status == "FAILED":
                return CommandStatus.FAILED, result or f"{self.action_type} failed"
            if not self.wait:
                return CommandStatus.ACCEPTED, f"{self.action_type} {str(status).lower()}"
        return None


class OrderRun:
    """One order: its nodes and edges, what is released, and its outcome read from state messages.

    Node ``i`` has sequenceId ``2 i``, the edge from node ``i`` to ``i + 1`` has ``2 i + 1``.
    """

    def __init__(
        self, order_id: str, stops: list[tuple[str, dict[str, Any] | None]], release_ahead: int | None, wait: bool
    ):
        self.order_id = order_id
        self.update_id = 0
        self.nodes: list[dict[str, Any]] = []
        for i, (node_id, position) in enumerate(stops):
            node: dict[str, Any] = {"nodeId": node_id, "sequenceId": 2 * i, "released": True, "actions": []}
            if position is not None:
                node["nodePosition"] = position
            self.nodes.append(node)
        self.edges = [
            {
                "edgeId": f"{order_id}-e{i}",
                "sequenceId": 2 * i + 1,
                "startNodeId": a["nodeId"],
                "endNodeId": b["nodeId"],
                "released": True,
                "actions": [],
            }
            for i, (a, b) in enumerate(itertools.pairwise(self.nodes))
        ]
        last = len(self.nodes) - 1
        self.release_ahead = release_ahead
        self.base_end = last if release_ahead is None else min(last, release_ahead)
        self.wait = wait
        self.seen = False

    @property
    def goal(self) -> dict[str, Any]:
        """The last node."""
        return self.nodes[-1]

    def body(self, first: int = 0) -> dict[str, Any]:
        """The order's fields (no header) from node ``first`` on, released up to the base end."""
        nodes = [{**n, "released": i <= self.base_end} for i, n in enumerate(self.nodes) if i >= first]
        edges = [{**e, "released": i + 1 <= self.base_end} for i, e in enumerate(self.edges) if i >= first]
        return {"orderId": self.order_id, "orderUpdateId": self.update_id, "nodes": nodes, "edges": edges}

    def progress(self, doc: Mapping[str, Any]) -> dict[str, Any] | None:
        """The order update to send after this state (more of the horizon released), or None."""
        if self.release_ahead is None or self.base_end == len(self.nodes) - 1 or doc.get("orderId") != self.order_id:
            return None
        seq = doc.get("lastNodeSequenceId")
        if not isinstance(seq, int) or isinstance(seq, bool) or doc.get("orderUpdateId") != self.update_id:
            return None
        want = min(len(self.nodes) - 1, seq // 2 + self.release_ahead)
        if want <= self.base_end:
            return None
        stitch, self.base_end = self.base_end, want
        self.update_id += 1
        return self.body(stitch)

    def __call__(self, doc: Mapping[str, Any]) -> Outcome:
        for err in _items(doc, "errors"):
            if _references(err, "orderId", self.order_id):
                return CommandStatus.FAILED, _error_text(err)
        current = doc.get("orderId")
        if current != self.order_id:
            if self.seen:
                return CommandStatus.FAILED, f"order {self.order_id} was replaced by {current or 'no order'}"
            return None
        self.seen = True
        goal = self.goal
        if not doc.get("nodeStates"):
            if doc.get("lastNodeId") == goal["nodeId"] and doc.get("lastNodeSequenceId") == goal["sequenceId"]:
                return CommandStatus.SUCCEEDED, f"reached node {goal['nodeId']}"
            return CommandStatus.FAILED, f"order {self.order_id} ended before node {goal['nodeId']} was reached"
        if not self.wait:
            return CommandStatus.ACCEPTED, f"order {self.order_id} taken"
        return None


Watch = Callable[[Mapping[str, Any]], Outcome]


class VDA5050Profile:
    """Subscriptions, commands and their tracking for VDA 5050 v2 AGVs."""

    def __init__(self, config: MQTTConfig):
        self.cfg: VDA5050Config = config.vda5050
        self.connector_config = config
        self.client: MQTTClient | None = None
        self._ids = HeaderIds()
        self._order = HeaderOrder()
        self._manufacturers: dict[str, str] = {}
        self.factsheets: dict[str, dict[str, set[str]]] = {}
        self._max_nodes: dict[str, int] = {}
        self._asked: set[str] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._runs: dict[RobotHandle, OrderRun] = {}
        """The order of each AGV whose horizon is still being released."""
        self._watches: defaultdict[RobotHandle, list[tuple[Watch, asyncio.Future[tuple[CommandStatus, str]]]]] = (
            defaultdict(list)
        )

    # ------------------------------------------------------------------ topics

    def _filter(self, serial: str, topic: str) -> str:
        c = self.cfg
        return f"{c.interface_name}/{c.major_version}/{c.manufacturer or '+'}/{serial}/{topic}"

    def topic(self, serial: str, topic: str) -> str:
        """The topic of one AGV's ``topic`` (order, instantActions, ...)."""
        c = self.cfg
        manufacturer = c.manufacturer or self._manufacturers.get(serial)
        if manufacturer is None:
            raise ValueError(f"the manufacturer of {serial} is not known yet; set vda5050.manufacturer")
        return f"{c.interface_name}/{c.major_version}/{manufacturer}/{serial}/{topic}"

    def subscriptions(self) -> list[tuple[SubscriptionConfig, str]]:
        """The subscriptions as ordinary subscription configs, each with its kind (state, connection,
        factsheet, visualization)."""
        state: dict[str, Any] = {**STATE_MAPPING, **(self.cfg.state.root if self.cfg.state else {})}
        out = []
        level = {"topic_level": 3}
        for serial in self.cfg.serials or ["+"]:
            out.append(
                (
                    SubscriptionConfig.model_validate(
                        {
                            "topic": self._filter(serial, "state"),
                            "qos": self.cfg.qos,
                            "robot_id": level,
                            "state": state,
                            "telemetry": self.cfg.telemetry,
                            "replace": True,
                        }
                    ),
                    "state",
                )
            )
            out.append(
                (
                    SubscriptionConfig.model_validate(
                        {
                            "topic": self._filter(serial, "connection"),
                            "qos": 1,
                            "robot_id": level,
                            "presence": CONNECTION_PRESENCE,
                        }
                    ),
                    "connection",
                )
            )
            out.append(
                (
                    SubscriptionConfig.model_validate(
                        {
                            "topic": self._filter(serial, "factsheet"),
                            "qos": 1,
                            "robot_id": level,
                            "telemetry": FACTSHEET_TELEMETRY,
                        }
                    ),
                    "factsheet",
                )
            )
            if self.cfg.visualization:
                out.append(
                    (
                        SubscriptionConfig.model_validate(
                            {
                                "topic": self._filter(serial, "visualization"),
                                "qos": 0,
                                "robot_id": level,
                                "telemetry": POSE_TELEMETRY,
                            }
                        ),
                        "visualization",
                    )
                )
        return out

    # ------------------------------------------------------------------ hooks

    def admitter(self, kind: str) -> Admit:
        """The :meth:`admit` hook of one kind of subscription (state, connection, factsheet, visualization)."""
        return functools.partial(self.admit, kind)

    def admit(self, kind: str, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> Refusal | None:
        """Before any message, in this order:

        * a header naming another serial number or manufacturer than the topic is refused
          (``header_mismatch``, on the connector: it is nobody's message);
        * without ``vda5050.manufacturer``, the first manufacturer (topic level 2) seen for a serial number
          is the AGV's; a message of that serial number under another is refused (``manufacturer``), so it
          can neither change the AGV's state nor redirect its commands;
        * a state, factsheet or visualization whose header is not newer than the last admitted one of that
          AGV and topic is refused (``stale_header``, on the AGV; :class:`HeaderOrder`). A connection message is
          never stale (the last will carries the header of when the AGV connected); one that says ONLINE
          makes the AGV's next messages admitted whatever their header (it may have restarted).
        """
        levels = ctx.get("topic")
        if not isinstance(levels, list) or len(levels) < 4:
            return None
        if (why := header_mismatch(doc, levels[2], levels[3])) is not None:
            return Refusal("header_mismatch", why)
        if self.cfg.manufacturer is None:
            known = self._manufacturers.setdefault(robot.robot_id, levels[2])
            if levels[2] != known:
                return Refusal("manufacturer", f"{robot.robot_id} is {known}'s AGV, not {levels[2][:100]}'s")
        if kind == "connection":
            if isinstance(doc, dict) and doc.get("connectionState") == "ONLINE":
                self._order.forget(robot.robot_id)
            return None
        if (why := self._order.stale(robot.robot_id, kind, doc)) is not None:
            return Refusal("stale_header", why, own=True)
        return None

    def on_connection(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> None:
        """After a connection message: ask an AGV that came online for its factsheet, once."""
        serial = robot.robot_id
        online = isinstance(doc, dict) and doc.get("connectionState") == "ONLINE"
        if not online:
            self._asked.discard(serial)
            return
        if self.cfg.request_factsheet and serial not in self.factsheets and serial not in self._asked:
            self._asked.add(serial)
            try:
                message = self.instant_action(serial, "factsheetRequest", f"fm-{uuid.uuid4().hex[:12]}", "NONE")
                self._send(self.topic(serial, "instantActions"), message)
            except ValueError:
                self._asked.discard(serial)

    def on_factsheet(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> None:
        """After a factsheet: what the AGV can do decides which of our actions it is sent."""
        if not isinstance(doc, dict):
            return
        self.factsheets[robot.robot_id] = agv_actions(doc)
        limits = doc.get("protocolLimits")
        lens = limits.get("maxArrayLens") if isinstance(limits, dict) else None
        nodes = lens.get("order.nodes") if isinstance(lens, dict) else None
        if isinstance(nodes, int) and not isinstance(nodes, bool) and nodes > 0:
            self._max_nodes[robot.robot_id] = nodes
        else:
            self._max_nodes.pop(robot.robot_id, None)

    def on_state(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> None:
        """After a state message: release more of an order, settle the commands it decides."""
        if not isinstance(doc, dict):
            return
        self._release(robot, doc)
        watches = self._watches.get(robot)
        if not watches:
            return
        for entry in list(watches):
            check, fut = entry
            if fut.done():
                watches.remove(entry)
                continue
            try:
                outcome = check(doc)
            except Exception as exc:  # a malformed state must not wedge the command
                outcome = CommandStatus.FAILED, f"unreadable state: {type(exc).__name__}: {exc}"
            if outcome is not None:
                fut.set_result(outcome)
                watches.remove(entry)

    def _release(self, robot: RobotHandle, doc: Mapping[str, Any]) -> None:
        """Send the order update this state calls for (also after a reply of 'accepted')."""
        run = self._runs.get(robot)
        if run is None:
            return
        if run.base_end == len(run.nodes) - 1 or (doc.get("orderId") != run.order_id and run.seen):
            del self._runs[robot]  # all released, or the order is over
            return
        try:
            update = run.progress(doc)
            if update is not None:
                self._send(self.topic(robot.robot_id, "order"), {**self.header(robot.robot_id, "order"), **update})
        except Exception as exc:  # a malformed state must not stop the connector
            robot.reject("mapping", f"order update of {run.order_id}: {type(exc).__name__}: {exc}", counted=True)

    def _send(self, topic: str, message: dict[str, Any]) -> None:
        """Publish from a callback (an order update, a factsheetRequest); a failure is logged."""
        client = self.client
        if client is None:
            return

        async def send() -> None:
            try:
                await client.publish(topic, json.dumps(message, separators=(",", ":")), self.cfg.qos)
            except MQTTError as exc:
                client.log.warning("cannot publish %s: %s", topic, exc)

        task = asyncio.ensure_future(send())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------ messages

    def header(self, serial: str, topic: str) -> dict[str, Any]:
        """The VDA 5050 header, with the next headerId of this topic of this AGV."""
        return self._ids.header(
            (serial, topic), self.cfg.version, self.cfg.manufacturer or self._manufacturers.get(serial, ""), serial
        )

    def instant_action(
        self, serial: str, action_type: str, action_id: str, blocking: str, parameters: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """An ``instantActions`` message with one action."""
        actions = [
            {
                "actionType": action_type,
                "actionId": action_id,
                "blockingType": blocking,
                "actionParameters": param_list(parameters or {}),
            }
        ]
        doc = {**self.header(serial, "instantActions"), "actions": actions}
        if self.cfg.instant_actions_key == "both":
            doc["instantActions"] = actions
        return doc

    def _position(self, robot: RobotHandle, pose: Pose) -> dict[str, Any]:
        last = robot.last_state.pose if robot.last_state is not None else None
        map_id = pose.frame_id or self.cfg.map_id or (last.frame_id if last is not None else None)
        if not map_id:
            raise ValueError("a pose needs a mapId: give pose.frame_id or set vda5050.map_id")
        pos: dict[str, Any] = {"x": pose.x, "y": pose.y, "theta": angle(pose.theta), "mapId": map_id}
        if self.cfg.allowed_deviation_xy is not None:
            pos["allowedDeviationXY"] = self.cfg.allowed_deviation_xy
        if self.cfg.allowed_deviation_theta is not None:
            pos["allowedDeviationTheta"] = self.cfg.allowed_deviation_theta
        return pos

    def route(self, robot: RobotHandle, action: MoveTo | MoveToGoal | FollowRoute, order_id: str) -> OrderRun:
        """The order of a move: the AGV's own position first, then one node per stop."""
        state = robot.last_state
        if state is None or state.pose is None:
            raise ValueError(f"the position of {robot.robot_id} is not known yet (no state with agvPosition)")
        here = state.pose
        start_id = str(state.extra.get("last_node_id") or f"{order_id}-start")
        start = {"x": here.x, "y": here.y, "theta": angle(here.theta), "mapId": here.frame_id or self.cfg.map_id or ""}
        if self.cfg.allowed_deviation_xy is not None:
            start["allowedDeviationXY"] = self.cfg.allowed_deviation_xy
        stops: list[tuple[str, dict[str, Any] | None]] = [(start_id, start)]
        if isinstance(action, MoveTo):
            stops.append((f"{order_id}-goal", self._position(robot, action.pose)))
        elif isinstance(action, MoveToGoal):
            stops.append((action.goal, None))
        else:
            for i, w in enumerate(action.waypoints):
                stops.append(
                    (w.node_id or f"{order_id}-n{i + 1}", self._position(robot, w.pose) if w.pose is not None else None)
                )
        limit = self._max_nodes.get(robot.robot_id)
        if limit is not None and self.cfg.release_ahead is None and len(stops) > limit:
            raise ValueError(
                f"the route has {len(stops)} nodes; {robot.robot_id}'s factsheet allows {limit} "
                "(set vda5050.release_ahead to send it in parts)"
            )
        return OrderRun(order_id, stops, self.cfg.release_ahead, self.cfg.wait_for_completion)

    def _refusal(self, serial: str, action_type: str) -> str | None:
        """Why the AGV's factsheet says it cannot take this instant action (None: it can, or no factsheet)."""
        actions = self.factsheets.get(serial)
        if not actions:
            return None
        scopes = actions.get(action_type)
        if scopes is None:
            return f"{serial}'s factsheet does not list {action_type!r} (it lists {', '.join(sorted(actions))})"
        if scopes and "INSTANT" not in scopes:
            return f"{serial}'s factsheet does not allow {action_type!r} as an instant action"
        return None

    # ------------------------------------------------------------------ commands

    async def handle_command(self, client: MQTTClient, robot: RobotHandle, command: Command) -> CommandReply:
        """Send a command as an instant action or an order and wait for the AGV's verdict."""
        action = command.action
        serial = robot.robot_id
        self.client = client
        watch: Watch
        try:
            if isinstance(action, MoveTo | MoveToGoal | FollowRoute):
                run = self.route(robot, action, f"fm-{uuid.uuid4().hex[:12]}")
                topic, message = self.topic(serial, "order"), {**self.header(serial, "order"), **run.body()}
                watch = run
                self._runs[robot] = run
            elif type(action) in _INSTANT or isinstance(action, Custom):
                params: dict[str, Any] = {}
                if isinstance(action, Custom):
                    action_type, blocking, params = _custom_action(action)
                else:
                    action_type, blocking = _INSTANT[type(action)]
                    if isinstance(action, InitPosition):
                        pos = self._position(robot, action.pose)
                        params = {
                            "x": pos["x"],
                            "y": pos["y"],
                            "theta": pos["theta"],
                            "mapId": pos["mapId"],
                            "lastNodeId": action.node_id or "",
                        }
                why = self._refusal(serial, action_type)
                if why is not None:
                    return reply(command, CommandStatus.REJECTED, why)
                action_id = f"fm-{uuid.uuid4().hex[:12]}"
                topic = self.topic(serial, "instantActions")
                message = self.instant_action(serial, action_type, action_id, blocking, params)
                watch = ActionWatch(action_id, action_type, self.cfg.wait_for_completion)
            else:
                return reply(command, CommandStatus.REJECTED, f"VDA 5050 has no equivalent of {action.type!r}")
        except ValueError as exc:
            return reply(command, CommandStatus.REJECTED, str(exc))
        fut: asyncio.Future[tuple[CommandStatus, str]] = asyncio.get_running_loop().create_future()
        entry = (watch, fut)
        self._watches[robot].append(entry)
        try:
            try:
                await client.publish(topic, json.dumps(message, separators=(",", ":")), self.cfg.qos)
            except NotConnectedError as exc:
                return reply(command, CommandStatus.UNREACHABLE, f"broker unreachable: {exc}")
            except PublishError as exc:
                return reply(command, CommandStatus.FAILED, str(exc))
            try:
                async with asyncio.timeout(self.cfg.timeout):
                    status, text = await fut
            except TimeoutError:
                return reply(command, CommandStatus.TIMEOUT, f"no outcome from {serial} within {self.cfg.timeout:g} s")
            return reply(command, status, text)
        finally:
            watches = self._watches.get(robot)
            if watches and entry in watches:
                watches.remove(entry)
