"""A MassRobotics platform for the tests: a real WebSocket server (websockets) on 127.0.0.1 that records what
it receives, and the JSON Schemas every received message must satisfy."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import uuid
from collections.abc import AsyncIterator
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import jsonschema
import pytest
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.http11 import Request
from websockets.server import ServerProtocol

from fleetmesh.connectors.massrobotics.egress import HeaderMask
from fleetmesh.gateway.testing import free_port

HERE = Path(__file__).resolve().parent
OWN_SCHEMA = HERE / "amr_interop_schema.json"
"""Our schema of the two messages we send, written from the standard's definitions (see its $comment)."""
OFFICIAL_SCHEMA = HERE.parents[2].parent / "shared" / "standards" / "massrobotics" / "AMR_Interop_Standard.json"
"""The standard's own schema, when someone placed it there (it has no licence, so it is not in the repository)."""

FORMATS = jsonschema.FormatChecker()
SERVER_LOG = logging.getLogger("tests.massrobotics.platform")
SERVER_LOG.addFilter(HeaderMask([]))  # the platform's side of the handshake is logged too


@FORMATS.checks("date-time", raises=ValueError)
def _date_time(value: object) -> bool:
    return not isinstance(value, str) or (datetime.fromisoformat(value).tzinfo is not None and "T" in value)


@FORMATS.checks("uuid", raises=ValueError)
def _uuid(value: object) -> bool:
    return not isinstance(value, str) or bool(uuid.UUID(value))


@FORMATS.checks("uri", raises=ValueError)
def _uri(value: object) -> bool:
    return not isinstance(value, str) or bool(urlsplit(value).scheme)


def validators() -> dict[str, jsonschema.protocols.Validator]:
    """Name -> validator: ours always, the official schema as well when it is present."""
    out: dict[str, Any] = {
        "own": jsonschema.Draft202012Validator(json.loads(OWN_SCHEMA.read_text()), format_checker=FORMATS)
    }
    if OFFICIAL_SCHEMA.is_file():
        official = json.loads(OFFICIAL_SCHEMA.read_text())
        cls = jsonschema.validators.validator_for(official, default=jsonschema.Draft7Validator)
        out["official"] = cls(official, format_checker=FORMATS)
    return out


VALIDATORS = validators()


def check(message: dict[str, Any]) -> None:
    """Raise unless ``message`` is valid under every schema at hand."""
    for validator in VALIDATORS.values():
        validator.validate(message)


class Platform:
    """The platform's WebSocket server; ``messages`` holds every JSON message received, in order, with the
    number of the connection it came on."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"ws://127.0.0.1:{self.port}/"
        self.messages: list[tuple[int, dict[str, Any]]] = []
        self.connections = 0
        self.authorization: list[str | None] = []
        """The Authorization header of every connection."""
        self.server: Server | None = None

    async def _handler(self, ws: ServerConnection) -> None:
        self.connections += 1
        number = self.connections
        self.authorization.append(ws.request.headers.get("Authorization") if ws.request else None)
        async for raw in ws:
            assert isinstance(raw, str), "the standard's messages are text frames"
            self.messages.append((number, json.loads(raw)))

    async def start(self) -> None:
        """Listen (again, on the same port)."""
        self.server = await serve(self._handler, "127.0.0.1", self.port, logger=SERVER_LOG)

    async def kill(self) -> None:
        """Stop listening and drop every connection at once (no closing handshake)."""
        assert self.server is not None
        self.server.close(close_connections=False)
        for conn in list(self.server.connections):
            conn.transport.abort()
        await self.server.wait_closed()
        self.server = None

    def of(self, kind: str, robot_uuid: str | None = None, connection: int | None = None) -> list[dict[str, Any]]:
        """The messages of one kind (identityReport: has manufacturerName), optionally of one robot/connection."""
        return [
            m
            for n, m in self.messages
            if ("manufacturerName" in m) == (kind == "identityReport")
            and (robot_uuid is None or m["uuid"] == robot_uuid)
            and (connection is None or n == connection)
        ]


@pytest.fixture
async def platform() -> AsyncIterator[Platform]:
    p = Platform()
    await p.start()
    yield p
    if p.server is not None:
        await p.kill()


class DeafPlatform:
    """Accepts the WebSocket handshake (websockets' sans-I/O ServerProtocol does it), then reads nothing more:
    what the egress sends sits unread and no ping is ever answered. ``kill`` drops the connections."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.Server | None = None

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writers.append(writer)
        protocol = ServerProtocol(logger=SERVER_LOG)
        events: list[Any] = []
        while not events:
            protocol.receive_data(await reader.read(4096))
            events = protocol.events_received()  # drains: each event is returned once
        request = events[0]
        assert isinstance(request, Request)
        protocol.send_response(protocol.accept(request))
        for data in protocol.data_to_send():
            writer.write(data)
        await writer.drain()

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", self.port)

    async def kill(self) -> None:
        assert self.server is not None
        self.server.close()
        for writer in self.writers:
            writer.transport.abort()
        await self.server.wait_closed()
        self.server = None


class PingFloodPlatform(DeafPlatform):
    """Accepts the handshake, then sends pings as fast as the connection takes them and reads nothing (so no
    pong is ever read); ``sent`` counts the bytes written, ``stuck_for`` how long the current write has
    waited for the egress to read (0 while it reads)."""

    PING = b"\x89\x7d" + b"p" * 125  # an unmasked ping frame (server to client) with 125 bytes of payload

    def __init__(self, port: int) -> None:
        super().__init__(port)
        self.sent = 0
        self._waiting_since: float | None = None

    @property
    def stuck_for(self) -> float:
        return 0.0 if self._waiting_since is None else time.monotonic() - self._waiting_since

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await super()._handle(reader, writer)
        with contextlib.suppress(ConnectionError):
            while True:
                writer.write(self.PING * 64)
                self.sent += 64 * len(self.PING)
                self._waiting_since = time.monotonic()
                await writer.drain()
                self._waiting_since = None
