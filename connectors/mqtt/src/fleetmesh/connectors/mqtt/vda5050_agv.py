"""Any robot as a VDA 5050 v2 AGV (the ``vda5050`` format of the ``mqtt`` egress).

Each robot a platform may read is one AGV, ``<interface>/<major>/<manufacturer>/<serial>``
(manufacturer: the fleet unless set; serial: the robot id):

* ``state``, on every RobotState and on every change of the order: the
  robot's pose, velocity, battery, errors, ``driving`` (moving) and ``paused``
  as the robot reports them, with the order's progress kept here:
  ``orderId``, ``orderUpdateId``, ``lastNodeId``, ``lastNodeSequenceId``,
  ``nodeStates``, ``edgeStates``, ``actionStates`` (the order's and the
  instant actions') and the errors of rejected or failed orders.
* ``visualization`` on every RobotState with a pose; ``connection`` (retained)
  ONLINE / OFFLINE from presence, CONNECTIONBROKEN as the last will of a
  connection of the robot's own; ``factsheet`` (retained) generated from the
  config and from what the robot's connector can do.
* ``order``: checked by the spec's rules (a malformed order: validationError;
  a lower orderUpdateId than the current one, or an update or a new order
  that does not start at the end of the current base: orderUpdateError; a new
  order whose first node is not where the robot is, or a node it cannot
  find: noRouteError) and then driven node by node through the robot's own
  connector: a ``move_to`` per released node (its nodePosition, or the pose
  ``vda5050.nodes`` gives its nodeId, or else a ``move_to_goal`` to the
  nodeId), waiting for each to finish before the next; the horizon waits for
  an order update. Node and edge actions run as commands of their own.
* ``instantActions`` (under ``actions``, or ``instantActions`` as
  vda-5050-lib 1.x sends them): startPause / stopPause (pause / resume),
  cancelOrder (cancel; noOrderToCancel when there is none), startCharging
  (dock), initPosition (init_position), stateRequest, factsheetRequest, and
  any other actionType as a custom action with its actionParameters.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import uuid
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator

from fleetmesh.connectors.mqtt.commands import encode_payload
from fleetmesh.connectors.mqtt.vda5050_common import (
    HeaderIds,
    action_params,
    angle,
    error,
    header_mismatch,
    instant_actions,
    one_level,
)
from fleetmesh.gateway.sdk import StrictModel
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    OperationalState,
    Presence,
    PresenceStatus,
    RobotState,
)
from fleetmesh.schemas.models import Pose

__all__ = ["AGV", "FactsheetConfig", "VDA5050EgressConfig", "VDA5050Encoder", "check_order"]

Row = tuple[str, bytes]


class FactsheetConfig(StrictModel):
    """What the generated factsheet says about every robot (VDA 5050 typeSpecification and physicalParameters)."""

    series_name: str | None = Field(None, description="seriesName (default: the robot's model, else its vendor).")
    agv_kinematic: Literal["DIFF", "OMNI", "THREEWHEEL"] = Field("DIFF", description="agvKinematic.")
    agv_class: Literal["FORKLIFT", "CONVEYOR", "TUGGER", "CARRIER"] = Field("CARRIER", description="agvClass.")
    max_load_mass: float = Field(0.0, ge=0, description="maxLoadMass, kg.")
    speed_max: float = Field(1.0, gt=0, description="speedMax, m/s.")
    acceleration_max: float = Field(0.5, gt=0, description="accelerationMax, m/s².")
    deceleration_max: float = Field(0.5, gt=0, description="decelerationMax, m/s².")
    height_min: float = Field(0.2, ge=0, description="heightMin, m.")
    height_max: float = Field(0.5, gt=0, description="heightMax, m.")
    width: float = Field(0.6, gt=0, description="width, m.")
    length: float = Field(0.9, gt=0, description="length, m.")
    max_order_nodes: int = Field(1000, ge=2, le=1000, description="maxArrayLens order.nodes (and edges + 1).")
    max_actions: int = Field(
        20,
        ge=1,
        le=1000,
        description="maxArrayLens node.actions, edge.actions and instantActions: the most actions of one node, "
        "one edge or one instantActions message; more are refused (validationError).",
    )
    max_id_length: int = Field(
        256,
        ge=8,
        le=65536,
        description="maxStringLens idLen: the longest orderId, nodeId, edgeId, actionId, actionType or mapId "
        "taken (each is sent back in every state); a longer one is refused (validationError).",
    )
    max_order_actions: int = Field(
        100,
        ge=1,
        le=10000,
        description="The most actions of one order, its updates included (each is in every state's "
        "actionStates); an order or update beyond it is refused (validationError).",
    )
    min_state_interval: float = Field(0.1, gt=0, description="timing.minStateInterval, s.")


class VDA5050EgressConfig(StrictModel):
    """How robots look as VDA 5050 AGVs."""

    interface_name: str = Field("uagv", description="First topic level.")
    major_version: str = Field("v2", description="Second topic level.")
    version: Literal["2.0.0", "2.1.0"] = Field("2.0.0", description="Protocol version in every header.")
    manufacturer: str | None = Field(None, description="Manufacturer of every robot (default: its fleet).")
    action_states: int = Field(20, ge=0, le=1000, description="Finished instant actions kept in state, per robot.")
    map_id: str = Field("map", description="mapId of a robot whose pose names no frame.")
    frame: Literal["own", "site"] = Field(
        "own",
        description="own: agvPosition is the robot's own pose; site: its site pose (mapId = the site, see "
        "docs/site.md), and no agvPosition while the robot is not registered. Order nodes whose mapId is a site "
        "are driven in the robot's own frame by the gateway either way.",
    )
    deviation_xy: float = Field(
        0.5,
        gt=0,
        description="How far (m) the robot may be from the first node of a "
        "new order when the node gives no allowedDeviationXY.",
    )
    nodes: dict[str, Pose] = Field(
        default_factory=dict, description="Poses of nodes that orders name without a nodePosition."
    )
    unknown_nodes: Literal["goal", "reject"] = Field(
        "goal",
        description="A node with no nodePosition and not in 'nodes': goal: a move_to_goal to its nodeId "
        "(the robot's own named goals); reject: the order is refused with noRouteError.",
    )
    arrival_timeout: float = Field(
        300.0,
        gt=0,
        description="Seconds a robot whose connector only accepts a move (MiR missions, ARCL goals) has "
        "to report standing at the node before the node fails.",
    )
    placed_timeout: float = Field(
        5.0,
        gt=0,
        description="Seconds initPosition waits, after the robot accepted it, for a state at the new "
        "position before it reports FINISHED anyway.",
    )
    visualization: bool = Field(True, description="Publish a visualization message with every pose.")
    connection_will: bool = Field(
        True, description="Give every robot an MQTT connection of its own whose last will is CONNECTIONBROKEN."
    )
    factsheet: FactsheetConfig = Field(default_factory=FactsheetConfig, description="The generated factsheet.")

    @field_validator("interface_name", "major_version", "manufacturer")
    @classmethod
    def _level(cls, value: str | None) -> str | None:
        return one_level(value)


_INSTANT = {
    "startPause": "pause",
    "stopPause": "resume",
    "cancelOrder": "cancel",
    "startCharging": "dock",
    "initPosition": "init_position",
}
"""VDA 5050 instant actions that are fleetmesh actions."""

_NOT_DRIVABLE = (
    OperationalState.EMERGENCY_STOP,
    OperationalState.MANUAL,
    OperationalState.ERROR,
    OperationalState.OFFLINE,
)
"""States in which an order is refused (orderError), as the spec's AGVs do."""

_LOCAL = ("stateRequest", "factsheetRequest")
"""Instant actions the egress answers itself."""

MAX_ERRORS = 20
"""The most errors of the egress's own (refused orders and actions) a state carries: the newest are kept, so
a master control repeating a refused message cannot grow every state without bound."""

_ORDER_ERRORS = ("validationError", "orderUpdateError", "noRouteError", "orderError")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


_OPTIONAL_NUMBERS = ("theta", "allowedDeviationXY", "allowedDeviationTheta")


def _finite(value: Any) -> bool:
    """A number that is finite as a float (an integer of 400 digits is not: no float holds it)."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _action_problem(actions: list[Any]) -> str | None:
    """Why a node's or an edge's actions are malformed (the schema's required fields), or None."""
    for a in actions:
        if not isinstance(a, dict) or not isinstance(a.get("actionId"), str) or not a["actionId"]:
            return "an action needs an actionId (text)"
        if not isinstance(a.get("actionType"), str) or a.get("blockingType", "NONE") not in ("NONE", "SOFT", "HARD"):
            return f"action {a['actionId'][:100]!r} needs an actionType and a blockingType NONE, SOFT or HARD"
    return None


def _order_ids(doc: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The texts of an order (checked by :func:`check_order`) that every state sends back, by field."""
    out = [("orderId", doc["orderId"])]
    for item in [*doc["nodes"], *doc["edges"]]:
        out += [("nodeId", item["nodeId"])] if "nodeId" in item else [("edgeId", item["edgeId"])]
        pos = item.get("nodePosition")
        if isinstance(pos, dict):
            out.append(("mapId", pos["mapId"]))
        out += [(k, a[k]) for a in item["actions"] for k in ("actionId", "actionType")]
    return out


def check_order(doc: Any) -> str | None:
    """Why an order is malformed (the spec's validationError), or None."""
    if not isinstance(doc, dict):
        return "the order is not an object"
    if not isinstance(doc.get("orderId"), str) or not doc["orderId"]:
        return "orderId missing"
    if not _is_int(doc.get("orderUpdateId")) or doc["orderUpdateId"] < 0:
        return "orderUpdateId missing or negative"
    nodes, edges = doc.get("nodes"), doc.get("edges")
    if not isinstance(nodes, list) or not nodes or not isinstance(edges, list):
        return "an order needs nodes (at least one) and edges"
    if len(edges) != len(nodes) - 1:
        return f"{len(nodes)} nodes need {len(nodes) - 1} edges, not {len(edges)}"
    released = True
    for i, n in enumerate(nodes):
        if not isinstance(n, dict) or not isinstance(n.get("nodeId"), str) or not _is_int(n.get("sequenceId")):
            return f"node {i} needs a nodeId and a sequenceId"
        if not isinstance(n.get("released"), bool) or not isinstance(n.get("actions"), list):
            return f"node {n['nodeId']} needs released and actions"
        if (why := _action_problem(n["actions"])) is not None:
            return f"node {n['nodeId']}: {why}"
        if n["released"] and not released:
            return f"node {n['nodeId']} is released after the horizon began"
        released = n["released"]
        if i and n["sequenceId"] != nodes[i - 1]["sequenceId"] + 2:
            return f"node {n['nodeId']}: sequenceIds of nodes go up by 2"
        pos = n.get("nodePosition")
        if pos is not None and not (
            isinstance(pos, dict) and all(_finite(pos.get(k)) for k in ("x", "y")) and isinstance(pos.get("mapId"), str)
        ):
            return f"node {n['nodeId']}: nodePosition needs finite x, y and a mapId"
        if pos is not None and not all(_finite(pos[k]) for k in _OPTIONAL_NUMBERS if k in pos):
            return f"node {n['nodeId']}: {', '.join(_OPTIONAL_NUMBERS)} must be finite numbers"
    if not nodes[0]["released"]:
        return "the first node must be released"
    for i, e in enumerate(edges):
        a, b = nodes[i], nodes[i + 1]
        if not isinstance(e, dict) or not isinstance(e.get("edgeId"), str) or not isinstance(e.get("actions"), list):
            return f"edge {i} needs an edgeId and actions"
        if (e.get("startNodeId"), e.get("endNodeId"), e.get("sequenceId")) != (
            a["nodeId"],
            b["nodeId"],
            a["sequenceId"] + 1,
        ):
            return f"edge {e['edgeId']} must join {a['nodeId']} and {b['nodeId']} with sequenceId {a['sequenceId'] + 1}"
        if e.get("released") is not b["released"]:
            return f"edge {e['edgeId']} must be released exactly when its end node is"
        if (why := _action_problem(e["actions"])) is not None:
            return f"edge {e['edgeId']}: {why}"
    return None


class AGV:
    """One robot's order state as a VDA 5050 AGV."""

    def __init__(self, fleet: str, robot_id: str, manufacturer: str, keep: int):
        self.fleet = fleet
        self.robot_id = robot_id
        self.manufacturer = manufacturer
        self.last: RobotState | None = None
        self.order_id = ""
        self.order_update_id = 0
        self.last_node_id = ""
        self.last_node_seq = 0
        self.nodes: list[dict[str, Any]] = []
        """Nodes not reached yet, base then horizon."""
        self.edges: list[dict[str, Any]] = []
        """Edges not traversed yet."""
        self.order_actions: dict[str, dict[str, Any]] = {}
        self.instant: deque[dict[str, Any]] = deque(maxlen=keep or None)
        self.errors: list[dict[str, Any]] = []
        self.distance = 0.0
        """Metres driven since the last node (summed over the reported poses)."""
        self.series: str | None = None
        """The seriesName of the last factsheet sent."""
        self.reply_id: str | None = None
        """The order whose outcome the platform is still owed."""
        self.generation = 0
        """Counts orders cancelled or replaced: a move that comes back to an older one is dropped."""
        self.wake = asyncio.Event()
        self.changed = asyncio.Event()
        """Set by every RobotState."""
        self.driver: asyncio.Task[None] | None = None
        self.tasks: set[asyncio.Task[None]] = set()

    @property
    def active(self) -> bool:
        """Whether released nodes are left to drive."""
        return any(n["released"] for n in self.nodes)

    def add_error(self, err: dict[str, Any]) -> None:
        """One more error of the egress's own in the state (at most :data:`MAX_ERRORS`, the newest)."""
        self.errors.append(err)
        del self.errors[:-MAX_ERRORS]

    def base_end(self) -> tuple[str, int]:
        """(nodeId, sequenceId) of the last released node: the last one not reached, else the last node."""
        released = [n for n in self.nodes if n["released"]]
        if released:
            return released[-1]["nodeId"], released[-1]["sequenceId"]
        return self.last_node_id, self.last_node_seq


Send = Callable[[Command], Awaitable[CommandReply]]


class VDA5050Encoder:
    """Robots as VDA 5050 AGVs: their bus messages to state / visualization / connection / factsheet,
    orders and instant actions to Commands. ``emit`` publishes rows, ``send`` carries out a Command,
    ``replied`` reports the outcome of an order or instant action to the platform."""

    def __init__(
        self,
        cfg: VDA5050EgressConfig,
        emit: Callable[[list[Row]], None] | None = None,
        send: Send | None = None,
        replied: Callable[[CommandReply], None] | None = None,
        actions_of: Callable[[str, str], list[str] | None] | None = None,
    ):
        self.cfg = cfg
        self.emit = emit or (lambda rows: None)
        self.send = send
        self.replied = replied or (lambda r: None)
        self.actions_of = actions_of or (lambda fleet, robot: None)
        self._ids = HeaderIds()
        self.agvs: dict[tuple[str, str], AGV] = {}
        self._by_serial: dict[tuple[str, str], AGV] = {}
        self.on_new: Callable[[AGV], None] = lambda agv: None

    # ------------------------------------------------------------------ robots and topics

    def manufacturer(self, fleet: str) -> str:
        """The manufacturer a fleet's robots are published under."""
        return self.cfg.manufacturer or fleet

    def agv(self, fleet: str, robot_id: str) -> AGV:
        """The AGV of a robot (made on first sight)."""
        agv = self.agvs.get((fleet, robot_id))
        if agv is None:
            agv = self.agvs[(fleet, robot_id)] = AGV(fleet, robot_id, self.manufacturer(fleet), self.cfg.action_states)
            self._by_serial[(agv.manufacturer, robot_id)] = agv
            self.on_new(agv)
        return agv

    def topic(self, agv: AGV, name: str) -> str:
        """``<interface>/<major>/<manufacturer>/<serial>/<name>``."""
        return f"{self.cfg.interface_name}/{self.cfg.major_version}/{agv.manufacturer}/{agv.robot_id}/{name}"

    def command_filters(self) -> list[str]:
        """The topics the platform sends on."""
        base = f"{self.cfg.interface_name}/{self.cfg.major_version}/+/+"
        return [f"{base}/instantActions", f"{base}/order"]

    def header(self, agv: AGV, name: str) -> dict[str, Any]:
        """The next header of one of the AGV's topics."""
        return self._ids.header(
            (agv.manufacturer, agv.robot_id, name), self.cfg.version, agv.manufacturer, agv.robot_id
        )

    def _row(self, agv: AGV, name: str, doc: dict[str, Any]) -> Row:
        return self.topic(agv, name), encode_payload(doc)

    # ------------------------------------------------------------------ messages out

    def on_state(self, s: RobotState) -> list[Row]:
        """``state`` (and ``visualization``) for a RobotState."""
        agv = self.agv(s.fleet, s.robot_id)
        if agv.last is not None and agv.last.pose is not None and s.pose is not None:
            step = math.hypot(s.pose.x - agv.last.pose.x, s.pose.y - agv.last.pose.y)
            if math.isfinite(step):
                agv.distance += step
        agv.last = s
        agv.changed.set()
        rows = [self.state(agv)]
        if agv.series != self._series(agv):  # the factsheet names the robot's model: known from its states
            rows.append(self.factsheet(agv))
        if self.cfg.visualization and s.pose is not None:
            rows.append(self.visualization(agv))
        return rows

    def _position(self, s: RobotState) -> dict[str, Any] | None:
        pose = s.site_pose if self.cfg.frame == "site" else s.pose
        if pose is None:
            return None
        return {
            "x": pose.x,
            "y": pose.y,
            "theta": angle(pose.theta),
            "mapId": pose.frame_id or self.cfg.map_id,
            "positionInitialized": True,
        }

    @staticmethod
    def _pose_in(s: RobotState, frame: str | None) -> Pose | None:
        """The robot's pose in ``frame``: its site pose when the frame is that site's, else its own pose."""
        if frame is not None and s.site_pose is not None and s.site_pose.frame_id == frame:
            return s.site_pose
        return s.pose

    def _velocity(self, s: RobotState) -> dict[str, Any] | None:
        v = s.velocity
        return None if v is None else {"vx": v.linear, "vy": v.lateral, "omega": v.angular}

    def state(self, agv: AGV) -> Row:
        """The AGV's ``state`` message now."""
        s = agv.last
        op = s.operational_state if s is not None else OperationalState.UNKNOWN
        battery = s.battery if s is not None else None
        doc: dict[str, Any] = {
            **self.header(agv, "state"),
            "orderId": agv.order_id,
            "orderUpdateId": agv.order_update_id,
            "lastNodeId": agv.last_node_id,
            "lastNodeSequenceId": agv.last_node_seq,
            "nodeStates": [
                {k: n[k] for k in ("nodeId", "sequenceId", "released", "nodePosition") if k in n} for n in agv.nodes
            ],
            "edgeStates": [
                {"edgeId": e["edgeId"], "sequenceId": e["sequenceId"], "released": e["released"]} for e in agv.edges
            ],
            "driving": op == OperationalState.MOVING,
            "paused": op == OperationalState.PAUSED,
            "newBaseRequest": bool(agv.nodes) and not agv.active,
            "distanceSinceLastNode": round(agv.distance, 3),
            "operatingMode": "MANUAL" if op == OperationalState.MANUAL else "AUTOMATIC",
            "actionStates": [*agv.order_actions.values(), *agv.instant],
            "batteryState": {
                "batteryCharge": battery.percent if battery and battery.percent is not None else 0.0,
                "charging": bool(battery and battery.charging),
            },
            "errors": [
                error(e.code, e.message, "FATAL" if e.severity.value == "fatal" else "WARNING")
                for e in (s.errors if s is not None else [])
            ]
            + agv.errors,
            "information": [],
            "loads": [],
            "safetyState": {
                "eStop": "AUTOACK" if op == OperationalState.EMERGENCY_STOP else "NONE",
                "fieldViolation": False,
            },
        }
        if op == OperationalState.ERROR and s is not None and not s.errors:
            doc["errors"].append(error("error", "robot in error", "FATAL"))
        if battery is not None and battery.voltage is not None:
            doc["batteryState"]["batteryVoltage"] = battery.voltage
        if s is not None and (pos := self._position(s)) is not None:
            doc["agvPosition"] = pos
        if s is not None and (vel := self._velocity(s)) is not None:
            doc["velocity"] = vel
        return self._row(agv, "state", doc)

    def visualization(self, agv: AGV) -> Row:
        """The AGV's ``visualization`` message now."""
        doc: dict[str, Any] = self.header(agv, "visualization")
        if agv.last is not None:
            if (pos := self._position(agv.last)) is not None:
                doc["agvPosition"] = pos
            if (vel := self._velocity(agv.last)) is not None:
                doc["velocity"] = vel
        return self._row(agv, "visualization", doc)

    def connection(self, agv: AGV, state: str) -> Row:
        """A ``connection`` message: ONLINE, OFFLINE or CONNECTIONBROKEN."""
        return self._row(agv, "connection", {**self.header(agv, "connection"), "connectionState": state})

    def on_presence(self, p: Presence) -> list[Row]:
        """``connection`` for a Presence (and the factsheet when a robot with a known state comes back online)."""
        agv = self.agv(p.fleet, p.robot_id)
        online = p.status == PresenceStatus.ONLINE
        rows = [self.connection(agv, "ONLINE" if online else "OFFLINE")]
        if online and agv.last is not None:
            rows.append(self.factsheet(agv))
        return rows

    def agv_actions(self, agv: AGV) -> list[dict[str, Any]]:
        """The factsheet's agvActions: what the robot's connector takes, plus what the egress answers.

        No ``blockingTypes``: both official schemas declare it an array with a string ``enum`` on
        the array itself, so no value of it validates."""
        known = self.actions_of(agv.fleet, agv.robot_id)
        ours = {v: k for k, v in _INSTANT.items()}
        out: list[dict[str, Any]] = []
        for name in known if known is not None else [*_INSTANT.values()]:
            if name == "pause":
                out += [
                    {"actionType": "startPause", "actionScopes": ["INSTANT"]},
                    {"actionType": "stopPause", "actionScopes": ["INSTANT"]},
                ]
            elif name in ours and name != "resume":
                scopes = ["INSTANT"] if name == "cancel" else ["INSTANT", "NODE"]
                out.append({"actionType": ours[name], "actionScopes": scopes})
            elif name not in ours and name not in ("move_to", "move_to_goal", "follow_route", "velocity"):
                out.append({"actionType": name, "actionScopes": ["INSTANT", "NODE", "EDGE"]})
        out += [{"actionType": t, "actionScopes": ["INSTANT"]} for t in _LOCAL]
        return out

    def _series(self, agv: AGV) -> str:
        s = agv.last
        return (
            self.cfg.factsheet.series_name
            or (s.model if s is not None and s.model else None)
            or (s.vendor if s is not None and s.vendor else None)
            or agv.fleet
        )

    def factsheet(self, agv: AGV) -> Row:
        """The AGV's ``factsheet``, from the config and the robot's connector."""
        f = self.cfg.factsheet
        series = agv.series = self._series(agv)
        doc = {
            **self.header(agv, "factsheet"),
            "typeSpecification": {
                "seriesName": series,
                "agvKinematic": f.agv_kinematic,
                "agvClass": f.agv_class,
                "maxLoadMass": f.max_load_mass,
                "localizationTypes": ["NATURAL"],
                "navigationTypes": ["AUTONOMOUS"],
            },
            "physicalParameters": {
                "speedMin": 0.0,
                "speedMax": f.speed_max,
                "accelerationMax": f.acceleration_max,
                "decelerationMax": f.deceleration_max,
                "heightMin": f.height_min,
                "heightMax": f.height_max,
                "width": f.width,
                "length": f.length,
            },
            "protocolLimits": {
                "maxStringLens": {"idLen": f.max_id_length},
                "maxArrayLens": {
                    "order.nodes": f.max_order_nodes,
                    "order.edges": f.max_order_nodes - 1,
                    "node.actions": f.max_actions,
                    "edge.actions": f.max_actions,
                    "instantActions": f.max_actions,
                    "state.actionStates": f.max_order_actions + self.cfg.action_states,
                    "state.errors": MAX_ERRORS,
                },
                "timing": {"minOrderInterval": 0.0, "minStateInterval": f.min_state_interval},
            },
            "protocolFeatures": {"optionalParameters": [], "agvActions": self.agv_actions(agv)},
            "agvGeometry": {},
            "loadSpecification": {},
        }
        return self._row(agv, "factsheet", doc)

    # ------------------------------------------------------------------ messages in

    def agv_for(self, topic: str) -> tuple[AGV, str]:
        """The AGV a message is addressed to and the message kind; ValueError when it is not one of ours."""
        levels = topic.split("/")
        if len(levels) != 5:
            raise ValueError("not a VDA 5050 topic")
        agv = self._by_serial.get((levels[2], levels[3]))
        if agv is None:
            raise ValueError(f"no robot {levels[3]!r} of manufacturer {levels[2]!r} here")
        return agv, levels[4]

    async def handle(self, topic: str, doc: Any) -> None:
        """Carry out an ``order`` or ``instantActions`` message; ValueError when it is unusable."""
        agv, kind = self.agv_for(topic)
        if not isinstance(doc, dict):
            raise ValueError("not a JSON object")
        if kind not in ("instantActions", "order"):
            raise ValueError(f"not a topic the AGV takes: {kind}")
        # a header naming another AGV than the topic (a bridge's mix-up): which one was meant is not known
        why = header_mismatch(doc, agv.manufacturer, agv.robot_id)
        if why is None and kind == "instantActions":
            actions = instant_actions(doc)
            if len(actions) > self.cfg.factsheet.max_actions:
                why = f"{len(actions)} instant actions in one message; the factsheet allows {self.cfg.factsheet.max_actions}"
        if why is not None and kind == "order":
            self._reject(agv, "validationError", why, doc)
        elif why is not None:
            agv.add_error(error("validationError", why, "WARNING", topic=kind))
            self._publish_state(agv)
            raise ValueError(why)
        elif kind == "instantActions":
            await asyncio.gather(*(self._instant(agv, a) for a in actions))
        else:
            self._order(agv, doc)

    def _publish_state(self, agv: AGV) -> None:
        self.emit([self.state(agv)])

    def _reject(self, agv: AGV, kind: str, text: str, doc: Mapping[str, Any], **refs: Any) -> None:
        order_id = doc.get("orderId")  # a refused order's id may be what was too long: cut to the idLen
        ids = {
            "orderId": None if order_id is None else str(order_id)[: self.cfg.factsheet.max_id_length],
            "orderUpdateId": doc.get("orderUpdateId"),
        }
        agv.errors = [e for e in agv.errors if e["errorType"] not in _ORDER_ERRORS]
        agv.add_error(
            error(kind, text, "WARNING", topic="order", **{k: v for k, v in ids.items() if v is not None}, **refs)
        )
        self.replied(
            CommandReply(
                id=str(doc.get("orderId") or "?"),
                robot_id=agv.robot_id,
                fleet=agv.fleet,
                status=CommandStatus.REJECTED,
                message=f"{kind}: {text}",
            )
        )
        self._publish_state(agv)

    def _node_pose(self, node: Mapping[str, Any]) -> Pose | None:
        pos = node.get("nodePosition")
        if isinstance(pos, dict):
            return Pose(x=pos["x"], y=pos["y"], theta=float(pos.get("theta") or 0.0), frame_id=pos.get("mapId"))
        return self.cfg.nodes.get(node["nodeId"])

    def _order(self, agv: AGV, doc: dict[str, Any]) -> None:
        why = check_order(doc)
        max_nodes = self.cfg.factsheet.max_order_nodes
        if why is None and len(doc["nodes"]) > max_nodes:
            why = f"{len(doc['nodes'])} nodes; the factsheet allows {max_nodes}"
        if why is None:
            why = self._too_many_actions(agv, doc) or self._too_long(_order_ids(doc))
        if why is not None:
            self._reject(agv, "validationError", why, doc)
            return
        op = agv.last.operational_state if agv.last is not None else None
        if op in _NOT_DRIVABLE:
            self._reject(agv, "orderError", f"the robot cannot take orders now: {op}", doc)
            return
        order_id, update_id, nodes, edges = doc["orderId"], doc["orderUpdateId"], doc["nodes"], doc["edges"]
        first = nodes[0]
        same = order_id == agv.order_id
        if same and update_id < agv.order_update_id:
            self._reject(
                agv,
                "orderUpdateError",
                f"orderUpdateId {update_id} is lower than the current {agv.order_update_id}",
                doc,
            )
            return
        if same and update_id == agv.order_update_id:
            self._publish_state(agv)  # sent again: nothing to do but say where we are
            return
        for n in nodes:
            if self._node_pose(n) is None and self.cfg.unknown_nodes == "reject":
                self._reject(
                    agv,
                    "noRouteError",
                    f"node {n['nodeId']} has no nodePosition and is not known",
                    doc,
                    nodeId=n["nodeId"],
                )
                return
        if same or agv.active:
            end = agv.base_end()
            if (first["nodeId"], first["sequenceId"]) != end:
                self._reject(
                    agv,
                    "orderUpdateError",
                    f"the order must start at {end[0]} (sequenceId {end[1]}), "
                    f"the end of the current base, not at {first['nodeId']} ({first['sequenceId']})",
                    doc,
                    nodeId=first["nodeId"],
                )
                return
            base = [n for n in agv.nodes if n["released"]]
            if base:  # the stitching node's actions run when it is reached
                base[-1] = {**base[-1], "actions": [*base[-1]["actions"], *first["actions"]]}
            agv.nodes = base + [dict(n) for n in nodes[1:]]
            agv.edges = [e for e in agv.edges if e["released"]] + [dict(e) for e in edges]
            if not base:
                self._run_actions(agv, first)
            if not same and agv.reply_id is not None:
                self._settle(agv, CommandStatus.SUCCEEDED, f"continued by order {order_id}")
            agv.reply_id = order_id
        else:
            pose = self._node_pose(first)
            here = self._pose_in(agv.last, pose.frame_id) if agv.last is not None and pose is not None else None
            if pose is not None and here is not None:
                limit = first.get("nodePosition", {}).get("allowedDeviationXY") or self.cfg.deviation_xy
                off = math.hypot(pose.x - here.x, pose.y - here.y)
                if off > limit:
                    self._reject(
                        agv,
                        "noRouteError",
                        f"the first node {first['nodeId']} is {off:.2f} m away from the robot (at most {limit:g} m)",
                        doc,
                        nodeId=first["nodeId"],
                    )
                    return
            self._end_order(agv, "replaced by order " + order_id)
            agv.nodes = [dict(n) for n in nodes[1:]]
            agv.edges = [dict(e) for e in edges]
            agv.last_node_id, agv.last_node_seq = first["nodeId"], first["sequenceId"]
            agv.distance = 0.0
            agv.order_actions = {}
            agv.reply_id = order_id
            self._run_actions(agv, first)
        agv.order_id, agv.order_update_id = order_id, update_id
        agv.errors = [e for e in agv.errors if e["errorType"] not in _ORDER_ERRORS]
        for item in [*nodes, *edges]:
            for a in item.get("actions") or []:
                if isinstance(a, dict) and a.get("actionId") and a["actionId"] not in agv.order_actions:
                    agv.order_actions[a["actionId"]] = {
                        "actionId": a["actionId"],
                        "actionType": a.get("actionType", ""),
                        "actionStatus": "WAITING",
                        "resultDescription": "",
                    }
        self._publish_state(agv)
        if agv.driver is None or agv.driver.done():
            agv.driver = asyncio.ensure_future(self._drive(agv))
        agv.wake.set()

    def _too_long(self, texts: list[tuple[str, str]]) -> str | None:
        """Why one of the ``(field, text)`` pairs is longer than the factsheet's idLen, or None."""
        limit = self.cfg.factsheet.max_id_length
        for name, text in texts:
            if len(text) > limit:
                return f"{name} of {len(text)} characters; the factsheet allows {limit} (idLen)"
        return None

    def _too_many_actions(self, agv: AGV, doc: Mapping[str, Any]) -> str | None:
        """Why an order (checked by :func:`check_order`) has more actions than the factsheet allows: on one
        node or edge, or in all, counting those of the order it updates (every one is in each state)."""
        f = self.cfg.factsheet
        ids: set[Any] = set()
        for item in [*doc["nodes"], *doc["edges"]]:
            actions = item["actions"]
            if len(actions) > f.max_actions:
                name = item.get("nodeId", item.get("edgeId"))
                return f"{name}: {len(actions)} actions; the factsheet allows {f.max_actions}"
            ids.update(a["actionId"] for a in actions)
        if doc["orderId"] == agv.order_id or agv.active:
            ids.update(agv.order_actions)
        if len(ids) > f.max_order_actions:
            return f"the order would have {len(ids)} actions; the factsheet allows {f.max_order_actions}"
        return None

    def _end_order(self, agv: AGV, why: str, status: CommandStatus = CommandStatus.FAILED) -> None:
        """Drop what is left of the order: its waiting actions fail, its command gets its reply."""
        agv.generation += 1
        for state in agv.order_actions.values():
            if state["actionStatus"] not in ("FINISHED", "FAILED"):
                state.update(actionStatus="FAILED", resultDescription=why)
        agv.nodes, agv.edges = [], []
        self._settle(agv, status, why)

    def _settle(self, agv: AGV, status: CommandStatus, why: str) -> None:
        """Reply to the order that is being driven."""
        if agv.reply_id is not None:
            self.replied(
                CommandReply(id=agv.reply_id, robot_id=agv.robot_id, fleet=agv.fleet, status=status, message=why)
            )
            agv.reply_id = None

    def _run_actions(self, agv: AGV, item: Mapping[str, Any]) -> list[asyncio.Task[None]]:
        """Start the actions of a node (reached) or an edge (entered); returns those that block driving
        (blockingType SOFT or HARD)."""
        blocking = []
        for a in item.get("actions") or []:
            if isinstance(a, dict) and a.get("actionId"):
                task = asyncio.ensure_future(self._order_action(agv, a, agv.generation))
                agv.tasks.add(task)
                task.add_done_callback(agv.tasks.discard)
                if a.get("blockingType", "HARD") != "NONE":
                    blocking.append(task)
        return blocking

    async def _order_action(self, agv: AGV, action: dict[str, Any], generation: int) -> None:
        state = agv.order_actions.get(action["actionId"])
        if state is None:
            return
        try:
            status, text = await self._execute(agv, action)
        except Exception as exc:  # one action's failure stays with that action
            status, text = "FAILED", f"{type(exc).__name__}: {exc}"
        if agv.generation == generation:
            state.update(actionStatus=status, resultDescription=text)
            self._publish_state(agv)

    async def _drive(self, agv: AGV) -> None:
        """Drive the released nodes one by one; the horizon waits for an order update."""
        while True:
            await agv.wake.wait()
            agv.wake.clear()
            while agv.nodes and agv.nodes[0]["released"]:
                node, generation = agv.nodes[0], agv.generation
                edge = agv.edges[0] if agv.edges else None
                if edge is not None:
                    self._run_actions(agv, edge)
                pose = self._node_pose(node)
                action: dict[str, Any] = (
                    {"type": "move_to", "pose": pose.model_dump()}
                    if pose is not None
                    else {"type": "move_to_goal", "goal": node["nodeId"]}
                )
                result = await self._command(agv, f"{agv.order_id}:{node['nodeId']}:{node['sequenceId']}", action)
                if result.status is CommandStatus.ACCEPTED and agv.generation == generation:
                    result = await self._arrival(agv, node, pose)
                if agv.generation != generation:
                    break  # cancelled or replaced meanwhile
                if result.status is not CommandStatus.SUCCEEDED:
                    kind = "noRouteError" if result.status is CommandStatus.REJECTED else "orderError"
                    agv.add_error(
                        error(
                            kind,
                            f"node {node['nodeId']}: {result.status.value}: {result.message}",
                            "WARNING",
                            orderId=agv.order_id,
                            orderUpdateId=agv.order_update_id,
                            nodeId=node["nodeId"],
                        )
                    )
                    self._end_order(agv, f"node {node['nodeId']} not reached: {result.message}")
                    self._publish_state(agv)
                    break
                agv.nodes.pop(0)
                if edge is not None:
                    agv.edges.pop(0)
                agv.last_node_id, agv.last_node_seq = node["nodeId"], node["sequenceId"]
                agv.distance = 0.0
                blocking = self._run_actions(agv, node)
                if blocking:
                    self._publish_state(agv)
                    await asyncio.gather(*blocking)  # SOFT and HARD actions hold the robot at the node
                    if agv.generation != generation:
                        break
                if not agv.nodes:
                    self._end_order(agv, f"order {agv.order_id} done", CommandStatus.SUCCEEDED)
                self._publish_state(agv)

    async def _arrival(self, agv: AGV, node: Mapping[str, Any], pose: Pose | None) -> CommandReply:
        """After a move the connector only accepted: wait until the robot reports standing at the node
        (within its allowedDeviationXY, else ``deviation_xy``; a node without a pose: moving, then stopped)."""
        limit = (node.get("nodePosition") or {}).get("allowedDeviationXY") or self.cfg.deviation_xy
        generation, moved = agv.generation, False
        try:
            async with asyncio.timeout(self.cfg.arrival_timeout):
                while agv.generation == generation:
                    agv.changed.clear()
                    await agv.changed.wait()
                    s = agv.last
                    if s is None:
                        continue
                    op = s.operational_state
                    if op in (OperationalState.ERROR, OperationalState.EMERGENCY_STOP, OperationalState.OFFLINE):
                        return CommandReply(id=node["nodeId"], status=CommandStatus.FAILED, message=f"robot {op}")
                    if op in (OperationalState.MOVING, OperationalState.DOCKING, OperationalState.PAUSED):
                        moved = True
                        continue
                    here = self._pose_in(s, pose.frame_id) if pose is not None else None
                    if pose is not None and here is not None:
                        if math.hypot(here.x - pose.x, here.y - pose.y) <= limit:
                            return CommandReply(id=node["nodeId"], status=CommandStatus.SUCCEEDED, message="arrived")
                    elif pose is None and moved:
                        return CommandReply(id=node["nodeId"], status=CommandStatus.SUCCEEDED, message="stopped")
        except TimeoutError:
            pass
        return CommandReply(
            id=node["nodeId"],
            status=CommandStatus.FAILED,
            message=f"not at the node within {self.cfg.arrival_timeout:g} s",
        )

    async def _command(self, agv: AGV, command_id: str, action: dict[str, Any]) -> CommandReply:
        try:
            command = Command(id=command_id, robot_id=agv.robot_id, fleet=agv.fleet, action=action)  # type: ignore[arg-type]
        except ValidationError as exc:  # what the master sent is no command (a parameter 'nan', say)
            why = "; ".join(f"{'.'.join(map(str, e['loc'][2:])) or 'action'}: {e['msg']}" for e in exc.errors()[:3])
            return CommandReply(id=command_id, status=CommandStatus.REJECTED, message=f"not a valid command: {why}")
        if self.send is None:
            return CommandReply(id=command_id, status=CommandStatus.UNREACHABLE, message="no command path")
        try:
            return await self.send(command)
        except Exception as exc:  # one robot's failure stays with its order
            return CommandReply(id=command_id, status=CommandStatus.FAILED, message=f"{type(exc).__name__}: {exc}")

    async def _execute(self, agv: AGV, action: dict[str, Any]) -> tuple[str, str]:
        """Carry out one action (instant, node or edge): (actionStatus, resultDescription)."""
        kind = str(action.get("actionType") or "")
        params = action_params(action)
        action_id = str(action["actionId"])
        if kind == "stateRequest":
            return "FINISHED", "state sent"
        if kind == "factsheetRequest":
            self.emit([self.factsheet(agv)])
            return "FINISHED", "factsheet sent"
        if kind == "cancelOrder":
            if not agv.nodes and agv.reply_id is None:
                agv.add_error(error("noOrderToCancel", "there is no order to cancel", "WARNING", actionId=action_id))
                return "FAILED", "no order to cancel"
            self._end_order(agv, f"cancelled by {action_id}")
            self._publish_state(agv)
            result = await self._command(agv, action_id, {"type": "cancel"})
            return ("FINISHED" if result.status is CommandStatus.SUCCEEDED else "FAILED"), result.message
        body: dict[str, Any]
        if kind == "initPosition":
            try:
                pose = Pose(x=params["x"], y=params["y"], theta=params.get("theta", 0.0), frame_id=params.get("mapId"))
            except (KeyError, ValueError) as exc:
                return "FAILED", f"initPosition needs x and y: {exc}"
            if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.theta)):
                return "FAILED", "initPosition needs finite x, y and theta"
            body = {"type": "init_position", "pose": pose.model_dump(), "node_id": params.get("lastNodeId") or None}
        elif kind in _INSTANT:
            body = {"type": _INSTANT[kind]}
        else:
            body = {"type": "custom", "name": kind, "params": params}
        result = await self._command(agv, action_id, body)
        if result.status is CommandStatus.SUCCEEDED and kind == "initPosition":
            await self._placed(agv, body["pose"])
            agv.last_node_id, agv.last_node_seq = str(params.get("lastNodeId") or ""), 0
            agv.distance = 0.0
        done = result.status in (CommandStatus.SUCCEEDED, CommandStatus.ACCEPTED)
        return ("FINISHED" if done else "FAILED"), result.message

    async def _placed(self, agv: AGV, placed: Mapping[str, Any]) -> None:
        """Wait (a bounded time) until the robot's state shows it where initPosition put it, so that
        FINISHED is never followed by a state from before the move: an order sent on FINISHED is checked
        against the new position."""
        pose = Pose.model_validate(placed)
        limit = self.cfg.deviation_xy
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self.cfg.placed_timeout):
                while True:
                    here = self._pose_in(agv.last, pose.frame_id) if agv.last is not None else None
                    if here is not None and math.hypot(here.x - pose.x, here.y - pose.y) <= limit:
                        return
                    agv.changed.clear()
                    await agv.changed.wait()

    async def _instant(self, agv: AGV, action: Any) -> None:
        if not isinstance(action, dict) or not isinstance(action.get("actionType"), str):
            agv.add_error(
                error("validationError", "an instant action without actionType", "WARNING", topic="instantActions")
            )
            self._publish_state(agv)
            return
        action_id = str(action.get("actionId") or uuid.uuid4().hex[:12])
        texts = [("actionId", action_id), ("actionType", action["actionType"])]
        if action["actionType"] == "initPosition":  # its lastNodeId and mapId are sent back in every state
            texts += [
                (k, v) for k, v in action_params(action).items() if k in ("lastNodeId", "mapId") and isinstance(v, str)
            ]
        if (why := self._too_long(texts)) is not None:
            agv.add_error(error("validationError", why, "WARNING", topic="instantActions"))
            self._publish_state(agv)
            return
        state = {
            "actionId": action_id,
            "actionType": action["actionType"],
            "actionStatus": "RUNNING",
            "resultDescription": "",
        }
        agv.instant.append(state)
        self._publish_state(agv)
        status, text = await self._execute(agv, {**action, "actionId": action_id})
        state.update(actionStatus=status, resultDescription=text)
        self.replied(
            CommandReply(
                id=action_id,
                robot_id=agv.robot_id,
                fleet=agv.fleet,
                status=CommandStatus.SUCCEEDED if status == "FINISHED" else CommandStatus.FAILED,
                message=text,
            )
        )
        self._publish_state(agv)

    async def close(self) -> None:
        """Stop every driver."""
        drivers = [t for a in self.agvs.values() for t in (a.driver, *a.tasks) if t is not None]
        for d in drivers:
            d.cancel()
        await asyncio.gather(*drivers, return_exceptions=True)
