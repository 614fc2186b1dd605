"""One live connection to one robot, in either role: login, then data, polls, keepalive and commands.

:meth:`Session.serve` runs until the connection ends and raises why
(:class:`ConnectionClosed`, :class:`RobotUnresponsive`, :class:`FramingError`);
the connector decides what follows (reconnect with backoff, or wait for the
robot to dial in again). Polls run on the gateway's :class:`Poller`, one per
session with a :class:`SessionReach`: ``offline_after`` unanswered polls in a
row end the session. Incoming frames are handled in one place,
:meth:`Session._on_lines` / :meth:`Session._on_frame`: patterns feed the state,
an open poll reply collects them into one update, and the outstanding command
sees every line (an error line only when it is the command's: :mod:`.requests`).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from fleetmesh.connectors.tcp.commands import CommandTracker, CompiledCommand
from fleetmesh.connectors.tcp.config import BinaryFraming, KeepaliveConfig, PollConfig, TcpConfig
from fleetmesh.connectors.tcp.errors import ConnectionClosed, NoReply, RobotUnresponsive
from fleetmesh.connectors.tcp.framing import FrameReader, LineReader
from fleetmesh.connectors.tcp.patterns import CompiledPatterns, FrameFeed, LineMapper
from fleetmesh.connectors.tcp.requests import Requests
from fleetmesh.connectors.tcp.script import run_login
from fleetmesh.gateway.sdk import Poller, RobotHandle, SessionReach, command_context
from fleetmesh.schemas import Command, CommandReply

__all__ = ["Profile", "Session", "enable_tcp_keepalive"]


class Profile:
    """A TcpConfig compiled once: patterns, frame mapping and commands."""

    def __init__(self, config: TcpConfig):
        self.config = config
        self.binary = isinstance(config.framing, BinaryFraming)
        self.patterns = CompiledPatterns(config.patterns)
        self.frames = FrameFeed(config.frames) if config.frames is not None else None
        self.commands = {
            name: CompiledCommand(name, spec, config.command_errors) for name, spec in config.commands.items()
        }
        if self.binary:
            self.terminator = b""
            self.encoding = "latin-1"
        else:
            assert not isinstance(config.framing, BinaryFraming)
            self.encoding = config.framing.encoding
            self.terminator = config.framing.terminator.encode(self.encoding)


def enable_tcp_keepalive(writer: asyncio.StreamWriter, keepalive: KeepaliveConfig) -> None:
    """Turn on TCP keepalive probes: first after ``period`` idle seconds, then every third of it, 3 tries."""
    sock = writer.get_extra_info("socket")
    if sock is None or not keepalive.tcp:
        return
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    idle = max(1, int(keepalive.period))
    for name, value in (("TCP_KEEPIDLE", idle), ("TCP_KEEPINTVL", max(1, idle // 3)), ("TCP_KEEPCNT", 3)):
        opt = getattr(socket, name, None)
        if opt is not None:
            with contextlib.suppress(OSError):  # not every platform takes every option
                sock.setsockopt(socket.IPPROTO_TCP, opt, value)


@dataclass
class _Reply:
    """A poll reply being collected."""

    poll: PollConfig
    started: float
    last: float = 0.0
    frames: int = 0
    fields: dict[str, Any] = field(default_factory=dict)
    done: bool = False
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def note(self, now: float) -> None:
        """One more line or frame of the reply."""
        self.frames += 1
        self.last = now
        if self.poll.count is not None and self.frames >= self.poll.count:
            self.done = True
        self.changed.set()


class Session:
    """One connection to one robot."""

    def __init__(
        self,
        profile: Profile,
        robot: RobotHandle,
        reader: LineReader | FrameReader,
        writer: asyncio.StreamWriter,
        peer: str,
        *,
        host: str = "",
    ):
        self.profile = profile
        self.config = profile.config
        self.robot = robot
        self.reader = reader
        self.writer = writer
        self.peer = peer
        """``host:port`` of the other end."""
        self.host = host
        """Server mode: the address the robot dialed in from."""
        self.tracker = CommandTracker(profile.terminator.decode(profile.encoding), profile.encoding)
        own = [p.send for p in self.config.poll] + [self.config.session.keepalive.send or ""]
        self.requests = Requests(own, self.config.session.timeout)
        self.frames = 0
        """Lines (or binary frames) received after the login."""
        self.established = False
        """True once something arrived after the login: the backoff resets, and with polls configured the
        robot is online only from then on (a robot that logs in but never answers is not reachable)."""
        self.online_reason = f"connected to {peer}"
        self.last_rx = time.monotonic()
        self._reply: _Reply | None = None
        self._poll_lock = asyncio.Lock()
        self.poller = Poller()
        """The session's polls: an error the robot's send raises, or ``offline_after`` unanswered polls in a
        row, end :meth:`Poller.run` and with it the session."""
        reach = SessionReach(
            robot, self.config.offline_after, ends=(ConnectionClosed, RobotUnresponsive), lost=RobotUnresponsive
        )
        for poll in self.config.poll:
            self.poller.poll(
                reach, self._poller_fetch(poll), poll.period, name=f"tcp {robot.robot_id} poll {poll.send}"
            )
        self._ctx = robot.vars
        self._mapper = LineMapper(
            profile.patterns,
            self._ctx,
            robot_id=robot.robot_id,
            fleet=robot.fleet,
            on_error=self._mapping_error,
            on_telemetry=robot.publish_telemetry,
        )
        reader.on_reject = robot.reject

    # ------------------------------------------------------------------ writing

    async def send(self, text: str) -> None:
        """Write one line (binary framing: the text's bytes as they are); raises ConnectionClosed or
        RobotUnresponsive when it cannot be written within the session timeout."""
        if self.writer.is_closing():
            raise ConnectionClosed("the connection is closed")
        self.writer.write(text.encode(self.profile.encoding) + self.profile.terminator)
        try:
            async with asyncio.timeout(self.config.session.timeout):
                await self.writer.drain()
        except TimeoutError:
            raise RobotUnresponsive(f"the robot read nothing for {self.config.session.timeout:g} s") from None
        except OSError as exc:
            raise ConnectionClosed(f"writing failed: {exc}") from None

    # ------------------------------------------------------------------ lifecycle

    async def login(self) -> None:
        """Run the login script; raises HandshakeError / LoginRefused."""
        reader = self.reader if isinstance(self.reader, LineReader) else None
        await run_login(reader, self.send, self.config.session)

    async def serve(self) -> None:
        """Read, poll and keep alive until the connection ends; raises why it ended."""
        tasks = [asyncio.create_task(self._pump(), name=f"tcp {self.robot.robot_id} read")]
        if self.poller.targets:
            tasks.append(asyncio.create_task(self.poller.run(), name=f"tcp {self.robot.robot_id} polls"))
        ka = self.config.session.keepalive
        if ka.send is not None:
            tasks.append(asyncio.create_task(self._keepalive(ka.send, ka.period)))
        if ka.idle_timeout is not None:
            tasks.append(asyncio.create_task(self._watchdog(ka.idle_timeout)))
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                exc = task.exception()
                if exc is not None:
                    raise exc
            raise ConnectionClosed("the session ended")
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.tracker.abort("the connection to the robot was lost")

    def logged_in(self) -> None:
        """The login went through: without polls to wait for, the robot is online now."""
        if not self.config.poll:
            self.robot.set_online(self.online_reason)

    def _establish(self) -> None:
        self.established = True
        self.robot.set_online(self.online_reason)

    def close(self) -> None:
        """Close the connection (the outstanding command, if any, fails)."""
        self.tracker.abort("the connection to the robot was closed")
        if not self.writer.is_closing():
            self.writer.close()

    async def command(self, command: Command, compiled: CompiledCommand) -> CommandReply:
        """Carry out one command on this connection."""
        ctx = command_context(command, self._ctx)
        return await self.tracker.execute(command, compiled, ctx, self.send)

    # ------------------------------------------------------------------ reading

    async def _pump(self) -> None:
        reader = self.reader
        if isinstance(reader, FrameReader):
            while True:
                self._on_frame(await reader.read())
        read_lines = reader.read_lines
        while True:
            lines = await read_lines()  # every line of one read, handled as one batch
            self.last_rx = time.monotonic()
            self._on_lines(lines)
            await asyncio.sleep(0)  # a flooding robot must not starve the others

    def _on_lines(self, lines: list[str]) -> None:
        """The lines of one read. Nothing else runs meanwhile (no await), so the open poll reply and
        the outstanding command are the same for all of them."""
        self.frames += len(lines)
        if not self.established:
            self._establish()
        pending = self._reply
        if self.profile.patterns:
            if pending is not None:  # a poll reply's lines collect into one update, published when it ends
                self._mapper.lines(lines, pending.fields)
            elif self.config.coalesce:  # the lines of one read are one update
                fields: dict[str, Any] = {}
                self._mapper.lines(lines, fields)
                if fields:
                    self.robot.update(fields)
            else:
                for line in lines:
                    if fields := self._mapper.line(line):
                        self.robot.update(fields)
        if pending is not None:
            until = pending.poll._until
            for line in lines:
                if until is not None and until.search(line):
                    pending.done = True
                pending.note(self.last_rx)
        command = self.tracker.pending
        if command is None:
            self.requests.received(len(lines))
            return
        for line in lines:
            if command.is_error(line):
                mine = self.requests.commands_error(line, command.line, command.sent_at, command.answered)
                self.tracker.feed(line, errors=mine)
            else:
                self.requests.received()
                self.tracker.feed(line)

    def _mapping_error(self, detail: str) -> None:
        self.robot.reject("mapping", detail, counted=True)

    def _on_frame(self, doc: dict[str, Any]) -> None:
        self.frames += 1
        self.last_rx = now = time.monotonic()
        if not self.established:
            self._establish()
        feed = self.profile.frames
        assert feed is not None
        self.robot.ingest(doc, state=feed.state, telemetry=feed.telemetry)
        if self._reply is not None:
            self._reply.note(now)

    # ------------------------------------------------------------------ periodic

    def _poller_fetch(self, poll: PollConfig) -> Callable[[], Awaitable[None]]:
        async def fetch() -> None:
            async with self._poll_lock:  # one reply collected at a time
                await self.poll_once(poll)

        return fetch

    async def poll_once(self, poll: PollConfig) -> None:
        """Send ``poll`` and collect its reply into one update; raises :class:`NoReply` when no line came."""
        pending = _Reply(poll, time.monotonic())
        self._reply = pending
        asked = self.requests.asked(poll.send, poll=True)
        try:
            await self.send(poll.send)
            deadline = pending.started + poll.timeout
            while not pending.done:
                wake = deadline
                if pending.frames and poll.quiet is not None:
                    wake = min(wake, pending.last + poll.quiet)
                remaining = wake - time.monotonic()
                if remaining <= 0:
                    break
                pending.changed.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(remaining):
                        await pending.changed.wait()
        finally:
            self._reply = None
            self.requests.answered(asked)
        if pending.fields:
            self.robot.update(pending.fields)
        if not pending.frames:
            raise NoReply(f"no reply to {poll.send!r} within {poll.timeout:g} s")

    async def _keepalive(self, line: str, period: float) -> None:
        while True:
            await asyncio.sleep(period)
            self.requests.asked(line)
            await self.send(line)

    async def _watchdog(self, idle: float) -> None:
        while True:
            quiet = time.monotonic() - self.last_rx
            if quiet >= idle:
                raise RobotUnresponsive(f"nothing received for {quiet:.1f} s (idle_timeout {idle:g} s)")
            await asyncio.sleep(min(idle - quiet, max(idle / 4, 0.05)))
