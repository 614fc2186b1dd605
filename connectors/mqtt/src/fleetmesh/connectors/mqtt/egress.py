"""The ``mqtt`` egress: a platform's robots re-published on its MQTT broker, its commands taken from there.

Two formats (``format:``):

* ``fleetmesh`` (default): the bus's own JSON, on
  ``<prefix>/<fleet>/<robot>/state`` (``/presence``, ``/telemetry/<name>``,
  ``/map``), presence retained. The platform publishes a Command (the bus's
  JSON) on ``<prefix>/cmd``; the CommandReply comes back on
  ``<prefix>/reply`` (or the MQTT 5 ``ResponseTopic`` of the command, when
  that is a topic without wildcards outside ``<prefix>/``: a reply is never
  published over the robots' data, nor where it cannot be published).
* ``vda5050``: each robot as a VDA 5050 v2 AGV (see
  :mod:`fleetmesh.connectors.mqtt.vda5050_agv`): state, visualization,
  connection and factsheet out; orders driven node by node through the
  robot's own connector and instant actions in. The outcome of every order
  and instant action is in the following state messages and a CommandReply
  on the reply topic.

Every command goes through the gateway's command path with the platform as
issuer and its permissions; who may publish on the command topics is the
broker's business (give the platform its own broker user and ACL). Replies
go through the disk buffer like the data, so they survive a broker restart.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any, Literal

from pydantic import BaseModel, Field, SecretStr, field_validator

from fleetmesh.connectors.mqtt.address import BrokerAddress, parse_broker_url
from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.connectors.mqtt.config import TLSConfig
from fleetmesh.connectors.mqtt.errors import MQTTError
from fleetmesh.connectors.mqtt.topics import check_filter, check_topic
from fleetmesh.connectors.mqtt.vda5050_agv import AGV, VDA5050EgressConfig, VDA5050Encoder
from fleetmesh.gateway.sdk import (
    Egress,
    EgressConfig,
    EgressContext,
    EgressUnavailable,
    PlatformConfig,
    keys,
)
from fleetmesh.schemas import CommandReply, CommandStatus, Presence, RobotState

__all__ = ["MQTTEgress", "MQTTEgressConfig", "VDA5050EgressConfig", "VDA5050Encoder"]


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

    # checked here, not where published: a row the broker cannot take would stall the buffer behind it
    @field_validator("prefix", "reply_topic")
    @classmethod
    def _topic(cls, value: str | None) -> str | None:
        return None if value is None else check_topic(value)

    @field_validator("command_topic")
    @classmethod
    def _filter(cls, value: str | None) -> str | None:
        return None if value is None else check_filter(value)

    @property
    def address(self) -> BrokerAddress:
        """The parsed broker URL."""
        return parse_broker_url(self.url)


class MQTTEgress(Egress[MQTTEgressConfig]):
    """Publishes a platform's robots on its broker, takes its commands, replies on its reply topic."""

    type_name = "mqtt"
    Config = MQTTEgressConfig

    def __init__(self, platform: PlatformConfig, config: MQTTEgressConfig, context: EgressContext):
        super().__init__(platform, config, context)
        self.prefix = config.prefix.format(platform=platform.id)
        self.command_topic = config.command_topic or f"{self.prefix}/cmd"
        self.reply_topic = config.reply_topic or f"{self.prefix}/reply"
        self.vda = (
            VDA5050Encoder(
                config.vda5050,
                emit=self._emit,
                send=context.command,
                replied=self._vda_replied,
                actions_of=context.actions_of,
            )
            if config.format == "vda5050"
            else None
        )
        gateway_id = context.gateway_id
        self.settings = ClientSettings(
            address=config.address,
            client_id=config.client_id or f"fleetmesh-{gateway_id}-{platform.id}",
            protocol=config.protocol,
            username=config.username,
            password=config.password.get_secret_value() if config.password else None,
            tls=config.tls,
            backoff=config.backoff,
        )
        self.client = MQTTClient(self.settings, self._on_messages, self._on_connection, self.log)
        self._retained = {"presence", "connection", "factsheet"}
        self._inflight: set[asyncio.Task[None]] = set()
        self.bad_response_topics = 0
        """Commands whose MQTT 5 ResponseTopic was not used (see :meth:`_reply_to`)."""
        self.robot_clients: dict[tuple[str, str], MQTTClient] = {}
        if self.vda is not None and config.vda5050.connection_will:
            self.vda.on_new = self._robot_connection

    # ------------------------------------------------------------------ data out

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        parsed = keys.parse_robot_key(key)
        assert parsed is not None
        if self.vda is not None:
            if isinstance(model, RobotState):
                return self.vda.on_state(model)
            if isinstance(model, Presence):
                return self.vda.on_presence(model)
            return []
        tail = key[len(keys.ROBOT) + 1 :]
        return [(f"{self.prefix}/{tail}", model.__pydantic_serializer__.to_json(model, exclude_none=True))]

    def _vda_replied(self, result: CommandReply) -> None:
        """An order's or instant action's outcome to the reply topic; a refused order is counted and logged."""
        if result.status is CommandStatus.REJECTED:
            self.context.commands["rejected"] += 1
            self.context.ratelog.warning(
                "vda-order", "refused order %s for %s: %s", result.id, result.robot_id, result.message
            )
        self._reply(self.reply_topic, result)

    def _emit(self, rows: list[tuple[str, bytes]]) -> None:
        """Rows made outside the bus path (an order's progress), into the buffer now."""
        self._pending.extend(rows)
        self.flush()

    def _robot_connection(self, agv: AGV) -> None:
        """A connection of the robot's own, whose last will tells the platform it broke off."""
        assert self.vda is not None
        topic, payload = self.vda.connection(agv, "CONNECTIONBROKEN")
        settings = ClientSettings(
            **{
                **vars(self.settings),
                "client_id": f"{self.settings.client_id}-{agv.robot_id}",
                "will": (topic, payload, 1, True),
            }
        )
        client = MQTTClient(settings, lambda batch: None, None, self.log)
        self.robot_clients[(agv.fleet, agv.robot_id)] = client
        self.spawn(client.run(), f"connection of {agv.robot_id}")

    async def open(self) -> None:
        if self.config.commands:
            for f in self.vda.command_filters() if self.vda else [self.command_topic]:
                self.client.subscribe(f, max(1, self.config.qos))
        self.spawn(self.client.run(), "mqtt")

    def _on_connection(self, up: bool, reason: str) -> None:
        self.up(up, reason)

    async def deliver(self, items: list[tuple[str, bytes]]) -> None:
        qos = self.config.qos
        try:
            await asyncio.gather(
                *(
                    self.client.publish(topic, payload, qos, retain=topic.rsplit("/", 1)[-1] in self._retained)
                    for topic, payload in items
                )
            )
        except MQTTError as exc:
            raise EgressUnavailable(str(exc)) from exc

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "bad_response_topics": self.bad_response_topics}

    async def close_transport(self) -> None:
        for task in list(self._inflight):
            task.cancel()
        if self.vda is not None:
            await self.vda.close()
            if self.client.connected:  # a clean stop: every robot OFFLINE, no last will
                rows = [self.vda.connection(agv, "OFFLINE") for agv in self.vda.agvs.values()]
                try:
                    await asyncio.gather(*(self.client.publish(t, p, 1, retain=True) for t, p in rows))
                except MQTTError as exc:
                    self.log.warning("cannot say OFFLINE: %s", exc)
        await asyncio.gather(*(c.close() for c in self.robot_clients.values()), return_exceptions=True)
        await self.client.close()

    # ------------------------------------------------------------------ commands in

    def _on_messages(self, batch: list[Incoming]) -> None:
        for msg in batch:
            task = asyncio.ensure_future(self._command(msg))
            self._inflight.add(task)
            task.add_done_callback(self._inflight.discard)

    def _reply_to(self, msg: Incoming) -> str:
        """Where the reply to ``msg`` goes: its MQTT 5 ``ResponseTopic`` when that is a topic to publish to
        outside this egress's robot data, else (counted, logged) the reply topic."""
        asked = getattr(msg.properties, "ResponseTopic", None) if msg.properties is not None else None
        if not asked or asked == self.reply_topic:
            return self.reply_topic
        try:
            check_topic(asked)
        except ValueError as exc:
            why = str(exc)
        else:
            if not asked.startswith(f"{self.prefix}/"):
                return asked
            why = f"it lies under {self.prefix}/, the robots' data"
        self.bad_response_topics += 1
        self.context.ratelog.warning(
            "response-topic",
            "a command on %s asked for its reply on %.100r: %s; replying on %s",
            msg.topic,
            asked,
            why,
            self.reply_topic,
        )
        return self.reply_topic

    async def _command(self, msg: Incoming) -> None:
        reply_to = self._reply_to(msg)
        if self.vda is not None:
            try:
                await self.vda.handle(msg.topic, json.loads(msg.payload))
            except ValueError as exc:  # also undecodable JSON or text
                self.context.commands["rejected"] += 1
                self.context.ratelog.warning("vda-command", "unusable message on %s: %s", msg.topic, exc)
                self._reply(
                    reply_to,
                    CommandReply(id="?", status=CommandStatus.REJECTED, message=f"unusable VDA 5050 message: {exc}"),
                )
            except Exception as exc:  # a message we could not handle must not take the egress down
                self.context.commands["failed"] += 1
                self.context.ratelog.warning(
                    "vda-command", "cannot handle the message on %s: %s: %s", msg.topic, type(exc).__name__, exc
                )
                self._reply(
                    reply_to,
                    CommandReply(
                        id="?", status=CommandStatus.FAILED, message=f"cannot handle the message: {type(exc).__name__}"
                    ),
                )
            return
        self._reply(reply_to, await self.context.command(msg.payload))

    def _reply(self, topic: str, result: CommandReply) -> None:
        self._pending.append((topic, result.model_dump_json(exclude_none=True).encode()))
        self.flush()
