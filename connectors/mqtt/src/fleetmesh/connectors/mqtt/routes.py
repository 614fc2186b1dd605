"""A compiled subscription: from one MQTT message to RobotState, Telemetry and presence on the bus.

Everything is compiled when the connector starts (decoder, robot-id field,
normalizers); per message a route decodes, finds the robot, maps and
publishes. Nothing a payload contains can raise out of :meth:`Route.handle`:
every problem is counted and logged, rate-limited.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from fleetmesh.connectors.mqtt.client import Incoming
from fleetmesh.connectors.mqtt.config import SubscriptionConfig
from fleetmesh.connectors.mqtt.errors import PayloadError, RobotIdError
from fleetmesh.connectors.mqtt.payload import make_decoder
from fleetmesh.gateway.sdk import (
    ConnectorContext,
    MappingError,
    RobotHandle,
    RobotRefused,
    StateNormalizer,
    TelemetryNormalizer,
    compile_mapping,
    compile_path,
    keys,
)

__all__ = ["Admit", "After", "Derive", "Refusal", "Route"]

Derive = Callable[[Any], Mapping[str, Any]]
"""Extra context variables computed from a decoded document (a profile's hook)."""
After = Callable[[RobotHandle, Any, Mapping[str, Any]], None]
"""Called with (robot, document, context) after a message was mapped (a profile's hook)."""


class Refusal(NamedTuple):
    """Why a profile's :data:`Admit` hook refuses a message."""

    category: str
    """The rejection counter it goes under."""
    why: str
    """The logged detail."""
    own: bool = False
    """The robot's own message (counted on the robot), else one that only claims to be (on the connector)."""


Admit = Callable[[RobotHandle, Any, Mapping[str, Any]], Refusal | None]
"""Called with (robot, document, context) before a message is mapped: a :class:`Refusal` refuses it (a
profile's hook)."""

_TOPIC_LEVEL = re.compile(r"\$topic\[(-?\d+)\]")

_ONLINE = {"online", "true", "1", "connected", "up"}
_OFFLINE = {"offline", "false", "0", "disconnected", "down"}


class Route:
    """One subscription, compiled."""

    def __init__(
        self,
        cfg: SubscriptionConfig,
        context: ConnectorContext,
        *,
        max_payload: int,
        last_seen: dict[RobotHandle, float] | None = None,
        derive: Derive | None = None,
        after: After | None = None,
        admit: Admit | None = None,
    ):
        self.filter = cfg.topic
        self.qos = cfg.qos
        self.context = context
        self.decode = make_decoder(cfg, max_payload)
        self._robot_id = compile_mapping({"robot_id": cfg.robot_id})
        level = _TOPIC_LEVEL.fullmatch(cfg.robot_id.path or "")
        # The common case, a bare topic level, skips the mapping machinery.
        self._level = int(level.group(1)) if level and cfg.robot_id.model_fields_set == {"path"} else None
        self.state = StateNormalizer(cfg.state) if cfg.state is not None else None
        self.telemetry = TelemetryNormalizer(cfg.telemetry) if cfg.telemetry else None
        self.presence = compile_mapping({"presence": cfg.presence}) if cfg.presence is not None else None
        self._presence_raw = compile_path(cfg.presence.path) if cfg.presence and cfg.presence.path else None
        self.replace = cfg.replace
        self.derive = derive
        self.after = after
        self.admit = admit
        self.last_seen = last_seen
        self._robots: dict[str, RobotHandle] = {}

    def robot_id(self, doc: Any, ctx: Mapping[str, Any]) -> str:
        """The robot id of a message; raises RobotIdError."""
        if self._level is not None:
            try:
                value = ctx["topic"][self._level]
            except IndexError:
                raise RobotIdError(f"no robot id: the topic has no level {self._level}") from None
            if not value:
                raise RobotIdError(f"no robot id: topic level {self._level} is empty")
            return str(value)
        try:
            value = self._robot_id(doc, ctx).get("robot_id")
        except MappingError as exc:
            raise RobotIdError(f"no robot id: {exc}") from None
        if value is None or isinstance(value, dict | list):
            raise RobotIdError(f"no robot id (got {value!r})")
        return str(value)

    def _robot(self, robot_id: str) -> RobotHandle:
        handle = self._robots.get(robot_id)
        if handle is None:
            try:
                keys.check_segment(robot_id, "robot id")
            except ValueError as exc:
                raise RobotIdError(str(exc)) from None
            handle = self._robots[robot_id] = self.context.robot(robot_id)
        return handle

    def handle(self, msg: Incoming, ctx: Mapping[str, Any]) -> None:
        """Map one message and publish what it yields; problems are counted, never raised.

        ``ctx`` holds the topic's levels (``$topic[n]``) and name (``$topic_name``); it is shared by
        every message on that topic and not changed here.
        """
        try:
            doc = self.decode(msg.payload, msg.oversize or None)
        except PayloadError as exc:
            self._reject_undecodable(msg, ctx, exc)
            return
        try:
            robot = self._robot(self.robot_id(doc, ctx))
        except RobotIdError as exc:
            self.context.reject(exc.category, f"{msg.topic}: {exc}")
            return
        except RobotRefused:  # one past max_robots: counted and logged there
            return
        if self.admit is not None and (refusal := self.admit(robot, doc, ctx)) is not None:
            reject = robot.reject if refusal.own else self.context.reject
            reject(refusal.category, f"{msg.topic}: {refusal.why}")
            return
        if self.last_seen is not None:
            self.last_seen[robot] = time.monotonic()
        if self.derive is not None:
            try:
                ctx = {**ctx, **self.derive(doc)}
            except Exception as exc:  # a profile hook must not take the connector down
                robot.reject("mapping", f"{msg.topic}: {type(exc).__name__}: {exc}")
                return
        if self.state is not None or self.telemetry is not None:
            if not robot.ingest(doc, state=self.state, telemetry=self.telemetry, ctx=ctx, replace=self.replace):
                return
        else:
            robot.counters.receive()
        if self.presence is not None:
            self._apply_presence(robot, doc, ctx, msg.topic)
        if self.after is not None:
            self.after(robot, doc, ctx)

    def _reject_undecodable(self, msg: Incoming, ctx: Mapping[str, Any], exc: PayloadError) -> None:
        try:  # the robot id may come from the topic alone: then the robot gets the blame
            robot = self._robot(self.robot_id(None, ctx))
        except RobotIdError:
            self.context.reject(exc.category, f"{msg.topic}: {exc}")
            return
        except RobotRefused:
            return
        robot.reject(exc.category, f"{msg.topic}: {exc}")

    def _apply_presence(self, robot: RobotHandle, doc: Any, ctx: Mapping[str, Any], topic: str) -> None:
        assert self.presence is not None
        try:
            value = self.presence(doc, ctx).get("presence")
        except MappingError as exc:
            robot.reject("presence", f"{topic}: {exc}", counted=True)
            return
        if value is None:
            return
        raw = self._presence_raw(doc, ctx) if self._presence_raw else value
        if not isinstance(raw, str | int | float | bool):
            raw = value
        reason = f"{topic}: {raw}"
        text = str(value).strip().lower()
        if text in _ONLINE:
            robot.set_online(reason)
        elif text in _OFFLINE:
            robot.set_offline(reason)
        else:
            robot.reject("presence", f"{topic}: presence value {value!r} is neither online nor offline", counted=True)
