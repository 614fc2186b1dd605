"""The one command path: every command parsed once, authorised once, routed once.

Commands come in two ways:

* :meth:`CommandPath.from_bus`: a ``get`` on a robot's ``cmd`` key that this
  gateway serves (its attachment carries the platform's credentials);
* :meth:`CommandPath.from_platform`: an egress on behalf of its platform (an
  MQTT topic, an HTTP endpoint, the dashboard), the platform being the issuer.

Either way the command is parsed once (a :class:`~fleetmesh.schemas.Command`
object goes through as it is), judged once by the
:class:`~fleetmesh.gateway.infra.routing.Authorizer`, and then handed, still the
same object, to the connector that serves the robot
(:meth:`~fleetmesh.gateway.contracts.connector.ConnectorContext.execute`), or, for a
robot of another gateway, sent over the bus once (whose gateway judges it
again: it trusts no one).

Commands in flight are bounded (:class:`InFlight`), per issuing platform and robot and per platform: past
``gateway.max_commands_per_robot`` or ``gateway.max_commands_per_platform`` an authorised command is answered
``rejected`` (``busy: ...``) at once, counted in :attr:`CommandPath.busy` and logged rate-limited, so a flood of
slow commands (a robot that takes long to answer) holds a bounded number of tasks and queries, and other
platforms and robots are not affected. Every entry (bus queries, MQTT, webhook, dashboard) passes here.

Egresses may watch the commands to robots their platform may read (whoever
sent them): an observer is called with ``(command, None)`` once the command is
authorised and on its way, and with ``(command, reply)`` when its outcome is
known.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Mapping
from typing import TYPE_CHECKING, Protocol, TypeVar

from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.errors import plugin_code
from fleetmesh.gateway.infra.bus import Bus, Message, QueryError, encoding_for
from fleetmesh.gateway.infra.routing import (
    Authorizer,
    PlatformConfig,
    claimed_id,
    claimed_platform,
    credentials,
)
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import Command, CommandReply, CommandStatus

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.connector import ConnectorContext, RobotHandle

__all__ = ["CommandObserver", "CommandPath", "InFlight", "command_id", "parse_command", "reply", "reply_of"]

log = logging.getLogger(__name__)

CommandObserver = Callable[[Command, CommandReply | None], None]
"""``(command, None)`` when an authorised command sets off, ``(command, reply)`` when its outcome is known."""


class _MayRead(Protocol):
    def __call__(self, fleet: str, robot_id: str) -> bool: ...


MAX_REPLY_MESSAGE = 2000
"""Longest reply message, in characters: past it the message is cut, saying so. What a robot says (an
error body, a service's text, a line) goes into messages, and a reply must not carry megabytes of it to
every platform and log."""


def reply(command: Command, status: CommandStatus, message: str = "") -> CommandReply:
    """A CommandReply to ``command``; a ``message`` longer than :data:`MAX_REPLY_MESSAGE` is cut."""
    if len(message) > MAX_REPLY_MESSAGE:
        message = f"{message[:MAX_REPLY_MESSAGE]}... (cut, {len(message)} characters)"
    return CommandReply(id=command.id, robot_id=command.robot_id, fleet=command.fleet, status=status, message=message)


def command_id(payload: bytes) -> str:
    """The id of a command that did not validate, when it has a readable one (so that its sender can
    match the rejection); ``?`` otherwise."""
    try:
        doc = json.loads(payload)  # the stdlib: it reads the NaN that made the command invalid
    except (ValueError, RecursionError):
        return "?"
    cid = doc.get("id") if isinstance(doc, dict) else None
    return cid if isinstance(cid, str) and 0 < len(cid) <= 200 else "?"


def parse_command(payload: bytes | Command, *, echo_id: bool = True) -> Command | CommandReply:
    """The Command of a payload (a Command as it is), or the ``rejected`` reply saying why it is none (with
    the payload's readable id when ``echo_id``, else ``?``).

    Strict: a number must be a JSON number and a text a JSON string (lax parsing made ``"linear": true`` a
    speed of 1 m/s and ``"x": "1e3"`` a kilometre); a time is an ISO 8601 string."""
    if isinstance(payload, Command):
        return payload
    try:
        return Command.model_validate_json(payload, strict=True)
    except ValidationError as exc:
        return CommandReply(
            id=command_id(payload) if echo_id else "?",
            status=CommandStatus.REJECTED,
            message=f"malformed command: {_first_error(exc)}",
        )


def reply_of(command: Command, answers: list[Message]) -> CommandReply:
    """The reply to ``command`` among the answers to its get on its ``cmd`` key (Zenoh keeps one per key):
    ``unreachable`` when nobody answered, ``failed`` (saying why) when the answer is no CommandReply
    (whoever answered that key is no gateway)."""
    if not answers:
        return reply(command, CommandStatus.UNREACHABLE, f"no gateway serves {command.fleet}/{command.robot_id}")
    try:
        return answers[0].model(CommandReply)
    except ValidationError as exc:
        why = _first_error(exc)
        return reply(command, CommandStatus.FAILED, f"unreadable answer for {command.fleet}/{command.robot_id}: {why}")


def _first_error(exc: ValidationError) -> str:
    """The first problem of ``exc``: ``where: what`` (``what`` alone for the whole document)."""
    err = exc.errors()[0]
    where = ".".join(map(str, err["loc"]))
    return f"{where}: {err['msg']}" if where else str(err["msg"])


_Slot = tuple[str, str, str]
"""What a command in flight is counted under: its issuing platform ("" for none), fleet and robot."""


class InFlight:
    """Commands being carried out, counted by issuing platform and robot and by platform, each kept within
    its bound (what a flood of slow commands can hold). Counts at zero are forgotten, so robot names that
    come and go do not accumulate."""

    def __init__(self, per_robot: int, per_platform: int):
        self.per_robot = per_robot
        self.per_platform = per_platform
        self._robots: Counter[_Slot] = Counter()
        self.platforms: Counter[str] = Counter()
        """Commands in flight by issuing platform ("" for commands without one)."""

    def take(self, slot: _Slot) -> str | None:
        """Count a command in flight under ``slot``: None when taken, else why not (nothing counted)."""
        platform, fleet, robot_id = slot
        who = f"platform {platform!r}" if platform else "no platform"
        if (n := self._robots[slot]) >= self.per_robot:
            return f"{n} commands in flight from {who} to {fleet}/{robot_id} (gateway.max_commands_per_robot)"
        if (n := self.platforms[platform]) >= self.per_platform:
            return f"{n} commands in flight from {who} (gateway.max_commands_per_platform)"
        self._robots[slot] += 1
        self.platforms[platform] += 1
        return None

    def release(self, slot: _Slot) -> None:
        """A command taken under ``slot`` is done."""
        _decrement(self._robots, slot)
        _decrement(self.platforms, slot[0])


K = TypeVar("K")


def _decrement(counts: Counter[K], key: K) -> None:
    counts[key] -= 1
    if counts[key] <= 0:
        del counts[key]


class CommandPath:
    """Parses, authorises and routes every command of one gateway; see the module docstring.

    ``contexts`` is the runtime's live mapping of connector contexts (robots are looked up in it at each
    command); ``command_timeout`` gives the gateway's current command timeout (it may change on a reload);
    ``max_per_robot`` and ``max_per_platform`` bound the commands in flight (:class:`InFlight`).
    """

    def __init__(
        self,
        bus: Bus,
        authorizer: Authorizer | None,
        contexts: Mapping[str, ConnectorContext],
        command_timeout: Callable[[], float],
        log_interval: float = 10.0,
        *,
        max_per_robot: int,
        max_per_platform: int,
    ):
        self.bus = bus
        self.authorizer = authorizer
        self.contexts = contexts
        self.command_timeout = command_timeout
        self.parsed = 0
        """Commands parsed from bytes so far (each command is parsed once)."""
        self.in_flight = InFlight(max_per_robot, max_per_platform)
        self.busy: Counter[str] = Counter()
        """Commands answered ``busy`` (past a bound of :attr:`in_flight`), by issuing platform ("" for none)."""
        self._observers: list[tuple[_MayRead, CommandObserver]] = []
        self._ratelog = RateLimitedLog(log, log_interval)

    # ------------------------------------------------------------------ observers

    def observe(self, may_read: _MayRead, observer: CommandObserver) -> Callable[[], None]:
        """Call ``observer`` for the commands to robots ``may_read`` admits; returns what stops it."""
        entry = (may_read, observer)
        self._observers.append(entry)
        return lambda: self._observers.remove(entry) if entry in self._observers else None

    def _notify(self, command: Command, result: CommandReply | None) -> None:
        for may_read, observer in list(self._observers):
            try:
                if may_read(command.fleet, command.robot_id):
                    with plugin_code():  # an egress's: its sys.exit() lost the command's reply
                        observer(command, result)
            except Exception as exc:  # an observer's bug stays its own
                self._ratelog.error("observer", "a command observer failed on %s: %r", command.id, exc)

    # ------------------------------------------------------------------ entries

    def _parse(self, payload: bytes | Command, echo_id: bool = True) -> Command | CommandReply:
        if not isinstance(payload, Command):
            self.parsed += 1
        return parse_command(payload, echo_id=echo_id)

    async def from_bus(self, robot: RobotHandle, payload: bytes, attachment: str | None) -> CommandReply:
        """A command from a ``get`` on ``robot``'s ``cmd`` key, with the query's attachment."""
        started = time.monotonic()
        context = robot.context
        command = self._parse(payload)
        if isinstance(command, CommandReply):
            context.counters.command("rejected", time.monotonic() - started)
            return command.model_copy(update={"robot_id": robot.robot_id, "fleet": robot.fleet})
        command.issuer = None  # the credentials say who sent it (the authorizer sets it), never the payload
        if (command.fleet, command.robot_id) != (robot.fleet, robot.robot_id):
            result = reply(
                command,
                CommandStatus.REJECTED,
                f"command for {command.fleet}/{command.robot_id} sent to {robot.fleet}/{robot.robot_id}",
            )
        elif self.authorizer is not None and (why := self.authorizer(command, attachment)) is not None:
            who, pid = claimed_platform(attachment), claimed_id(attachment)
            # one rate limit per configured platform and one for every other claim: a key per claimed id
            # would let a sender flood the log by claiming a new id with each command
            limit = pid if pid in self.authorizer.platforms else "unknown"
            context.ratelog.warning(
                f"{context.name}:refused:{limit}",
                "refused command %.100s from %s to %s/%s: %s",
                command.id,
                who,
                robot.fleet,
                robot.robot_id,
                why,
                extra={**robot.log_extra, "category": "not_permitted"},
            )
            result = reply(command, CommandStatus.REJECTED, f"not permitted: {why}")
        else:
            result = await self._bounded(
                command, lambda: self._local(robot, command), context.ratelog, f"{context.name}:", robot.log_extra
            )
        robot.counters.command(result.status.value, time.monotonic() - started)
        return result

    async def from_platform(
        self, platform: PlatformConfig, payload: bytes | Command, refused: RateLimitedLog | None = None
    ) -> CommandReply:
        """A command from an egress of ``platform`` (the issuer): to the local robot, else over the bus.
        A refusal is logged on ``refused`` (the egress's log), rate-limited per platform."""
        command = self._parse(payload, echo_id=False)  # as before: a platform's unreadable command is "?"
        if isinstance(command, CommandReply):
            return command
        if not (keys.is_segment(command.fleet) and keys.is_segment(command.robot_id)):  # e.g. a wildcard
            return reply(
                command,
                CommandStatus.REJECTED,
                f"malformed command: {command.fleet[:60]!r}/{command.robot_id[:60]!r} is not one robot",
            )
        pid = command.issuer = platform.id
        why = self.authorizer.speaks_for(command, platform) if self.authorizer is not None else None
        if why is not None:
            (refused or self._ratelog).warning(
                f"refused:{pid}",
                "refused command %.100s from %s to %s/%s: %s",
                command.id,
                pid,
                command.fleet,
                command.robot_id,
                why,
                extra={"category": "not_permitted"},
            )
            return reply(command, CommandStatus.REJECTED, f"not permitted: {why}")
        robot = self.robot(command.fleet, command.robot_id)
        log = refused or self._ratelog
        if robot is None:
            return await self._bounded(command, lambda: self._remote(command, platform), log, "", {})
        started = time.monotonic()
        result = await self._bounded(command, lambda: self._local(robot, command), log, "", robot.log_extra)
        robot.counters.command(result.status.value, time.monotonic() - started)
        return result

    # ------------------------------------------------------------------ the bound

    async def _bounded(
        self,
        command: Command,
        run: Callable[[], Awaitable[CommandReply]],
        log: RateLimitedLog,
        log_key: str,
        extra: Mapping[str, object],
    ) -> CommandReply:
        """``run()``'s reply, counted in flight meanwhile; ``busy`` at once (counted, logged on ``log`` once per
        platform and interval) when that would pass a bound. An authorised command's issuer is a configured
        platform (or none), so the log keys are bounded."""
        slot = (command.issuer or "", command.fleet, command.robot_id)
        why = self.in_flight.take(slot)
        if why is None:
            try:
                return await run()
            finally:
                self.in_flight.release(slot)
        self.busy[slot[0]] += 1
        log.warning(
            f"{log_key}busy:{slot[0]}",
            "refused command %.100s to %s/%s: busy: %s",
            command.id,
            command.fleet,
            command.robot_id,
            why,
            extra={**extra, "category": "busy"},
        )
        return reply(command, CommandStatus.REJECTED, f"busy: {why}; retry later")

    # ------------------------------------------------------------------ routes

    def robot(self, fleet: str, robot_id: str) -> RobotHandle | None:
        """The handle of the robot when a connector of this gateway serves it."""
        for context in self.contexts.values():
            handle = context.robots.get((fleet, robot_id))
            if handle is not None:
                return handle
        return None

    async def _local(self, robot: RobotHandle, command: Command) -> CommandReply:
        self._notify(command, None)
        result = await robot.context.execute(robot, command)
        self._notify(command, result)
        return result

    async def _remote(self, command: Command, platform: PlatformConfig) -> CommandReply:
        self._notify(command, None)
        result = await self._get(command, platform)
        self._notify(command, result)
        return result

    async def _get(self, command: Command, platform: PlatformConfig) -> CommandReply:
        data = command.model_dump_json(exclude_none=True).encode()
        try:
            replies = await self.bus.get(
                keys.cmd(command.fleet, command.robot_id),
                data,
                timeout=self.command_timeout() + 1.0,
                encoding=encoding_for(Command),
                attachment=credentials(platform),
            )
        except QueryError as exc:
            return reply(command, CommandStatus.FAILED, str(exc))
        return reply_of(command, replies)
