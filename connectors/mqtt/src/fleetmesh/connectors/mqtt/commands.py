"""Configured commands: an action rendered into a publish, and its reply matched back to it.

A command without ``reply`` is ``accepted`` once the broker has it (PUBACK at
QoS 1). With ``reply`` the connector subscribes the reply topic (levels with
``${...}`` as ``+``) and matches each reply to the waiting command by a value
in the reply payload (``correlate: payload``) or by MQTT 5 correlation data
(``correlate: mqtt5``, which also sets the response topic on the command).
A reply counts only on the reply topic rendered for its command: another robot
that saw the command cannot answer it from its own reply topic.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Mapping
from typing import Any

from paho.mqtt.client import topic_matches_sub

from fleetmesh.connectors.mqtt.client import Incoming, MQTTClient
from fleetmesh.connectors.mqtt.config import CommandConfig, ReplyConfig
from fleetmesh.connectors.mqtt.errors import NotConnectedError, PayloadError, PublishError
from fleetmesh.connectors.mqtt.payload import make_decoder
from fleetmesh.connectors.mqtt.topics import check_filter, check_topic, literal_wildcards
from fleetmesh.gateway.sdk import (
    ConnectorContext,
    MappingError,
    RobotHandle,
    command_context,
    compile_mapping,
    reply,
)
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import action_name

__all__ = ["CommandSet", "ReplyRoute", "encode_payload"]


def encode_payload(value: Any) -> bytes:
    """A rendered payload on the wire: text as UTF-8, bytes as they are, anything else as compact JSON."""
    if isinstance(value, bytes):
        return value
    if isinstance(value, str):
        return value.encode()
    return json.dumps(value, separators=(",", ":")).encode()


class ReplyRoute:
    """Replies to one configured command: subscription, pending commands, and their outcome."""

    def __init__(self, name: str, cfg: ReplyConfig, context: ConnectorContext, max_payload: int):
        self.name = name
        self.cfg = cfg
        self.context = context
        self.filter = cfg.filter
        self.qos = cfg.qos
        self.decode = make_decoder(cfg, max_payload)
        self._correlation = compile_mapping({"c": cfg.correlation})
        self._status = compile_mapping({"s": cfg.status}) if cfg.status is not None else None
        self._message = compile_mapping({"m": cfg.message}) if cfg.message is not None else None
        self.pending: dict[tuple[str, str], asyncio.Future[tuple[CommandStatus, str]]] = {}
        """Commands waiting, by (the reply topic rendered for the command, its correlation)."""
        self.wildcards = literal_wildcards(str(cfg.topic.source))
        """The template has '+' or '#' of its own: a command's reply topic is a filter."""

    def reply_topic(self, ctx: Mapping[str, Any]) -> str:
        """The topic (or, with wildcards of its own, the filter) a command's reply must come on; raises
        MappingError or ValueError."""
        rendered = str(self.cfg.topic.render(ctx))
        return check_filter(rendered) if self.wildcards else check_topic(rendered)

    def _waiting(self, topic: str, key: str) -> asyncio.Future[tuple[CommandStatus, str]] | None:
        fut = self.pending.get((topic, key))
        if fut is None and self.wildcards:
            fut = next((f for (t, c), f in self.pending.items() if c == key and topic_matches_sub(t, topic)), None)
        return fut

    def handle(self, msg: Incoming, ctx: Mapping[str, Any]) -> None:
        """Resolve the command a reply belongs to; replies to nobody we wait for are ignored."""
        if not self.pending:
            return
        try:
            doc = self.decode(msg.payload, msg.oversize or None)
        except PayloadError as exc:
            self.context.reject(f"reply_{exc.category}", f"{msg.topic}: {exc}")
            return
        if self.cfg.correlate == "mqtt5":
            data = getattr(msg.properties, "CorrelationData", None) if msg.properties is not None else None
            key = data.decode("utf-8", "replace") if isinstance(data, bytes) else None
        else:
            try:
                value = self._correlation(doc, ctx).get("c")
            except MappingError:
                value = None
            key = None if value is None else str(value)
        fut = self._waiting(msg.topic, key) if key is not None else None
        if fut is None or fut.done():
            return
        status, message = self._outcome(doc, ctx)
        if status is CommandStatus.ACCEPTED:
            return  # progress; the final reply follows
        fut.set_result((status, message))

    def _outcome(self, doc: Any, ctx: Mapping[str, Any]) -> tuple[CommandStatus, str]:
        message = ""
        try:
            if self._message is not None:
                message = str(self._message(doc, ctx).get("m", ""))
            raw = self._status(doc, ctx).get("s") if self._status is not None else CommandStatus.SUCCEEDED.value
        except MappingError as exc:
            return CommandStatus.FAILED, f"unreadable reply: {exc}"
        try:
            return CommandStatus(str(raw)), message
        except ValueError:
            return CommandStatus.FAILED, f"reply status {raw!r} is not one of {[s.value for s in CommandStatus]}"


class CommandSet:
    """Every configured command, by action name."""

    def __init__(self, configs: Mapping[str, CommandConfig], context: ConnectorContext, max_payload: int):
        self.configs = dict(configs)
        self.replies = {
            name: ReplyRoute(name, c.reply, context, max_payload)
            for name, c in self.configs.items()
            if c.reply is not None
        }

    def __contains__(self, action: str) -> bool:
        return action in self.configs

    async def send(self, client: MQTTClient, robot: RobotHandle, command: Command) -> CommandReply:
        """Publish the command and wait for its reply (when one is configured)."""
        name = action_name(command.action)
        cfg = self.configs.get(name)
        if cfg is None:
            known = ", ".join(sorted(self.configs)) or "none"
            return reply(command, CommandStatus.REJECTED, f"action {name!r} is not configured (configured: {known})")
        ctx = command_context(command, robot.vars)
        try:
            topic = check_topic(str(cfg.topic.render(ctx)))
            payload = encode_payload(cfg.payload.render(ctx))
            route = self.replies.get(name)
            correlation = str(route.cfg.correlation_value.render(ctx)) if route else None
            reply_topic = route.reply_topic(ctx) if route else None
            props = None
            if route is not None and route.cfg.correlate == "mqtt5":
                props = client.properties(ResponseTopic=reply_topic, CorrelationData=str(correlation).encode())
        except (MappingError, ValueError) as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build {name!r}: {exc}")
        if route is None:
            return await self._publish(client, command, topic, payload, cfg, props) or reply(
                command, CommandStatus.ACCEPTED, f"published to {topic}"
            )
        assert correlation is not None and reply_topic is not None
        key = (reply_topic, correlation)
        if key in route.pending:
            return reply(
                command,
                CommandStatus.REJECTED,
                f"a command with correlation {correlation!r} on {reply_topic} is pending",
            )
        fut: asyncio.Future[tuple[CommandStatus, str]] = asyncio.get_running_loop().create_future()
        route.pending[key] = fut
        try:
            failed = await self._publish(client, command, topic, payload, cfg, props)
            if failed is not None:
                return failed
            try:
                async with asyncio.timeout(route.cfg.timeout):
                    status, message = await fut
            except TimeoutError:
                return reply(
                    command, CommandStatus.TIMEOUT, f"no reply on {route.filter} within {route.cfg.timeout:g} s"
                )
            return reply(command, status, message or f"{name}: {status.value}")
        finally:
            route.pending.pop(key, None)

    @staticmethod
    async def _publish(
        client: MQTTClient, command: Command, topic: str, payload: bytes, cfg: CommandConfig, props: Any
    ) -> CommandReply | None:
        try:
            await client.publish(topic, payload, cfg.qos, cfg.retain, props)
        except NotConnectedError as exc:
            return reply(command, CommandStatus.UNREACHABLE, f"broker unreachable: {exc}")
        except PublishError as exc:
            return reply(command, CommandStatus.FAILED, str(exc))
        return None
