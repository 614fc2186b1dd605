"""Push mode: an HTTP endpoint in the gateway that robots POST their state to.

``POST <path>/<robot_id>`` with a JSON document, or ``POST <path>`` with the id
inside the document (``push.robot_id``; the document may then also be a list
of robots). Answers: 204 taken, 400 bad JSON or id, 401 bad credentials, 404
unknown robot or path, 405 not POST/PUT, 413 too large, 422 does not fit the
mapping (the reason in the body).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hmac
import json
import logging
import time
from collections.abc import Callable
from typing import Any

from fleetmesh.connectors.rest.config import Auth, BasicAuth, BearerAuth, HeaderAuth, PushConfig
from fleetmesh.connectors.rest.errors import PushError
from fleetmesh.connectors.rest.http11 import HttpRequest, serve_connection
from fleetmesh.gateway import keys
from fleetmesh.gateway.connector import ConnectorContext, RobotHandle, RobotRefused
from fleetmesh.gateway.mapping import MappingError, compile_mapping
from fleetmesh.gateway.normalize import StateNormalizer, TelemetryNormalizer

__all__ = ["PushReceiver", "PushServer", "expected_credentials"]

log = logging.getLogger(__name__)

IDLE_TIMEOUT = 60.0
"""Seconds a keep-alive connection may stay silent."""


def expected_credentials(auth: Auth) -> tuple[str, bytes]:
    """The header a pusher must send and its exact value."""
    if isinstance(auth, BasicAuth):
        token = base64.b64encode(f"{auth.username}:{auth.password.get_secret_value()}".encode()).decode()
        return "authorization", f"Basic {token}".encode()
    if isinstance(auth, BearerAuth):
        return "authorization", f"Bearer {auth.token.get_secret_value()}".encode()
    assert isinstance(auth, HeaderAuth)
    return auth.name.lower(), auth.value.get_secret_value().encode()


class PushReceiver:
    """Turns pushed requests into robot states: the part of push mode that knows the bus."""

    def __init__(self, config: PushConfig, context: ConnectorContext, known: set[str],
                 on_push: Callable[[RobotHandle], None] | None = None):
        self.config = config
        self.context = context
        self.known = known
        self.on_push = on_push
        self.prefix = config.path.rstrip("/")
        self.state = StateNormalizer(config.state) if config.state is not None else None
        self.telemetry = TelemetryNormalizer(config.telemetry) if config.telemetry else None
        self.robot_id = compile_mapping({"id": config.robot_id}) if config.robot_id is not None else None
        self.credentials = expected_credentials(config.auth) if config.auth is not None else None

    def handle(self, req: HttpRequest) -> tuple[int, Any]:
        """The status and JSON answer to one pushed request."""
        try:
            return self._handle(req)
        except PushError as exc:
            self.context.counters.reject(f"push_{exc.status}")
            self.context.ratelog.warning(f"push:{exc.status}", "push %s %s refused: %s", req.method, req.path[:100],
                                         exc.message)
            return exc.status, {"error": exc.message}

    def _handle(self, req: HttpRequest) -> tuple[int, Any]:
        if self.credentials is not None:
            header, value = self.credentials
            given = req.headers.get(header, "").encode("latin-1", "replace")
            if not hmac.compare_digest(given, value):
                raise PushError(401, "bad or missing credentials")
        if req.path != self.prefix and not req.path.startswith(self.prefix + "/"):
            raise PushError(404, f"nothing at {req.path[:100]}; push to {self.prefix}/<robot_id>")
        if req.method not in ("POST", "PUT"):
            raise PushError(405, f"{req.method} is not allowed; POST the robot's document")
        rest = req.path[len(self.prefix):].strip("/")
        path_id = rest or None
        if path_id is not None and "/" in path_id:
            raise PushError(404, f"nothing at {req.path[:100]}")
        try:
            doc = json.loads(req.body)
        except (ValueError, UnicodeDecodeError):
            if path_id is not None and path_id in self.known:
                handle = self.context.robot(path_id)
                handle.counters.receive()
                handle.reject("bad_json", "pushed body is not JSON")
            raise PushError(400, "the body is not JSON") from None
        docs = doc if isinstance(doc, list) and self.robot_id is not None and path_id is None else [doc]
        problems = []
        for item in docs:
            rid = self._robot_id(item, path_id)
            try:
                handle = self.context.robot(rid)
            except RobotRefused as exc:  # one past max_robots: counted and logged there
                problems.append(f"{rid}: {exc}")
                continue
            if self.on_push is not None:
                self.on_push(handle)
            if not handle.ingest(item, state=self.state, telemetry=self.telemetry):
                problems.append(f"{rid}: {handle.counters.last_error}")
        if problems:
            return 422, {"error": "; ".join(problems)[:1000]}
        return 204, None

    def _robot_id(self, doc: Any, path_id: str | None) -> str:
        rid: Any = path_id
        if self.robot_id is not None and path_id is None:
            try:
                rid = self.robot_id(doc).get("id")
            except MappingError as exc:
                raise PushError(400, f"no robot id in the body: {exc}") from None
        if rid is None:
            raise PushError(400, f"no robot id: push to {self.prefix}/<robot_id>")
        rid = str(rid)
        try:
            keys.check_segment(rid, "robot id")
        except ValueError as exc:
            raise PushError(400, str(exc)) from None
        if rid not in self.known and not self.config.accept_unknown:
            raise PushError(404, f"unknown robot {rid!r}")
        return rid


class PushServer:
    """A small asyncio HTTP/1.1 server around a request handler."""

    def __init__(self, host: str, port: int, handler: Callable[[HttpRequest], tuple[int, Any]], max_body: int):
        self.host = host
        self.port = port
        self.handler = handler
        self.max_body = max_body
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    @property
    def listening(self) -> bool:
        """Whether the server accepts connections."""
        return self._server is not None

    async def start(self) -> int:
        """Listen; returns the port (useful with port 0)."""
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self.port

    async def close(self) -> None:
        """Stop listening and drop the open connections."""
        if self._server is not None:
            self._server.close()
            for w in list(self._writers):
                w.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(2.0):
                    await self._server.wait_closed()
            self._server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        try:
            await serve_connection(reader, writer, self._handle, max_body=self.max_body, idle_timeout=IDLE_TIMEOUT)
        finally:
            self._writers.discard(writer)

    async def _handle(self, req: HttpRequest) -> tuple[int, Any]:
        started = time.monotonic()
        try:
            status, doc = self.handler(req)
        except Exception:
            log.exception("push handler failed on %s %s", req.method, req.path[:100])
            status, doc = 500, {"error": "internal error"}
        if time.monotonic() - started > 1.0:
            log.warning("push of %d bytes took %.1f s to handle", len(req.body), time.monotonic() - started)
        return status, doc
