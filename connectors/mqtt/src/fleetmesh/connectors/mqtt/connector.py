"""The ``type: mqtt`` connector: subscriptions mapped onto the bus, commands published back."""

from __future__ import annotations

import asyncio
import secrets
import time
from collections.abc import Callable, Mapping
from typing import Any

from paho.mqtt.client import topic_matches_sub

from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.connectors.mqtt.commands import CommandSet
from fleetmesh.connectors.mqtt.config import MQTTConfig, SubscriptionConfig
from fleetmesh.connectors.mqtt.maps import MapRoute
from fleetmesh.connectors.mqtt.routes import Admit, After, Derive, Route
from fleetmesh.connectors.mqtt.vda5050 import VDA5050Profile, derive, derive_factsheet
from fleetmesh.gateway.sdk import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import action_name

__all__ = ["MQTTConnector"]

Handler = Callable[[Incoming, Mapping[str, Any]], None]

_TOPIC_ROOM = 65_545
"""Bytes of an MQTT 3.1.1 PUBLISH besides its payload, at most: fixed header, topic length and topic."""

_TOPIC_CACHE = 50_000
"""Topics whose matching handlers are remembered (cleared when full)."""

_TOPIC_CACHE_CHARS = 2_000_000
"""Characters of those topics, at most (each is held twice, as itself and as its levels): topics of 64 kB,
ever new, would otherwise hold gigabytes before the count filled."""


class MQTTConnector(Connector[MQTTConfig]):
    """Subscribes the configured topic filters (and the VDA 5050 profile's), maps every message into
    RobotState, Telemetry and presence, and publishes commands as configured."""

    type_name = "mqtt"
    protocol = "mqtt"
    Config = MQTTConfig

    def __init__(self, config: MQTTConfig):
        super().__init__(config)
        self.profile = VDA5050Profile(config) if config.profile == "vda5050" else None
        self.client: MQTTClient | None = None
        self.context: ConnectorContext | None = None
        self.routes: list[tuple[str, Handler]] = []
        self.commands: CommandSet | None = None
        self.last_seen: dict[RobotHandle, float] = {}
        self._topics: dict[str, tuple[tuple[Handler, ...], Mapping[str, Any]]] = {}
        self._topic_chars = 0
        self.maps: MapRoute | None = None
        """The ``map:`` subscription, when configured."""

    # ------------------------------------------------------------------ wiring

    def _settings(self) -> ClientSettings:
        cfg = self.config
        return ClientSettings(
            address=cfg.address,
            client_id=cfg.client_id or f"fleetmesh-{self.name}-{secrets.token_hex(3)}",
            protocol=cfg.protocol,
            keepalive=cfg.keepalive,
            username=cfg.username,
            password=cfg.password.get_secret_value() if cfg.password else None,
            tls=cfg.tls,
            clean_session=cfg.clean_session,
            connect_timeout=cfg.connect_timeout,
            backoff=cfg.backoff,
            max_packet=max(cfg.max_payload, cfg.map.max_payload if cfg.map else 0) + _TOPIC_ROOM,
        )

    def _build(self, context: ConnectorContext) -> MQTTClient:
        cfg = self.config
        self.context = context
        self.routes = []
        self._topics = {}
        self._topic_chars = 0
        self.last_seen = {}
        subs: list[tuple[SubscriptionConfig, Derive | None, After | None, Admit | None]] = [
            (s, None, None, None) for s in cfg.subscriptions
        ]
        if self.profile is not None:
            p = self.profile
            hooks: dict[str, tuple[Derive | None, After | None]] = {
                "state": (derive, p.on_state),
                "connection": (None, p.on_connection),
                "factsheet": (derive_factsheet, p.on_factsheet),
                "visualization": (None, None),
            }
            subs.extend((s, *hooks[kind], p.admitter(kind)) for s, kind in p.subscriptions())
        client = MQTTClient(self._settings(), self._on_messages, self._on_connection, context.log)
        if self.profile is not None:
            self.profile.client = client
        for sub, hook, after, admit in subs:
            route = Route(
                sub,
                context,
                max_payload=cfg.max_payload,
                last_seen=self.last_seen if cfg.stale_after else None,
                derive=hook,
                after=after,
                admit=admit,
            )
            self.routes.append((route.filter, route.handle))
            client.subscribe(route.filter, route.qos)
        if cfg.map is not None:
            self.maps = MapRoute(cfg.map, context)
            self.routes.append((self.maps.filter, self.maps.handle))
            client.subscribe(self.maps.filter, self.maps.qos)
        self.commands = CommandSet(cfg.commands, context, cfg.max_payload)
        for r in self.commands.replies.values():
            self.routes.append((r.filter, r.handle))
            client.subscribe(r.filter, r.qos)
        if self.profile is not None:
            for serial in self.profile.cfg.serials:
                context.robot(serial)
        return client

    # ------------------------------------------------------------------ run

    async def run(self, context: ConnectorContext) -> None:
        self.client = self._build(context)
        watchdog = asyncio.create_task(self._watch_stale()) if self.config.stale_after else None
        try:
            await self.client.run()
        finally:
            if watchdog is not None:
                watchdog.cancel()
            if self.maps is not None:
                self.maps.close()
            await self.client.close()

    def _match(self, topic: str) -> tuple[tuple[Handler, ...], Mapping[str, Any]]:
        """The handlers of a topic and its context (levels and name), computed once per topic."""
        if len(self._topics) >= _TOPIC_CACHE or self._topic_chars + len(topic) > _TOPIC_CACHE_CHARS:
            self._topics.clear()
            self._topic_chars = 0
        handlers = tuple(h for f, h in self.routes if topic_matches_sub(f, topic))
        entry = self._topics[topic] = (handlers, {"topic": topic.split("/"), "topic_name": topic})
        self._topic_chars += len(topic)
        return entry

    def _on_messages(self, batch: list[Incoming]) -> None:
        """Hand each message to its routes; one message's failure is counted and stays its own (the
        client then acknowledges the batch: each message is on the bus or counted)."""
        topics, context = self._topics, self.context
        assert context is not None
        for msg in batch:
            handlers, ctx = topics.get(msg.topic) or self._match(msg.topic)
            for handle in handlers:
                try:
                    handle(msg, ctx)
                except Exception as exc:  # a route counts what it expects; this is what it did not
                    context.reject("internal", f"{msg.topic}: {type(exc).__name__}: {exc}")

    def _on_connection(self, up: bool, reason: str) -> None:
        context = self.context
        assert context is not None and self.client is not None
        if up:
            if self.client.connects > 1:
                context.counters.reconnect()
            context.log.info("%s: %s (subscribed %d filters)", self.name, reason, len(self.client.subscriptions))
            return
        context.counters.error(reason)
        context.ratelog.warning(f"{self.name}:broker", "%s: %s", self.name, reason)
        for robot in list(context.robots.values()):
            if robot.online:
                robot.failure(reason, "broker")

    async def _watch_stale(self) -> None:
        assert self.config.stale_after is not None
        period = self.config.stale_after
        while True:
            await asyncio.sleep(min(period, 5.0))
            now = time.monotonic()
            for robot, seen in list(self.last_seen.items()):
                if robot.online and now - seen > period:
                    robot.failure(f"no message for {now - seen:.0f} s", "stale")
                    self.last_seen[robot] = now

    # ------------------------------------------------------------------ commands

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        client = self.client
        if client is None or not client.connected:
            return reply(command, CommandStatus.UNREACHABLE, f"not connected to {self.config.broker}")
        assert self.commands is not None
        if action_name(command.action) in self.commands or self.profile is None:
            return await self.commands.send(client, robot, command)
        return await self.profile.handle_command(client, robot, command)

    async def close(self) -> None:
        if self.client is not None:
            await self.client.close()
