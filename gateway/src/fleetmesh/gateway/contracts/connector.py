"""The connector contract, and what the runtime hands a connector to talk to the bus.

A connector plugin subclasses :class:`Connector`::

    class MyConnector(Connector):
        type_name = "my"            # the `type:` of its config block
        protocol = "my-protocol"
        Config = MyConfig           # a ConnectorConfig subclass

        async def run(self, context):           # until cancelled; raising = crash, restarted with backoff
            robot = context.robot("r1")
            while True:
                doc = await self.read()
                robot.ingest(doc, state=self.state_map)

        async def handle_command(self, robot, command):
            return reply(command, CommandStatus.SUCCEEDED)

The runtime answers the robot's ``cmd`` queryable, refuses commands from
platforms that may not send them, replies ``unreachable`` at once for a robot
that is offline, ``timeout`` past the deadline and ``failed`` when the handler
raises; the handler only does the vendor part.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, ClassVar, Generic, NoReturn, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import ConnectorConfig, GatewaySection
from fleetmesh.gateway.contracts.commands import CommandPath, reply
from fleetmesh.gateway.errors import ConnectorError, contained, failure
from fleetmesh.gateway.infra.bus import Bus, encoding_for
from fleetmesh.gateway.infra.counters import Counters, GatewayStats
from fleetmesh.gateway.infra.logformat import log_fields
from fleetmesh.gateway.lang.encoded import DirectJson, Encoded, EncodedTelemetry
from fleetmesh.gateway.lang.mapping import MappingError, merge_fields
from fleetmesh.gateway.lang.normalize import StateNormalizer, TelemetryNormalizer
from fleetmesh.gateway.lang.onchange import ChangeFilter
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import (
    SCHEMA_VERSION,
    Command,
    CommandReply,
    CommandStatus,
    OccupancyGrid,
    OperationalState,
    Presence,
    PresenceStatus,
    RobotState,
    Telemetry,
)

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.tap import PublishTap
    from fleetmesh.gateway.infra.bus import Declared
    from fleetmesh.gateway.infra.lvc import LastValueCache
    from fleetmesh.gateway.infra.site import SiteFrames

_validate_robot_state = RobotState.__pydantic_validator__.validate_python
_state_json = DirectJson(RobotState)

__all__ = [
    "MAX_MESSAGE_BYTES",
    "Connector",
    "ConnectorContext",
    "RobotHandle",
    "RobotRefused",
    "command_context",
    "reply",
]

OFFLINE_LINES = 10
"""Robots a connector's :meth:`ConnectorContext.all_offline` logs one by one; the rest in one line."""
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
"""Largest state or telemetry message a robot publishes, as JSON; a larger one is rejected (``too_large``)."""

log = logging.getLogger(__name__)


class RobotRefused(ConnectorError, ValueError):
    """:meth:`ConnectorContext.robot` would not make a robot of an id; the message was already counted
    under ``rejected.<category>`` (``robot_id``: not a usable key segment; ``max_robots``: one too many)."""

    def __init__(self, message: str, category: str):
        super().__init__(message)
        self.category = category


def _preview(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def command_context(command: Command, variables: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What command templates see: the action's fields at the top (a custom action's ``params`` too), over
    them the robot's ``variables`` (its ``robot_id``, ``fleet``, config vars), and over everything ``id``,
    ``robot_id``, ``fleet``, ``action`` (its name) and ``command`` (the whole command). What the command's
    sender chose never overrides what names the robot: ``{"robot_id": "r2"}`` (or a param named like one of
    the robot's vars) in a command to r1 must not render r2's topic or path."""
    action = command.action.model_dump(mode="json")
    ctx: dict[str, Any] = dict(action)
    if action.get("type") == "custom":
        ctx.update(action.get("params") or {})
    ctx.update(variables or {})
    ctx.update(
        id=command.id,
        robot_id=command.robot_id,
        fleet=command.fleet,
        action=action.get("name") if action.get("type") == "custom" else action.get("type"),
        command=command.model_dump(mode="json"),
    )
    return ctx


class RobotHandle:
    """One robot as the bus sees it: its keys, presence, last state and counters."""

    def __init__(self, context: ConnectorContext, fleet: str, robot_id: str):
        self.context = context
        self.fleet = keys.check_segment(fleet, "fleet")
        self.robot_id = keys.check_segment(robot_id, "robot id")
        self.prefix = keys.robot(fleet, robot_id)
        self.state_key = keys.state(fleet, robot_id)
        self.counters: Counters = context.stats.robot(context.name, fleet, robot_id)
        self.online = False
        self.failures = 0
        self.down = False
        """``offline_after`` attempts in a row failed; :meth:`succeeded` ends it."""
        self._last_state: RobotState | Encoded[RobotState] | None = None
        self.fields: dict[str, Any] = {}
        self._parts: dict[object, dict[str, Any]] = {}
        self._telemetry_keys: dict[str, str] = {}
        self._token: Declared | None = None
        self._offline_published = False
        self.vars: dict[str, Any] = {"robot_id": robot_id, "fleet": fleet}
        self.log_extra = {"connector": context.name, "robot": f"{fleet}/{robot_id}"}
        """What this robot's log records carry (the JSON log's fields)."""
        cfg = context.config
        self._state_ids = {"robot_id": self.robot_id, "fleet": self.fleet}
        self._state_defaults = {k: v for k, v in (("vendor", cfg.vendor), ("model", cfg.model)) if v}
        # the first fields of the state's JSON (STATE_HEAD, in order), which every mapped state starts with
        self._state_head = {"schema_version": SCHEMA_VERSION, **self._state_ids, **self._state_defaults}
        self._changes = ChangeFilter(cfg.publish.heartbeat) if cfg.publish.on_change else None

    @property
    def last_state(self) -> RobotState | None:
        """The state last published (its model is built on first use after each publish)."""
        last = self._last_state
        if isinstance(last, Encoded):
            last = self._last_state = last.model()
        return last

    @last_state.setter
    def last_state(self, state: RobotState | None) -> None:
        self._last_state = state

    # ------------------------------------------------------------------ presence

    def set_online(self, reason: str = "connected") -> None:
        """Mark the robot reachable: liveliness token and an online Presence (idempotent)."""
        self.succeeded()
        if self.online:
            return
        self.online = True
        self._offline_published = False
        self._token = self.context.bus.token(self.prefix)
        self._presence(PresenceStatus.ONLINE, reason)
        self.context.log.info("%s/%s online: %s", self.fleet, self.robot_id, reason, extra=self.log_extra)

    def set_offline(self, reason: str, *, log: bool = True) -> bool:
        """Mark the robot unreachable: token withdrawn, offline Presence and an offline RobotState; logged
        when it was online (unless ``log`` is False: its connector says it for many at once)."""
        if self._offline_published:
            return False
        self._offline_published = True
        was_online = self.online
        self.online = False
        if self._token is not None:
            self.context.bus.undeclare(self._token)
            self._token = None
        self._presence(PresenceStatus.OFFLINE, reason)
        base = self.last_state or RobotState(robot_id=self.robot_id, fleet=self.fleet)
        state = base.model_copy(update={"operational_state": OperationalState.OFFLINE, "timestamp": datetime.now(UTC)})
        self.last_state = state
        self.context.publish(self.state_key, state)
        if self._changes is not None:  # back online, its first state and readings go out whatever they say
            self._changes.clear()
        if was_online and log:
            self.context.log.warning("%s/%s offline: %s", self.fleet, self.robot_id, reason, extra=self.log_extra)
        return was_online

    def failure(self, reason: str, category: str = "unreachable") -> None:
        """One failed attempt to reach the robot; offline after ``offline_after`` in a row."""
        self.failures += 1
        self.counters.fail(category)
        self.counters.error(reason)
        self.context.ratelog.warning(
            f"{self.prefix}:{category}",
            "%s/%s: %s",
            self.fleet,
            self.robot_id,
            reason,
            extra={**self.log_extra, "category": category},
        )
        if self.failures >= self.context.config.offline_after:
            self.down = True
            self.set_offline(f"{self.failures} attempts failed: {reason}")

    def succeeded(self) -> bool:
        """One attempt reached the robot: its failures are forgotten. True when that ends a :attr:`down`
        spell (a recovery: time to reset a backoff)."""
        self.failures = 0
        recovered, self.down = self.down, False
        return recovered

    def _presence(self, status: PresenceStatus, reason: str) -> None:
        self.context.publish(
            keys.presence(self.fleet, self.robot_id),
            Presence(
                robot_id=self.robot_id,
                fleet=self.fleet,
                status=status,
                reason=reason,
                connector=self.context.name,
                protocol=self.context.protocol,
            ),
        )

    # ------------------------------------------------------------------ data

    def reject(self, category: str, detail: str, *, counted: bool = False, n: int = 1) -> None:
        """Count (as received and rejected) and log (rate-limited) a payload that could not be used (``n``
        of them, said in one line); ``counted``: the payload was already counted as received (a part of
        it failed)."""
        if not counted:
            self.counters.receive(n)
        self.counters.reject(category, n)
        self.counters.error(f"{category}: {detail}")
        self.context.ratelog.warning(
            f"{self.prefix}:{category}",
            "%s/%s: rejected (%s): %s",
            self.fleet,
            self.robot_id,
            category,
            detail,
            extra={**self.log_extra, "category": category},
        )

    def ingest(
        self,
        doc: Any,
        *,
        state: StateNormalizer | None = None,
        telemetry: TelemetryNormalizer | None = None,
        ctx: Mapping[str, Any] | None = None,
        replace: bool = False,
    ) -> bool:
        """Map a vendor document and publish what it yields; False (counted, logged) when it doesn't fit.

        Each normalizer owns the fields it maps: the state is the latest
        fields of every normalizer that fed this robot, merged (several
        endpoints or topics can each feed part of a state). ``replace`` drops
        the other normalizers' fields.
        """
        self.counters.receive()
        variables = {**self.vars, **ctx} if ctx else self.vars
        try:
            combined = self._map_state(state, doc, variables, replace) if state is not None else None
            messages = telemetry(doc, variables, robot_id=self.robot_id, fleet=self.fleet) if telemetry else []
        except MappingError as exc:
            self.reject(exc.reason, str(exc), counted=True)
            return False
        if combined is not None:  # the state's fields are kept only once the whole message is good
            self.publish_state(self._keep(combined))
        for t in messages:
            self.publish_telemetry(t)
        return True

    def update(self, fields: Mapping[str, Any]) -> bool:
        """Merge already-mapped state fields over the ones this call fed before, and publish.

        For connectors that learn a state piece by piece (a line protocol: one
        line the pose, the next the battery). False (counted, logged) when the
        result does not validate; the fields stay as they were.
        """
        self.counters.receive()
        try:
            combined = self._combine(self, merge_fields(self._parts.get(self, {}), fields), False)
        except MappingError as exc:
            self.reject(exc.reason, str(exc), counted=True)
            return False
        self.publish_state(self._keep(combined))
        return True

    def _map_state(
        self, state: StateNormalizer, doc: Any, variables: Mapping[str, Any], replace: bool
    ) -> tuple[Encoded[RobotState], dict[object, dict[str, Any]], dict[str, Any]]:
        """:meth:`_combine` of ``state``'s fields of ``doc``; when they alone make the state (no other
        source fed it), written by the normalizer from what its mapping tested (see StateNormalizer.encode)."""
        parts = self._parts
        if replace or not parts or (len(parts) == 1 and state in parts):
            fields, data = state.encode(doc, variables, self._state_head)
            if data is not None:
                return Encoded(RobotState, data), {state: fields}, fields
            return self._combine(state, fields, replace)
        return self._combine(state, state.partial(doc, variables), replace)

    def _combine(
        self, source: object, fields: dict[str, Any], replace: bool
    ) -> tuple[Encoded[RobotState], dict[object, dict[str, Any]], dict[str, Any]]:
        """Validate the state made of ``source``'s new fields and every other source's latest ones:
        the state, and the parts and merged fields that :meth:`_keep` keeps."""
        parts = {} if replace else dict(self._parts)
        parts[source] = fields
        merged = fields
        if len(parts) > 1:  # several sources (endpoints, topics) each own their fields
            merged = {}
            for part in parts.values():
                merged = merge_fields(merged, part)
        return self._validate_state(merged), parts, merged

    def _keep(
        self, combined: tuple[Encoded[RobotState], dict[object, dict[str, Any]], dict[str, Any]]
    ) -> Encoded[RobotState]:
        state, self._parts, self.fields = combined
        return state

    def _validate_state(self, fields: dict[str, Any]) -> Encoded[RobotState]:
        doc = {**self._state_defaults, **fields, **self._state_ids}
        data = _state_json(doc)  # plain fields: valid by construction, no model needed
        if data is not None:
            return Encoded(RobotState, data)
        try:
            return Encoded.of(_validate_robot_state(doc))
        except ValidationError as exc:
            raise MappingError.invalid(exc) from None

    def publish_state(self, state: RobotState | Encoded[RobotState]) -> None:
        """Publish a RobotState, or its JSON (and count it normalized); the robot is online from then on.

        A robot registered in a site frame gets its ``site_pose`` added here (its JSON decoded for that).
        One past :data:`MAX_MESSAGE_BYTES` is rejected (counted, logged rate-limited) and changes nothing."""
        site = self.context.site
        if site is not None and site.registered(self.fleet, self.robot_id):
            state = site.place(state if isinstance(state, RobotState) else state.model())
        encoded = self._within_bounds(self.state_key, state)
        if encoded is None:
            return
        self._last_state = state
        if self.failures or self.down or not self.online:  # else set_online() would change nothing
            self.set_online()
        self._publish_data(self.state_key, encoded)

    def publish_telemetry(self, telemetry: Telemetry | EncodedTelemetry) -> None:
        """Publish a Telemetry message (a model or its JSON) under this robot (past :data:`MAX_MESSAGE_BYTES`:
        rejected)."""
        key = self._telemetry_keys.get(telemetry.name)
        if key is None:
            key = self._telemetry_keys[telemetry.name] = keys.telemetry(self.fleet, self.robot_id, telemetry.name)
        encoded = self._within_bounds(key, telemetry)
        if encoded is None:
            return
        self.set_online()
        self._publish_data(key, encoded)

    def _within_bounds(self, key: str, message: BaseModel | Encoded[Any]) -> Encoded[Any] | None:
        """``message`` as its JSON (what the bus sends anyway), or None when that is too large for the bus: a
        plugin's 10 MB state went to every subscriber, the last-value cache and each platform's buffer."""
        encoded = message if isinstance(message, Encoded) else Encoded.of(message)
        if len(encoded.data) > MAX_MESSAGE_BYTES:
            what = key.rsplit("/", 1)[-1] if key != self.state_key else "state"
            self.reject("too_large", f"{what} of {len(encoded.data)} bytes (at most {MAX_MESSAGE_BYTES})", counted=True)
            return None
        return encoded

    def _publish_data(self, key: str, message: Encoded[Any]) -> None:
        if self._changes is not None and not self._changes.admit(key, message.data):
            self.counters.unchange()
            return
        self.context.publish(key, message)
        self.counters.normalize()

    def publish_map(self, grid: OccupancyGrid) -> None:
        """Publish this robot's map."""
        self.context.publish(keys.map_(self.fleet, self.robot_id), grid)

    # ------------------------------------------------------------------ commands

    async def answer_command(self, query: zenoh.Query) -> None:
        """Answer one get on this robot's ``cmd`` key with its CommandReply (through the command path)."""
        result = await self.context.commands.from_bus(
            self,
            query.payload.to_bytes() if query.payload else b"",
            query.attachment.to_string() if query.attachment else None,
        )
        query.reply(str(query.key_expr), result.model_dump_json(exclude_none=True), encoding=encoding_for(CommandReply))

    def close(self) -> None:
        """Withdraw the robot's token."""
        if self._token is not None:
            self.context.bus.undeclare(self._token)
            self._token = None
        self.online = False


class ConnectorContext:
    """What the runtime gives a running connector: robots, logging, counters, the bus."""

    def __init__(
        self,
        connector: Connector[Any],
        bus: Bus,
        stats: GatewayStats,
        gateway: GatewaySection,
        cache: LastValueCache | None = None,
        commands: CommandPath | None = None,
        site: SiteFrames | None = None,
        tap: PublishTap | None = None,
    ):
        self.connector = connector
        self.config: ConnectorConfig = connector.config
        self.name: str = connector.config.name or connector.type_name
        self.protocol = connector.protocol
        self.bus = bus
        self.stats = stats
        self.gateway = gateway
        self.cache = cache
        self.site = site
        self.tap = tap
        """The runtime's publish tap (egresses hear what this connector publishes through it)."""
        self.counters = stats.connector(self.name)
        self.log = logging.getLogger(f"fleetmesh.connector.{self.name}")
        self.ratelog = RateLimitedLog(self.log, gateway.log_interval)
        self.robots: dict[tuple[str, str], RobotHandle] = {}
        self.on_publish: list[Callable[[str, BaseModel, bytes], None]] = []
        """Hooks handed every published message as a model (tests and tools; egresses use the tap)."""
        self.commands = commands or CommandPath(
            bus,
            None,
            {self.name: self},
            lambda: gateway.command_timeout,
            gateway.log_interval,
            max_per_robot=gateway.max_commands_per_robot,
            max_per_platform=gateway.max_commands_per_platform,
        )
        """The gateway's one command path (alone, without a runtime: this context's robots, no platforms)."""
        # one command queryable per fleet, not per robot: each callback queryable costs Zenoh a thread
        self._cmd_queryables: dict[str, Declared] = {}

    def robot(self, robot_id: str, fleet: str | None = None) -> RobotHandle:
        """The handle of a robot (created on first use; its commands are answered from then on).

        Raises :class:`RobotRefused`, already counted and logged (rate-limited), for an id that cannot
        be a key segment (``a/b``, ``*``, ``$*``, empty, not ASCII) or past the connector's ``max_robots``.
        """
        fleet = fleet or self.config.fleet
        handle = self.robots.get((fleet, robot_id))
        if handle is None:
            for value, what in ((fleet, "fleet"), (robot_id, "robot id")):
                if not isinstance(value, str) or not keys.is_segment(value):
                    self._refuse(
                        "robot_id",
                        f"{what} {_preview(value)} is not a valid key segment: "
                        f"use letters, digits, '_', '.', '-' (at most {keys.MAX_SEGMENT})",
                    )
            if len(self.robots) >= self.config.max_robots:
                self._refuse(
                    "max_robots",
                    f"robot {fleet}/{robot_id} refused: this connector serves "
                    f"max_robots={self.config.max_robots} already",
                )
            handle = RobotHandle(self, fleet, robot_id)
            self.robots[(fleet, robot_id)] = handle
            if fleet not in self._cmd_queryables:
                self._cmd_queryables[fleet] = self.bus.queryable(
                    keys.fleet_cmds(fleet), self._answer_command, exact=True
                )
        return handle

    def _refuse(self, category: str, detail: str) -> NoReturn:
        self.reject(category, detail)
        raise RobotRefused(detail, category)

    async def _answer_command(self, query: zenoh.Query) -> None:
        parsed = keys.parse_robot_key(str(query.key_expr))
        handle = self.robots.get((parsed.fleet, parsed.robot_id)) if parsed else None
        if handle is not None:  # robots of other connectors or gateways are theirs to answer
            await handle.answer_command(query)

    def publish(self, key: str, message: BaseModel | Encoded[Any]) -> None:
        """Publish on the bus and remember it in the last-value cache."""
        data = self.bus.publish(key, message)
        if self.cache is not None:
            kind = message.kind if isinstance(message, Encoded) else type(message)
            self.cache.update(key, data, encoding_for(kind))
        if self.tap is not None:
            self.tap.published(key, message)
        if self.on_publish:
            model = message.model() if isinstance(message, Encoded) else message
            for hook in self.on_publish:
                hook(key, model, data)

    def reject(self, category: str, detail: str) -> None:
        """Count and log (rate-limited) a message that names no robot (undecodable, unknown sender)."""
        self.counters.receive()
        self.counters.reject(category)
        self.counters.error(f"{category}: {detail}")
        self.ratelog.warning(
            f"{self.name}:{category}",
            "%s: rejected (%s): %s",
            self.name,
            category,
            detail,
            extra={"connector": self.name, "category": category},
        )

    def all_offline(self, reason: str) -> None:
        """Publish every robot of this connector as offline (its connection is gone); the first
        :data:`OFFLINE_LINES` that were online are logged one by one, the rest in one line."""
        went = 0
        for handle in self.robots.values():
            went += handle.set_offline(reason, log=went < OFFLINE_LINES)
        if went > OFFLINE_LINES:
            self.log.warning("%d more robots of %s offline: %s", went - OFFLINE_LINES, self.name, reason)

    def close(self) -> None:
        """Withdraw every robot's token and the command queryables."""
        for handle in self.robots.values():
            handle.close()
        for queryable in self._cmd_queryables.values():
            self.bus.undeclare(queryable)
        self._cmd_queryables.clear()

    async def dispatch(self, robot: RobotHandle, payload: bytes, issuer: str | None) -> CommandReply:
        """A command's bytes to its reply, as a ``get`` on the robot's ``cmd`` key with attachment ``issuer``
        (through the gateway's one command path: parsed, authorised, executed)."""
        return await self.commands.from_bus(robot, payload, issuer)

    async def execute(self, robot: RobotHandle, command: Command) -> CommandReply:
        """An authorised command, as it is: into the robot's own frame (a site pose), within its limits, to the
        connector. The command path calls it; it neither parses nor authorises again."""
        local, why = command, None
        if self.site is not None:
            last = robot.last_state
            on_map = last.pose.frame_id if last is not None and last.pose is not None else None
            local, why = self.site.localize(command, on_map)
        if why:
            return reply(command, CommandStatus.REJECTED, why)
        if (beyond := self.config.limits.violation(local.action)) is not None:
            self.ratelog.warning(
                f"{robot.prefix}:limits",
                "refused command %.100s to %s/%s: %s",
                command.id,
                robot.fleet,
                robot.robot_id,
                beyond,
            )
            return reply(command, CommandStatus.REJECTED, f"beyond the limits of {self.name}: {beyond}")
        if not robot.online:
            return reply(command, CommandStatus.UNREACHABLE, f"{robot.fleet}/{robot.robot_id} is offline")
        return await self._execute(robot, local)

    async def _execute(self, robot: RobotHandle, command: Command) -> CommandReply:
        timeout = self.gateway.command_timeout
        if command.deadline is not None:  # it can only shorten the gateway's bound, never lengthen it
            left = (command.deadline - datetime.now(UTC)).total_seconds()
            if left <= 0:
                return reply(command, CommandStatus.TIMEOUT, "deadline already passed")
            timeout = min(timeout, left)
        try:
            # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancellation (CPython gh-86296)
            async with asyncio.timeout(timeout):
                with log_fields(**robot.log_extra):  # what the handler logs names the robot
                    # contained: a handler's SystemExit or KeyboardInterrupt ended the gateway
                    result = await contained(self.connector.handle_command(robot, command))
        except TimeoutError:
            return reply(command, CommandStatus.TIMEOUT, f"no outcome within {timeout:.1f} s")
        except Exception as exc:
            self.log.error(
                "command %.100s to %s/%s failed",
                command.id,
                robot.fleet,
                robot.robot_id,
                exc_info=exc,
                extra={**robot.log_extra, "category": "command_failed"},
            )
            return reply(command, CommandStatus.FAILED, failure(exc))
        if not isinstance(result, CommandReply):  # the platform got a bare query error, and nobody a word
            self.ratelog.error(
                f"{robot.prefix}:bad_reply",
                "connector %s answered command %.100s with %s, not a CommandReply",
                self.name,
                command.id,
                type(result).__name__,
                extra={**robot.log_extra, "category": "command_failed"},
            )
            return reply(command, CommandStatus.FAILED, f"{self.name} answered {type(result).__name__}, not a reply")
        if (result.id, result.fleet, result.robot_id) != (command.id, command.fleet, command.robot_id):
            # a platform matches replies by id: another command's outcome would be taken for this one's
            other = f"{result.id:.100}' to {result.fleet:.100}/{result.robot_id:.100}"
            self.ratelog.error(
                f"{robot.prefix}:bad_reply",
                "connector %s answered command %.100s with the reply of command '%s",
                self.name,
                command.id,
                other,
                extra={**robot.log_extra, "category": "command_failed"},
            )
            return reply(command, CommandStatus.FAILED, f"{self.name} answered with the reply of command '{other}")
        return result


ConfigT = TypeVar("ConfigT", bound=ConnectorConfig)
"""The config model of a connector plugin (its ``Config``)."""


class Connector(Generic[ConfigT]):
    """Base class of every connector plugin; see the module docstring.

    Parametrised by its config model, ``class MyConnector(Connector[MyConfig])``, ``self.config`` is
    typed as that model (the runtime builds the connector from the block its ``Config`` validated).
    """

    type_name: ClassVar[str] = ""
    protocol: ClassVar[str] = ""
    Config: ClassVar[type[ConnectorConfig]] = ConnectorConfig

    def __init__(self, config: ConfigT):
        self.config: ConfigT = config
        self.name = config.name or self.type_name

    async def run(self, context: ConnectorContext) -> None:
        """Serve the robots until cancelled. Raising is a crash: the runtime restarts it with backoff."""
        raise NotImplementedError

    def actions_of(self, robot: RobotHandle) -> list[str] | None:
        """The action names this connector takes for ``robot`` (an egress's VDA 5050 factsheet lists them);
        None when it cannot tell. By default its ``supported_actions``, else its config's ``commands``."""
        listed = getattr(self, "supported_actions", None)
        if listed is not None:
            return list(listed)
        commands = getattr(self.config, "commands", None)
        return list(commands) if isinstance(commands, dict) else None

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        """Carry out one command on an online robot; by default every command is refused."""
        return reply(command, CommandStatus.REJECTED, f"{self.type_name} connector does not take commands")

    async def close(self) -> None:
        """Release connections; called once when the gateway stops."""

    async def __aenter__(self) -> Connector[ConfigT]:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
