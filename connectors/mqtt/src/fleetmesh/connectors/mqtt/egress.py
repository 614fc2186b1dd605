"""The ``mqtt`` egress: a platform's robots re-published on its MQTT broker, its commands taken from there.

Two formats (``format:``):

* ``fleetmesh`` (default): the bus's own JSON, on
  ``<prefix>/<fleet>/<robot>/state`` (``/presence``, ``/telemetry/<name>``,
  ``/map``), presence retained. The platform publishes a Command (the bus's
  JSON) on ``<prefix>/cmd``; the CommandReply comes back on
  ``<prefix>/reply`` (or the MQTT 5 ``ResponseTopic`` of the command).
* ``vda5050``: each robot as a VDA 5050 v2 AGV: RobotState becomes a ``state``
  message on ``<interface>/<major>/<manufacturer>/<serial>/state`` (the
  manufacturer is the fleet unless ``vda5050.manufacturer`` is set; the
  serial number is the robot id), presence a retained ``connection``
  message. The platform's ``instantActions`` (startPause, stopPause,
  cancelOrder, startCharging, anything else as a custom action with its
  actionParameters) and ``order`` messages (its last node: nodePosition makes a
  move_to, else the nodeId is a move_to_goal) become Commands; each outcome is
  reported as an actionState (FINISHED / FAILED) in the robot's following
  state messages, and as a CommandReply on the reply topic.

Every command goes through the gateway's command path with the platform as
issuer and its permissions; who may publish on the command topics is the
broker's business (give the platform its own broker user and ACL). Replies
go through the disk buffer like the data, so they survive a broker restart.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import uuid
from collections import defaultdict, deque
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field, SecretStr, field_validator

from fleetmesh.connectors.mqtt.address import BrokerAddress, parse_broker_url
from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.connectors.mqtt.config import TLSConfig
from fleetmesh.connectors.mqtt.errors import MQTTError
from fleetmesh.gateway import keys
from fleetmesh.gateway.config import StrictModel
from fleetmesh.gateway.egress import Egress, EgressConfig, EgressContext, EgressUnavailable
from fleetmesh.gateway.hookspecs import hookimpl
from fleetmesh.gateway.routing import PlatformConfig
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    OperationalState,
    Presence,
    PresenceStatus,
    RobotState,
)

__all__ = ["MQTTEgress", "MQTTEgressConfig", "VDA5050EgressConfig", "VDA5050Encoder", "fleetmesh_egresses"]


class VDA5050EgressConfig(StrictModel):
    """How robots look as VDA 5050 AGVs."""

    interface_name: str = Field("uagv", description="First topic level.")
    major_version: str = Field("v2", description="Second topic level.")
    version: str = Field("2.0.0", description="Protocol version in every header.")
    manufacturer: str | None = Field(None, description="Manufacturer of every robot (default: its fleet).")
    action_states: int = Field(20, ge=0, le=1000, description="Finished actions kept in state messages, per robot.")


class MQTTEgressConfig(EgressConfig):
    """A platform reached through an MQTT broker."""

    type: Literal["mqtt"] = "mqtt"
    url: str = Field(..., description="Broker URL: mqtt://host:port or mqtts://host:port.")
    client_id: str | None = Field(None, description="MQTT client id (default: fleetmesh-<gateway>-<platform>).")
    username: str | None = Field(None, description="Username (use ${ENV}).")
    password: SecretStr | None = Field(None, description="Password (use ${ENV}; never logged).")
    tls: TLSConfig | None = Field(None, description="TLS settings (CA, client certificate).")
    protocol: Literal["3.1.1", "5"] = Field("3.1.1", description="MQTT protocol version.")
    qos: Literal[0, 1, 2] = Field(1, description="QoS of what is published (1: acknowledged, needed for no loss).")
    format: Literal["fleetmesh", "vda5050"] = Field("fleetmesh", description="fleetmesh JSON or VDA 5050 v2.")
    prefix: str = Field("fleetmesh/{platform}", description="Topic prefix of the fleetmesh format ({platform}).")
    command_topic: str | None = Field(None, description="Where the platform sends Commands (default <prefix>/cmd).")
    reply_topic: str | None = Field(None, description="Where CommandReplies go (default <prefix>/reply).")
    commands: bool = Field(True, description="Accept commands from the platform.")
    vda5050: VDA5050EgressConfig = Field(default_factory=VDA5050EgressConfig, description="VDA 5050 settings.")

    @field_validator("url")
    @classmethod
    def _url(cls, value: str) -> str:
        return parse_broker_url(value).url

    @field_validator("protocol", mode="before")
    @classmethod
    def _protocol(cls, value: Any) -> Any:
        return {5: "5", 311: "3.1.1"}.get(value, value)

    @property
    def address(self) -> BrokerAddress:
        """The parsed broker URL."""
        return parse_broker_url(self.url)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _json(doc: Any) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


_INSTANT = {"startPause": "pause", "stopPause": "resume", "cancelOrder": "cancel", "startCharging": "dock"}


class VDA5050Encoder:
    """RobotState and Presence to VDA 5050 v2 ``state`` / ``connection``; instantActions and order to Commands."""

    def __init__(self, cfg: VDA5050EgressConfig):
        self.cfg = cfg
        self._header_ids: defaultdict[tuple[str, str, str], itertools.count[int]] = defaultdict(itertools.count)
        self._robots: dict[tuple[str, str], tuple[str, str]] = {}
        self._action_states: defaultdict[tuple[str, str], deque[dict[str, Any]]] = defaultdict(
            lambda: deque(maxlen=cfg.action_states or None))

    def manufacturer(self, fleet: str) -> str:
        """The manufacturer a fleet's robots are published under."""
        return self.cfg.manufacturer or fleet

    def topic(self, fleet: str, robot_id: str, name: str) -> str:
        """``<interface>/<major>/<manufacturer>/<serial>/<name>``."""
        return f"{self.cfg.interface_name}/{self.cfg.major_version}/{self.manufacturer(fleet)}/{robot_id}/{name}"

    def command_filters(self) -> list[str]:
        """The topics the platform sends on."""
        base = f"{self.cfg.interface_name}/{self.cfg.major_version}/+/+"
        return [f"{base}/instantActions", f"{base}/order"]

    def _header(self, fleet: str, robot_id: str, name: str) -> dict[str, Any]:
        manufacturer = self.manufacturer(fleet)
        self._robots[(manufacturer, robot_id)] = (fleet, robot_id)
        return {"headerId": next(self._header_ids[(manufacturer, robot_id, name)]), "timestamp": _now(),
                "version": self.cfg.version, "manufacturer": manufacturer, "serialNumber": robot_id}

    def state(self, s: RobotState) -> tuple[str, bytes]:
        """A VDA 5050 ``state`` message for a RobotState."""
        op = s.operational_state
        doc: dict[str, Any] = {
            **self._header(s.fleet, s.robot_id, "state"),
            "orderId": s.task_id or "", "orderUpdateId": 0, "lastNodeId": "", "lastNodeSequenceId": 0,
            "nodeStates": [], "edgeStates": [],
            "driving": op == OperationalState.MOVING,
            "paused": op == OperationalState.PAUSED,
            "newBaseRequest": False,
            "operatingMode": "MANUAL" if op == OperationalState.MANUAL else "AUTOMATIC",
            "actionStates": list(self._action_states.get((s.fleet, s.robot_id), ())),
            "batteryState": {"batteryCharge": s.battery.percent if s.battery and s.battery.percent is not None
                             else 0.0, "charging": bool(s.battery and s.battery.charging)},
            "errors": [{"errorType": e.code, "errorLevel": "FATAL" if e.severity.value == "fatal" else "WARNING",
                        "errorDescription": e.message, "errorReferences": []} for e in s.errors],
            "information": [],
            "loads": [],
            "safetyState": {"eStop": "AUTOACK" if op == OperationalState.EMERGENCY_STOP else "NONE",
                            "fieldViolation": False},
        }
        if op == OperationalState.ERROR and not s.errors:
            doc["errors"].append({"errorType": "error", "errorLevel": "FATAL", "errorDescription": "robot in error",
                                  "errorReferences": []})
        if s.battery is not None and s.battery.voltage is not None:
            doc["batteryState"]["batteryVoltage"] = s.battery.voltage
        if s.pose is not None:
            doc["agvPosition"] = {"x": s.pose.x, "y": s.pose.y, "theta": s.pose.theta,
                                  "mapId": s.pose.frame_id or "", "positionInitialized": True}
        if s.velocity is not None:
            doc["velocity"] = {"vx": s.velocity.linear, "vy": s.velocity.lateral, "omega": s.velocity.angular}
        return self.topic(s.fleet, s.robot_id, "state"), _json(doc)

    def connection(self, p: Presence) -> tuple[str, bytes]:
        """A VDA 5050 ``connection`` message for a Presence."""
        doc = {**self._header(p.fleet, p.robot_id, "connection"),
               "connectionState": "ONLINE" if p.status == PresenceStatus.ONLINE else "OFFLINE"}
        return self.topic(p.fleet, p.robot_id, "connection"), _json(doc)

    def robot(self, manufacturer: str, serial: str) -> tuple[str, str]:
        """``(fleet, robot_id)`` of the AGV a message is addressed to."""
        return self._robots.get((manufacturer, serial), (manufacturer, serial))

    def commands(self, topic: str, doc: Any) -> list[Command]:
        """The Commands in an instantActions or order message; ValueError when it is not one."""
        levels = topic.split("/")
        if len(levels) != 5 or not isinstance(doc, dict):
            raise ValueError("not a VDA 5050 message")
        fleet, robot_id = self.robot(levels[2], levels[3])
        if levels[4] == "instantActions":
            out = []
            for a in doc.get("actions") or []:
                if not isinstance(a, dict) or not a.get("actionType"):
                    raise ValueError("an instant action without actionType")
                kind = _INSTANT.get(a["actionType"])
                params = {p.get("key"): p.get("value") for p in a.get("actionParameters") or []
                          if isinstance(p, dict)}
                action: dict[str, Any] = {"type": kind} if kind else {"type": "custom", "name": a["actionType"],
                                                                      "params": params}
                out.append(Command(id=str(a.get("actionId") or uuid.uuid4().hex[:12]), robot_id=robot_id,
                                   fleet=fleet, action=action))  # type: ignore[arg-type]
            return out
        nodes = doc.get("nodes") or []
        if not nodes or not isinstance(nodes[-1], dict):
            raise ValueError("an order without nodes")
        last = nodes[-1]
        pos = last.get("nodePosition")
        if isinstance(pos, dict):
            target: dict[str, Any] = {"type": "move_to", "pose": {"x": pos.get("x", 0.0), "y": pos.get("y", 0.0),
                                                                  "theta": pos.get("theta", 0.0),
                                                                  "frame_id": pos.get("mapId")}}
        else:
            target = {"type": "move_to_goal", "goal": str(last.get("nodeId"))}
        return [Command(id=str(doc.get("orderId") or uuid.uuid4().hex[:12]), robot_id=robot_id, fleet=fleet,
                        action=target)]  # type: ignore[arg-type]

    def outcome(self, command: Command, result: CommandReply) -> None:
        """Remember a command's outcome as an actionState of its robot."""
        if not self.cfg.action_states:
            return
        action = command.action
        status = {CommandStatus.SUCCEEDED: "FINISHED", CommandStatus.ACCEPTED: "RUNNING"}.get(result.status, "FAILED")
        name = action.name if action.type == "custom" else next(
            (k for k, v in _INSTANT.items() if v == action.type), action.type)
        self._action_states[(command.fleet, command.robot_id)].append(
            {"actionId": command.id, "actionType": name, "actionStatus": status,
             "resultDescription": result.message})


class MQTTEgress(Egress):
    """Publishes a platform's robots on its broker, takes its commands, replies on its reply topic."""

    type_name = "mqtt"
    Config = MQTTEgressConfig

    def __init__(self, platform: PlatformConfig, config: EgressConfig, context: EgressContext):
        super().__init__(platform, config, context)
        assert isinstance(config, MQTTEgressConfig)
        self.cfg: MQTTEgressConfig = config
        self.prefix = config.prefix.format(platform=platform.id)
        self.command_topic = config.command_topic or f"{self.prefix}/cmd"
        self.reply_topic = config.reply_topic or f"{self.prefix}/reply"
        self.vda = VDA5050Encoder(config.vda5050) if config.format == "vda5050" else None
        gateway_id = context.gateway.id
        settings = ClientSettings(
            address=config.address, client_id=config.client_id or f"fleetmesh-{gateway_id}-{platform.id}",
            protocol=config.protocol, username=config.username,
            password=config.password.get_secret_value() if config.password else None, tls=config.tls,
            backoff=config.backoff)
        self.client = MQTTClient(settings, self._on_messages, self._on_connection, self.log)
        self._retained = {"presence", "connection"}
        self._inflight: set[asyncio.Task[None]] = set()

    # ------------------------------------------------------------------ data out

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        parsed = keys.parse_robot_key(key)
        assert parsed is not None
        if self.vda is not None:
            if isinstance(model, RobotState):
                return [self.vda.state(model)]
            if isinstance(model, Presence):
                return [self.vda.connection(model)]
            return []
        tail = key[len(keys.ROBOT) + 1:]
        return [(f"{self.prefix}/{tail}", model.__pydantic_serializer__.to_json(model, exclude_none=True))]

    async def open(self) -> None:
        if self.cfg.commands:
            for f in self.vda.command_filters() if self.vda else [self.command_topic]:
                self.client.subscribe(f, max(1, self.cfg.qos))
        self.spawn(self.client.run(), "mqtt")

    def _on_connection(self, up: bool, reason: str) -> None:
        self.up(up, reason)

    async def deliver(self, items: list[tuple[str, bytes]]) -> None:
        qos = self.cfg.qos
        try:
            await asyncio.gather(*(
                self.client.publish(topic, payload, qos, retain=topic.rsplit("/", 1)[-1] in self._retained)
                for topic, payload in items))
        except MQTTError as exc:
            raise EgressUnavailable(str(exc)) from exc

    async def close_transport(self) -> None:
        for task in list(self._inflight):
            task.cancel()
        await self.client.close()

    # ------------------------------------------------------------------ commands in

    def _on_messages(self, batch: list[Incoming]) -> None:
        for msg in batch:
            task = asyncio.ensure_future(self._command(msg))
            self._inflight.add(task)
            task.add_done_callback(self._inflight.discard)

    async def _command(self, msg: Incoming) -> None:
        reply_to = self.reply_topic
        response_topic = getattr(msg.properties, "ResponseTopic", None) if msg.properties is not None else None
        if response_topic:
            reply_to = response_topic
        if self.vda is not None:
            try:
                commands = self.vda.commands(msg.topic, json.loads(msg.payload))
            except ValueError as exc:
                self.context.commands["rejected"] += 1
                self.context.ratelog.warning("vda-command", "unusable message on %s: %s", msg.topic, exc)
                self._reply(reply_to, CommandReply(id="?", status=CommandStatus.REJECTED,
                                                   message=f"unusable VDA 5050 message: {exc}"))
                return
            results = await asyncio.gather(*(self.context.command(c) for c in commands))
            for command, result in zip(commands, results, strict=True):
                self.vda.outcome(command, result)
                self._reply(reply_to, result)
            return
        self._reply(reply_to, await self.context.command(msg.payload))

    def _reply(self, topic: str, result: CommandReply) -> None:
        self._pending.append((topic, result.model_dump_json(exclude_none=True).encode()))
        self.flush()


@hookimpl
def fleetmesh_egresses() -> list[type[Egress]]:
    """The ``mqtt`` egress."""
    return [MQTTEgress]
