"""The built-in VDA 5050 v2 profile (``profile: vda5050``).

Topics are ``<interface>/<major>/<manufacturer>/<serial>/<topic>``; the robot id
is the serial number. The profile is built from the connector's own parts:

* ``state`` becomes a subscription whose mapping (:data:`STATE_MAPPING`, in the
  shared mapping language) fills RobotState; ``operational_state`` is a
  ``first`` over the fields in order of precedence (eStop, FATAL errors,
  operating mode, paused, charging, driving, nodes left). :func:`derive` adds
  the one thing the language cannot say, the number of nodes left, as
  ``$vda.nodes_left``.
* ``connection`` (retained; the AGV's last will says CONNECTIONBROKEN) becomes
  a presence subscription: ONLINE online, OFFLINE and CONNECTIONBROKEN offline.
* Commands become ``instantActions`` (pause: startPause, resume: stopPause,
  cancel: cancelOrder, dock: startCharging, a custom action: its name with
  ``params`` as actionParameters) or a one-node ``order`` (move_to with a
  nodePosition, move_to_goal with the goal as nodeId). Each message has a
  headerId counted per topic per AGV. The outcome is read from later state
  messages: the action's actionStatus (FINISHED succeeded, FAILED failed with
  its resultDescription), or for an order: node reached with no nodeStates
  left is succeeded; an error that references the order, another order, or an
  order ended elsewhere is failed.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import uuid
from collections import defaultdict
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from typing import Any

from fleetmesh.connectors.mqtt.client import MQTTClient
from fleetmesh.connectors.mqtt.config import MQTTConfig, SubscriptionConfig, VDA5050Config
from fleetmesh.connectors.mqtt.errors import NotConnectedError, PublishError
from fleetmesh.gateway.connector import RobotHandle, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import Cancel, Custom, Dock, MoveTo, MoveToGoal, Pause, Resume

__all__ = ["STATE_MAPPING", "VDA5050Profile", "derive"]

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
    "operational_state": {"first": [
        {"when": {"path": "safetyState.eStop", "not_in": ["NONE"]}, "const": "emergency_stop"},
        {"when": {"path": "errors", "any": {"path": "errorLevel", "equals": "FATAL"}}, "const": "error"},
        {"when": {"path": "operatingMode", "in": ["MANUAL", "SERVICE", "TEACHIN"]}, "const": "manual"},
        {"when": {"path": "paused"}, "const": "paused"},
        {"when": {"path": "batteryState.charging"}, "const": "charging"},
        {"when": {"path": "driving"}, "const": "moving"},
        {"when": {"path": "nodeStates"}, "const": "waiting"},
        {"const": "idle"},
    ]},
    "errors": {"path": "errors", "default": [], "each": {
        "code": {"path": "errorType", "type": "str", "default": "unknown"},
        "severity": {"path": "errorLevel", "map": {"WARNING": "warning", "FATAL": "fatal"}, "default": "warning"},
        "message": {"path": "errorDescription", "type": "str", "default": ""},
    }},
    "task_id": {"first": [{"when": {"path": "orderId"}, "path": "orderId"}], "optional": True},
    "extra.operating_mode": {"path": "operatingMode"},
    "extra.driving": {"path": "driving", "type": "bool"},
    "extra.paused": {"path": "paused", "type": "bool", "default": False},
    "extra.order_update_id": {"path": "orderUpdateId", "optional": True},
    "extra.last_node_id": {"path": "lastNodeId", "optional": True},
    "extra.nodes_left": {"path": "$vda.nodes_left"},
    "extra.action_states": {"path": "actionStates", "default": []},
    "extra.e_stop": {"path": "safetyState.eStop", "optional": True},
}
"""VDA 5050 v2 ``state`` to RobotState, in the shared mapping language."""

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
}


def derive(doc: Any) -> dict[str, Any]:
    """Context variables for :data:`STATE_MAPPING`: ``vda.nodes_left``, the length of ``nodeStates``."""
    nodes = doc.get("nodeStates") if isinstance(doc, dict) else None
    return {"vda": {"nodes_left": len(nodes) if isinstance(nodes, list) else 0}}


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _references(error: Any, key: str, value: str) -> bool:
    refs = error.get("errorReferences") if isinstance(error, dict) else None
    return isinstance(refs, list) and any(
        isinstance(r, dict) and r.get("referenceKey") == key and str(r.get("referenceValue")) == value for r in refs)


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
        for err in doc.get("errors") or []:
            if _references(err, "actionId", self.action_id) and err.get("errorLevel") in ("WARNING", "FATAL"):
                return CommandStatus.FAILED, _error_text(err)
        for state in doc.get("actionStates") or []:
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


class OrderWatch:
    """Follows a one-node order until its node is reached (or it fails)."""

    def __init__(self, order_id: str, node_id: str, wait: bool):
        self.order_id = order_id
        self.node_id = node_id
        self.wait = wait
        self.seen = False

    def __call__(self, doc: Mapping[str, Any]) -> Outcome:
        for err in doc.get("errors") or []:
            if _references(err, "orderId", self.order_id):
                return CommandStatus.FAILED, _error_text(err)
        current = doc.get("orderId")
        if current != self.order_id:
            if self.seen:
                return CommandStatus.FAILED, f"order {self.order_id} was replaced by {current or 'no order'}"
            return None
        self.seen = True
        if not doc.get("nodeStates"):
            if doc.get("lastNodeId") == self.node_id:
                return CommandStatus.SUCCEEDED, f"reached node {self.node_id}"
            return CommandStatus.FAILED, f"order {self.order_id} ended before node {self.node_id} was reached"
        if not self.wait:
            return CommandStatus.ACCEPTED, f"order {self.order_id} taken"
        return None


class VDA5050Profile:
    """Subscriptions, commands and their tracking for VDA 5050 v2 AGVs."""

    def __init__(self, config: MQTTConfig):
        self.cfg: VDA5050Config = config.vda5050
        self.connector_config = config
        self._header_ids: defaultdict[tuple[str, str], itertools.count[int]] = defaultdict(itertools.count)
        self._manufacturers: dict[str, str] = {}
        self._watches: defaultdict[RobotHandle, list[tuple[Callable[[Mapping[str, Any]], Outcome],
                                                           asyncio.Future[tuple[CommandStatus, str]]]]] = \
            defaultdict(list)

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

    def subscriptions(self) -> list[SubscriptionConfig]:
        """The state and connection subscriptions, as ordinary subscription configs."""
        state: dict[str, Any] = {**STATE_MAPPING, **(self.cfg.state.root if self.cfg.state else {})}
        out = []
        for serial in self.cfg.serials or ["+"]:
            out.append(SubscriptionConfig.model_validate({
                "topic": self._filter(serial, "state"), "qos": self.cfg.qos, "robot_id": {"topic_level": 3},
                "state": state, "telemetry": self.cfg.telemetry, "replace": True}))
            out.append(SubscriptionConfig.model_validate({
                "topic": self._filter(serial, "connection"), "qos": 1, "robot_id": {"topic_level": 3},
                "presence": CONNECTION_PRESENCE}))
        return out

    # ------------------------------------------------------------------ hooks

    def seen(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> None:
        """After a connection message: remember the AGV's manufacturer."""
        levels = ctx.get("topic")
        if isinstance(levels, list) and len(levels) > 2:
            self._manufacturers[robot.robot_id] = levels[2]

    def on_state(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any]) -> None:
        """After a state message: remember the manufacturer and settle the commands it decides."""
        self.seen(robot, doc, ctx)
        watches = self._watches.get(robot)
        if not watches or not isinstance(doc, dict):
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

    # ------------------------------------------------------------------ messages

    def header(self, serial: str, topic: str) -> dict[str, Any]:
        """The VDA 5050 header, with the next headerId of this topic of this AGV."""
        return {
            "headerId": next(self._header_ids[(serial, topic)]),
            "timestamp": _now(),
            "version": self.cfg.version,
            "manufacturer": self.cfg.manufacturer or self._manufacturers.get(serial, ""),
            "serialNumber": serial,
        }

    def instant_action(self, serial: str, action_type: str, action_id: str, blocking: str,
                       parameters: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """An ``instantActions`` message with one action."""
        params = [{"key": k, "value": v} for k, v in (parameters or {}).items()]
        return {**self.header(serial, "instantActions"), "actions": [
            {"actionType": action_type, "actionId": action_id, "blockingType": blocking,
             "actionParameters": params}]}

    def order(self, serial: str, order_id: str, node_id: str, position: dict[str, Any] | None) -> dict[str, Any]:
        """A one-node ``order`` (orderUpdateId 0)."""
        node: dict[str, Any] = {"nodeId": node_id, "sequenceId": 0, "released": True, "actions": []}
        if position is not None:
            node["nodePosition"] = position
        return {**self.header(serial, "order"), "orderId": order_id, "orderUpdateId": 0, "nodes": [node],
                "edges": []}

    def _position(self, robot: RobotHandle, action: MoveTo) -> dict[str, Any]:
        pose = action.pose
        last = robot.last_state.pose if robot.last_state is not None else None
        map_id = pose.frame_id or self.cfg.map_id or (last.frame_id if last is not None else None)
        if not map_id:
            raise ValueError("move_to needs a mapId: give pose.frame_id or set vda5050.map_id")
        pos: dict[str, Any] = {"x": pose.x, "y": pose.y, "theta": pose.theta, "mapId": map_id}
        if self.cfg.allowed_deviation_xy is not None:
            pos["allowedDeviationXY"] = self.cfg.allowed_deviation_xy
        if self.cfg.allowed_deviation_theta is not None:
            pos["allowedDeviationTheta"] = self.cfg.allowed_deviation_theta
        return pos

    # ------------------------------------------------------------------ commands

    async def handle_command(self, client: MQTTClient, robot: RobotHandle, command: Command) -> CommandReply:
        """Send a command as an instant action or an order and wait for the AGV's verdict."""
        action = command.action
        serial = robot.robot_id
        wait = self.cfg.wait_for_completion
        try:
            if isinstance(action, MoveTo | MoveToGoal):
                order_id = f"fm-{uuid.uuid4().hex[:12]}"
                if isinstance(action, MoveTo):
                    node_id, position = f"{order_id}-goal", self._position(robot, action)
                else:
                    node_id, position = action.goal, None
                topic, message = self.topic(serial, "order"), self.order(serial, order_id, node_id, position)
                watch: Callable[[Mapping[str, Any]], Outcome] = OrderWatch(order_id, node_id, wait)
            elif type(action) in _INSTANT or isinstance(action, Custom):
                if isinstance(action, Custom):
                    action_type, blocking = action.name, str(action.params.get("blockingType", "NONE"))
                    params = {k: v for k, v in action.params.items() if k != "blockingType"}
                else:
                    (action_type, blocking), params = _INSTANT[type(action)], {}
                action_id = f"fm-{uuid.uuid4().hex[:12]}"
                topic = self.topic(serial, "instantActions")
                message = self.instant_action(serial, action_type, action_id, blocking, params)
                watch = ActionWatch(action_id, action_type, wait)
            else:
                return reply(command, CommandStatus.REJECTED,
                             f"VDA 5050 has no equivalent of {action.type!r}")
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
                status, text = await asyncio.wait_for(fut, self.cfg.timeout)
            except TimeoutError:
                return reply(command, CommandStatus.TIMEOUT, f"no outcome from {serial} within {self.cfg.timeout:g} s")
            return reply(command, status, text)
        finally:
            watches = self._watches.get(robot)
            if watches and entry in watches:
                watches.remove(entry)
