"""Commands: a line from a template, then the lines that decide the reply.

One command is outstanding per robot. A new one either takes over (the old
one replies ``failed``, superseded) or is refused, as its ``busy`` says. Each
received line is checked against the outstanding command's patterns in the
order rejected, failed, succeeded, accepted; the robot's line is the reply's
message. A line matching the connector's ``command_errors`` rejects the
command only when it is the command's (the session tells: see
:mod:`.requests`). Without an outcome within ``timeout`` the reply is ``accepted`` if an
accepted pattern matched, else ``timeout``.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from fleetmesh.connectors.tcp.config import CommandSpec
from fleetmesh.gateway.sdk import MappingError, RegexTemplate, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus

__all__ = ["CommandTracker", "CompiledCommand", "Outstanding"]


class CompiledCommand:
    """A CommandSpec with its templates compiled."""

    def __init__(self, action: str, spec: CommandSpec, errors: list[str]):
        self.action = action
        self.spec = spec
        self.rejected = [RegexTemplate(p) for p in spec.rejected]
        self.errors = [RegexTemplate(p) for p in errors]
        self.failed = [RegexTemplate(p) for p in spec.failed]
        self.succeeded = [RegexTemplate(p) for p in spec.succeeded]
        self.accepted = [RegexTemplate(p) for p in spec.accepted]

    def render(self, ctx: Mapping[str, Any]) -> tuple[str, Outstanding]:
        """The line to send and the patterns to watch; raises MappingError when the command lacks a field."""
        line = str(self.spec.send.render(ctx))
        out = Outstanding(
            line=line,
            rejected=[t.compile(ctx) for t in self.rejected],
            errors=[t.compile(ctx) for t in self.errors],
            failed=[t.compile(ctx) for t in self.failed],
            succeeded=[t.compile(ctx) for t in self.succeeded],
            accepted=[t.compile(ctx) for t in self.accepted],
        )
        return line, out


@dataclass
class Outstanding:
    """A command waiting for its outcome line."""

    line: str
    rejected: list[re.Pattern[str]]
    errors: list[re.Pattern[str]]
    """The connector's ``command_errors``: they reject the command when the error line is its."""
    failed: list[re.Pattern[str]]
    succeeded: list[re.Pattern[str]]
    accepted: list[re.Pattern[str]]
    command: Command | None = None
    outcome: asyncio.Future[tuple[CommandStatus, str]] = field(
        default_factory=lambda: asyncio.get_running_loop().create_future()
    )
    accepted_line: str | None = None
    sent_at: float = 0.0
    answered: bool = False
    """One of its patterns matched a line: the robot answered it."""

    @property
    def waits(self) -> bool:
        """Whether it waits for a line (a succeeded or accepted pattern); else it succeeds once sent."""
        return bool(self.succeeded or self.accepted)

    def finish(self, status: CommandStatus, message: str) -> None:
        """Decide the outcome (the first decision wins)."""
        if not self.outcome.done():
            self.outcome.set_result((status, message))

    def is_error(self, line: str) -> bool:
        """Whether ``line`` matches one of the connector's ``command_errors``."""
        return any(rx.search(line) for rx in self.errors)

    def feed(self, line: str, errors: bool = True) -> None:
        """Check one received line (``errors``: the ``command_errors`` apply, the line is the command's)."""
        if self.outcome.done():
            return
        for status, patterns in (
            (CommandStatus.REJECTED, self.rejected),
            (CommandStatus.REJECTED, self.errors if errors else ()),
            (CommandStatus.FAILED, self.failed),
            (CommandStatus.SUCCEEDED, self.succeeded),
        ):
            for rx in patterns:
                if rx.search(line):
                    self.answered = True
                    self.finish(status, line)
                    return
        for rx in self.accepted:
            if rx.search(line):
                self.answered = True
                self.accepted_line = line
                if not self.succeeded:
                    self.finish(CommandStatus.ACCEPTED, line)
                return


Sender = Callable[[str], Awaitable[None]]


class CommandTracker:
    """The one outstanding command of a robot's session; ``terminator`` ends its lines (none: binary frames),
    written in ``encoding``."""

    def __init__(self, terminator: str = "", encoding: str = "utf-8") -> None:
        self.pending: Outstanding | None = None
        # what must not appear inside a line: it would end it, and the robot read the rest as a command of its own
        self._breaks = tuple(dict.fromkeys(("\n", "\r", *((terminator,) if terminator else ()))))
        self._encoding = encoding

    def feed(self, line: str, errors: bool = True) -> None:
        """Check one received line against the outstanding command, if any (see :meth:`Outstanding.feed`)."""
        if self.pending is not None:
            self.pending.feed(line, errors)

    def abort(self, reason: str) -> None:
        """The session ended: the outstanding command fails with ``reason``."""
        if self.pending is not None:
            self.pending.finish(CommandStatus.FAILED, reason)

    async def execute(
        self, command: Command, compiled: CompiledCommand, ctx: Mapping[str, Any], send: Sender
    ) -> CommandReply:
        """Send ``command`` and wait for the line that decides its reply."""
        try:
            line, watch = compiled.render(ctx)
        except MappingError as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build the {compiled.action!r} line: {exc}")
        if any(b in line for b in self._breaks):
            return reply(
                command, CommandStatus.REJECTED, "the command line would contain a line break or the terminator"
            )
        try:  # refused before it takes over from the outstanding command, not failed while being written
            line.encode(self._encoding)
        except UnicodeEncodeError as exc:
            return reply(
                command,
                CommandStatus.REJECTED,
                f"the command line is not {self._encoding} text ({exc.reason}: {line[exc.start : exc.end][:20]!r})",
            )
        current = self.pending
        if current is not None and not current.outcome.done():
            if compiled.spec.busy == "reject":
                busy_id = current.command.id if current.command else "?"
                return reply(command, CommandStatus.REJECTED, f"busy with command {busy_id}")
            current.finish(CommandStatus.FAILED, f"superseded by command {command.id} ({compiled.action})")
        watch.command = command
        watch.sent_at = time.monotonic()
        self.pending = watch
        try:
            await send(line)
            if not watch.waits:
                return reply(command, CommandStatus.SUCCEEDED, f"sent {line!r}")
            try:
                async with asyncio.timeout(compiled.spec.timeout):
                    status, message = await asyncio.shield(watch.outcome)
            except TimeoutError:
                if watch.accepted_line is not None:
                    return reply(
                        command,
                        CommandStatus.ACCEPTED,
                        f"{watch.accepted_line} (no outcome within {compiled.spec.timeout:g} s)",
                    )
                return reply(command, CommandStatus.TIMEOUT, f"no outcome within {compiled.spec.timeout:g} s")
            return reply(command, status, message)
        finally:
            if self.pending is watch:
                self.pending = None
