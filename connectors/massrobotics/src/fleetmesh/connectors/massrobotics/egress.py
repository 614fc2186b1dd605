"""The ``massrobotics`` egress: a platform's robots as MassRobotics AMR Interop reports on its WebSocket.

Out only (the standard defines no messages to the robot): every robot the
platform may read is one AMR with a stable ``uuid`` (uuid5 of fleet and robot
id). Its ``identityReport`` goes first on every connection, before its first
``statusReport`` there, and again when its vendor or model changes; status
reports follow RobotState, at most one per ``status_interval`` per robot
unless its operationalState or errorCodes change (or a stop of its move is
reached); a robot that goes offline gets one ``offline`` status at its last
location. A robot sent on a move (``move_to``, ``follow_route``, through this
gateway, by any platform) has the stops ahead as ``destinations`` and its
short-term ``path`` in its status reports until the move ends.

Delivery is the gateway's egress pipeline (:mod:`fleetmesh.gateway.contracts.egress`):
reports are buffered on disk and sent in order; while the WebSocket is down
they accumulate and are sent when it is back (reconnecting under
``backoff``). A batch counts as delivered once the platform answered a ping
sent after it (WebSocket pongs come in order, after the frames before them);
a batch cut by a lost connection is sent again (at-least-once). What the
platform sends us is read and ignored (counted ``ignored``); while what we
write waits unread (past websockets' write limit), nothing more is read, so a
platform sending pings without reading our pongs cannot grow our memory.
"""

from __future__ import annotations

import asyncio
import logging
import ssl
from collections import Counter
from typing import Any

from pydantic import BaseModel
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from fleetmesh.connectors.massrobotics.config import MassRoboticsEgressConfig
from fleetmesh.connectors.massrobotics.report import ReportEncoder
from fleetmesh.gateway.sdk import (
    Backoff,
    Egress,
    EgressConfig,
    EgressContext,
    EgressUnavailable,
    PlatformConfig,
    scrubbed,
    shown_url,
)
from fleetmesh.schemas import Command, CommandReply, Presence, RobotState

__all__ = ["HeaderMask", "MassRoboticsEgress", "MassRoboticsEgressConfig"]

MAX_INCOMING = 65_536
"""Largest message accepted from the platform (it should send none); a larger one closes the connection."""


class HeaderMask(logging.Filter):
    """Masks the values of some headers in websockets' debug lines of the handshake (they may hold secrets)."""

    def __init__(self, names: list[str]):
        super().__init__()
        self.names = {n.lower() for n in names} | {"authorization", "proxy-authorization", "cookie"}

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if (
            record.msg in ("> %s: %s", "< %s: %s")
            and isinstance(args, tuple)
            and len(args) == 2
            and str(args[0]).lower() in self.names
        ):
            record.args = (args[0], "***")
        return True


class _Connection(ClientConnection):
    """websockets' connection, reading nothing while its writes are paused (the platform not reading).

    websockets answers every ping as it reads it, writing the pong whatever the write buffer holds: a
    platform sending pings as fast as it can and never reading grew that buffer by tens of MB a second."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self.recv_messages.resume = self._resume_reading  # the message queue's own flow control

    def _resume_reading(self) -> None:
        if not self.paused:
            self.transport.resume_reading()

    def pause_writing(self) -> None:
        super().pause_writing()
        self.transport.pause_reading()

    def resume_writing(self) -> None:
        super().resume_writing()
        if not self.recv_messages.paused:
            self.transport.resume_reading()


class MassRoboticsEgress(Egress):
    """Sends identity and status reports over one WebSocket, reconnecting while the platform is away."""

    type_name = "massrobotics"
    Config = MassRoboticsEgressConfig

    def __init__(self, platform: PlatformConfig, config: EgressConfig, context: EgressContext):
        super().__init__(platform, config, context)
        assert isinstance(config, MassRoboticsEgressConfig)
        self.cfg: MassRoboticsEgressConfig = config
        self.reports = ReportEncoder(config)
        self.ws: ClientConnection | None = None
        self.identities: dict[str, bytes] = {}
        """uuid -> the latest identityReport."""
        self.identified: dict[str, bytes] = {}
        """uuid -> the identityReport sent on the current connection."""
        self.sent: Counter[str] = Counter()
        self.connections = 0
        self.ws_log = logging.getLogger(f"fleetmesh.egress.{platform.id}.websockets")
        for old in [f for f in self.ws_log.filters if isinstance(f, HeaderMask)]:  # a reload: the new headers
            self.ws_log.removeFilter(old)
        self.ws_log.addFilter(HeaderMask(list(config.headers)))

    # ------------------------------------------------------------------ data out

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        if isinstance(model, RobotState):
            return self.reports.on_state(model)
        if isinstance(model, Presence):
            return self.reports.on_presence(model)
        return []

    def on_command(self, command: Command, reply: CommandReply | None) -> None:
        """A move sent to a robot (by any platform): its stops become the status reports' destinations and
        path (see :mod:`fleetmesh.connectors.massrobotics.report`)."""
        self.reports.on_command(command, reply)

    async def deliver(self, items: list[tuple[str, bytes]]) -> None:
        ws = self.ws
        if ws is None:
            raise EgressUnavailable(f"not connected to {shown_url(self.cfg.url)}")
        try:
            for topic, payload in items:
                kind, _, robot = topic.partition("/")
                if kind == "identityReport":
                    self.identities[robot] = payload
                    if self.identified.get(robot) != payload:
                        await self._send(ws, kind, robot, payload)
                    continue
                known = self.identities.get(robot)
                if robot not in self.identified and known is not None:  # a new connection: identity first
                    await self._send(ws, "identityReport", robot, known)
                await self._send(ws, kind, robot, payload)
            async with asyncio.timeout(self.cfg.ack_timeout):
                await (await ws.ping())
        except ConnectionClosed as exc:
            raise EgressUnavailable(
                f"connection to {shown_url(self.cfg.url)} lost: {scrubbed(str(exc), self.cfg.url)}"
            ) from exc
        except TimeoutError as exc:
            raise EgressUnavailable(
                f"{shown_url(self.cfg.url)} did not answer within {self.cfg.ack_timeout} s"
            ) from exc

    async def _send(self, ws: ClientConnection, kind: str, robot: str, payload: bytes) -> None:
        await ws.send(payload.decode())  # text frames: the standard's messages are JSON text
        if kind == "identityReport":
            self.identified[robot] = payload
        self.sent[kind] += 1

    # ------------------------------------------------------------------ the connection

    async def open(self) -> None:
        self.spawn(self._connection(), "websocket")

    def _ssl(self) -> ssl.SSLContext | None:
        if not self.cfg.url.startswith("wss://"):
            return None
        return ssl.create_default_context(cafile=self.cfg.ca_file)

    async def _connection(self) -> None:
        backoff = Backoff(self.config.backoff)
        url, shown = self.cfg.url, shown_url(self.cfg.url)
        headers = {k: v.get_secret_value() for k, v in self.cfg.headers.items()}
        while True:
            try:
                async with connect(
                    url,
                    additional_headers=headers,
                    ssl=self._ssl(),
                    max_size=MAX_INCOMING,
                    open_timeout=self.cfg.open_timeout,
                    compression=None,
                    logger=self.ws_log,
                    create_connection=_Connection,
                ) as ws:
                    self.ws, self.identified = ws, {}
                    self.connections += 1
                    backoff.reset()
                    self.up(True, f"connected to {shown}")
                    async for _ in ws:
                        self.reports.counts["ignored"] += 1
                reason = f"{shown} closed the connection"
            except ConnectionClosed as exc:
                reason = f"{shown}: {scrubbed(str(exc), url)}"
            except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
                reason = f"cannot connect to {shown}: {type(exc).__name__}: {scrubbed(str(exc), url)}"
            self.ws = None
            self.up(False, reason)
            self.context.ratelog.warning(
                "connect", "platform %s: %s (%d buffered)", self.platform.id, reason, len(self.buffer)
            )
            await backoff.wait()

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "connections": self.connections,
            "sent": dict(self.sent),
            "reports": dict(self.reports.counts),
        }

    async def close_transport(self) -> None:
        ws, self.ws = self.ws, None
        if ws is not None:
            await ws.close()
