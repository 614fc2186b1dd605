"""The ``tcp`` connector: robots that speak a line or binary protocol over TCP, in either role.

Client mode dials every listed robot and keeps each connection up: connect,
run the login script, then read, poll and keep alive; a lost connection or a
failed login counts a failure (offline after ``offline_after``) and is retried
with the shared :class:`~fleetmesh.gateway.backoff.Backoff`, reset once a
session is established (something arrived after the login; with polls, the
robot is online only from then on). Server mode listens, identifies each robot that dials
in (its peer address, or a handshake line), runs the same session, and
publishes the robot offline when its connection ends. A robot that dials in
again from the address of its live connection replaces it (the old socket may
be half-open); a claim of a connected robot from another address is refused
(``takeover``), and a handshake line claiming a robot from outside the
addresses its config gives (``robots[].host``, ``identify.peers``) is refused
before the login (``identify``), so the login's secret is never sent to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re

from fleetmesh.connectors.tcp.config import RobotEntry, TcpConfig, peer_address
from fleetmesh.connectors.tcp.errors import IdentifyError, TcpError
from fleetmesh.connectors.tcp.framing import LineReader, make_reader
from fleetmesh.connectors.tcp.script import expect
from fleetmesh.connectors.tcp.session import Profile, Session, enable_tcp_keepalive
from fleetmesh.gateway.sdk import (
    Backoff,
    Connector,
    ConnectorContext,
    RobotHandle,
    RobotRefused,
    reply,
)
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import action_name

__all__ = ["TcpConnector"]

_ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


class TcpConnector(Connector[TcpConfig]):
    """Robots over TCP (ARCL-style line protocols, packed binary frames), as a client or a server."""

    type_name = "tcp"
    protocol = "tcp"
    Config = TcpConfig

    def __init__(self, config: TcpConfig):
        super().__init__(config)
        self.profile = Profile(config)
        self.sessions: dict[str, Session] = {}
        """The live, logged-in session of each robot, by robot id."""
        self.port: int | None = None
        """Server mode: the port actually bound (useful with ``listen.port: 0``)."""
        self._latest: dict[str, Session] = {}
        self._server: asyncio.Server | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._unidentified: dict[asyncio.Task[None], str] = {}
        """Handlers waiting for a handshake line, oldest first, with their peer."""

    # ------------------------------------------------------------------ run

    async def run(self, context: ConnectorContext) -> None:
        """Dial every robot (client mode) or listen for them (server mode) until cancelled."""
        if self.config.mode == "client":
            async with asyncio.TaskGroup() as tg:
                for entry in self.config.robots:
                    tg.create_task(self._dial_loop(context, entry), name=f"tcp dial {entry.id}")
        else:
            await self._listen(context)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        """Send the configured line for the action and reply from the robot's answer."""
        name = action_name(command.action)
        compiled = self.profile.commands.get(name)
        if compiled is None:
            known = ", ".join(sorted(self.profile.commands)) or "none"
            return reply(
                command,
                CommandStatus.REJECTED,
                f"connector {self.name} does not support {name!r} (configured: {known})",
            )
        session = self.sessions.get(robot.robot_id)
        if session is None:
            return reply(command, CommandStatus.UNREACHABLE, f"{robot.robot_id} is not connected")
        return await session.command(command, compiled)

    async def close(self) -> None:
        """Stop listening and close every connection."""
        if self._server is not None:
            self._server.close()
        for session in list(self.sessions.values()):
            session.close()

    # ------------------------------------------------------------------ sessions

    async def _run_session(self, session: Session, reason: str, *, dialed_in: bool) -> bool:
        """Login and serve ``session`` until it ends; whether it got established."""
        robot = session.robot
        session.online_reason = reason
        try:
            await session.login()
            self.sessions[robot.robot_id] = session
            session.logged_in()
            await session.serve()
        except TcpError as exc:
            self._ended(session, f"{session.peer}: {exc}", exc.category, dialed_in)
        except OSError as exc:
            self._ended(session, f"{session.peer}: {exc.strerror or exc}", "closed", dialed_in)
        finally:
            if self.sessions.get(robot.robot_id) is session:
                del self.sessions[robot.robot_id]
            session.close()
        return session.established

    def _ended(self, session: Session, why: str, category: str, dialed_in: bool) -> None:
        robot = session.robot
        robot.failure(why, category)
        # a robot that dials in is gone until it dials again; a newer connection of it supersedes this one
        if dialed_in and self._latest.get(robot.robot_id) is session:
            robot.set_offline(why)

    # ------------------------------------------------------------------ client mode

    async def _dial_loop(self, context: ConnectorContext, entry: RobotEntry) -> None:
        robot = context.robot(entry.id)
        backoff = Backoff(self.config.backoff)
        first = True
        while True:
            if not first:
                robot.counters.reconnect()
            first = False
            if await self._dial_once(robot, entry):
                backoff.reset()
            delay = await backoff.wait()
            context.log.debug("%s: reconnected after %.2f s", entry.id, delay)

    async def _dial_once(self, robot: RobotHandle, entry: RobotEntry) -> bool:
        cfg = self.config
        where = f"{entry.host}:{entry.port}"
        try:
            async with asyncio.timeout(cfg.session.connect_timeout):
                stream, writer = await asyncio.open_connection(entry.host, entry.port)
        except TimeoutError:
            robot.failure(f"cannot connect to {where}: no answer within {cfg.session.connect_timeout:g} s", "connect")
            return False
        except OSError as exc:
            robot.failure(f"cannot connect to {where}: {exc.strerror or exc}", "connect")
            return False
        enable_tcp_keepalive(writer, cfg.session.keepalive)
        session = Session(self.profile, robot, make_reader(stream, cfg.framing, robot.reject), writer, where)
        return await self._run_session(session, f"connected to {where}", dialed_in=False)

    # ------------------------------------------------------------------ server mode

    async def _listen(self, context: ConnectorContext) -> None:
        listen = self.config.listen
        assert listen is not None
        for entry in self.config.robots:
            context.robot(entry.id).set_offline("waiting for the robot to dial in")
        for warning in self.config.config_warnings():
            context.log.warning("%s: %s", self.name, warning)

        async def accept(stream: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            # a handler cancelled (by _make_room, or at shutdown) ends here: asyncio's stream callback (3.11)
            # would log a traceback for every cancelled one, a flood when connections crowd in
            with contextlib.suppress(asyncio.CancelledError):
                await self._accept(context, stream, writer)

        server = await asyncio.start_server(accept, listen.host, listen.port)
        self._server = server
        self.port = int(server.sockets[0].getsockname()[1])
        context.log.info("%s listening on %s:%d", self.name, listen.host, self.port)
        try:
            await server.serve_forever()
        finally:
            server.close()
            for task in list(self._handlers):
                task.cancel()
            await asyncio.gather(*self._handlers, return_exceptions=True)
            self._server = None

    async def _accept(
        self, context: ConnectorContext, stream: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        peer = writer.get_extra_info("peername") or ("?", 0)
        host = _host(str(peer[0]))
        where = f"{peer[0]}:{peer[1]}"

        def unidentified(category: str, detail: str) -> None:
            context.reject(category, f"{where} (not identified yet): {detail}")

        try:
            enable_tcp_keepalive(writer, self.config.session.keepalive)
            reader = make_reader(stream, self.config.framing, unidentified)
            self._make_room(context)
            self._unidentified[task] = where
            try:
                robot_id = await self._identify(reader, host, int(peer[1]))
            except IdentifyError as exc:
                context.reject("identify", f"{where}: dropped: {exc}")
                return
            finally:
                self._unidentified.pop(task, None)
            old = self._latest.get(robot_id)
            if old is not None and old.host != host and not old.writer.is_closing():
                context.reject(
                    "takeover",
                    f"{where}: dropped: claims {robot_id}, connected from {old.peer}; "
                    "only a connection from that address replaces it while it is live",
                )
                return
            try:
                robot = context.robot(robot_id)
            except RobotRefused:  # one past max_robots: counted and logged there
                return
            session = Session(self.profile, robot, reader, writer, where, host=host)
            self._latest[robot_id] = session
            if old is not None:  # counted, and logged once per interval: a robot may dial in a thousand times a second
                robot.counters.reconnect()
                context.ratelog.log(
                    logging.INFO,
                    f"redial:{robot_id}",
                    "%s dialed in again from %s; closing its old connection",
                    robot_id,
                    where,
                )
                old.close()
            await self._run_session(session, f"dialed in from {where}", dialed_in=True)
            if self._latest.get(robot_id) is session:
                del self._latest[robot_id]
        finally:
            self._handlers.discard(task)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def _make_room(self, context: ConnectorContext) -> None:
        """At ``identify.max_pending`` connections waiting for their handshake: close the one waiting longest."""
        limit = self.config.identify.max_pending
        if len(self._unidentified) < limit:
            return
        oldest, where = next(iter(self._unidentified.items()))
        del self._unidentified[oldest]
        oldest.cancel()
        context.reject("identify", f"{where}: dropped: {limit} connections were waiting to say who they are")

    async def _identify(self, reader: object, host: str, port: int) -> str:
        ident = self.config.identify
        robot_id = ident.peers.get(f"{host}:{port}") or ident.peers.get(host)
        by_line = robot_id is None
        if robot_id is None:
            if ident._line is None or not isinstance(reader, LineReader):
                raise IdentifyError(f"unknown peer {host}:{port} (not in identify.peers)")
            m = await expect(reader, ident._line, ident.timeout, error=IdentifyError)
            robot_id = m.group("robot_id")
        if not robot_id or not _ID_RE.match(robot_id):
            raise IdentifyError(f"bad robot id {robot_id!r}")
        if self.config.robots and robot_id not in {r.id for r in self.config.robots}:
            raise IdentifyError(f"robot {robot_id!r} is not in the connector's robots list")
        if by_line and not self.config.may_claim(robot_id, host):
            raise IdentifyError(
                f"claims robot {robot_id!r}, which dials in from elsewhere (its robots[].host or identify.peers)"
            )
        return robot_id


def _host(text: str) -> str:
    """A peer's host as compared with the config: an IPv4 address mapped into IPv6 (a dual-stack listener's
    view of an IPv4 peer) as the IPv4 address."""
    addr = peer_address(text)
    return str(addr) if addr is not None else text
