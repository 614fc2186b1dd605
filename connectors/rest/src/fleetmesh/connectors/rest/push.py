"""Push mode: an HTTP endpoint in the gateway that robots POST their state to.

``POST <path>/<robot_id>`` with a JSON document, or ``POST <path>`` with the id
inside the document (``push.robot_id``; the document may then also be a list
of robots). Answers: 204 taken, 400 bad JSON or id, 401 bad credentials, 404
unknown robot or path, 405 not POST/PUT, 413 too large, 422 does not fit the
mapping (the reason in the body). A list is taken in slices, the event loop free
between them: one large batch does not stop the other robots meanwhile.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
from collections.abc import Callable
from typing import Any, NamedTuple

from fleetmesh.connectors.rest.client import decode_json
from fleetmesh.connectors.rest.config import BasicAuth, BearerAuth, HeaderAuth, PushConfig, StaticAuth
from fleetmesh.connectors.rest.errors import BadResponse, PushError
from fleetmesh.gateway.sdk import (
    ConnectorContext,
    HttpServer,
    MappingError,
    Request,
    Response,
    RobotHandle,
    RobotRefused,
    StateNormalizer,
    TelemetryNormalizer,
    compile_mapping,
    keys,
)

__all__ = ["Expected", "PushReceiver", "expected_credentials", "push_server"]

_SLICE = 64
"""Documents of a batch ingested between two yields to the event loop."""


class Expected(NamedTuple):
    """The credentials a pusher must send: in ``Authorization`` under ``scheme`` (any case, RFC 7235), or, with
    no scheme, as the whole value of ``header``; ``value`` exactly."""

    header: str
    scheme: str | None
    value: bytes

    def met_by(self, req: Request) -> bool:
        """Whether ``req`` carries them (compared in constant time)."""
        given = req.credentials(self.scheme) if self.scheme else req.header(self.header)
        return given is not None and hmac.compare_digest(given, self.value)


def expected_credentials(auth: StaticAuth) -> Expected:
    """The credentials a pusher must send."""
    if isinstance(auth, BasicAuth):
        token = base64.b64encode(f"{auth.username}:{auth.password.get_secret_value()}".encode())
        return Expected("authorization", "Basic", token)
    if isinstance(auth, BearerAuth):
        return Expected("authorization", "Bearer", auth.token.get_secret_value().encode())
    assert isinstance(auth, HeaderAuth)
    return Expected(auth.name.lower(), None, auth.value.get_secret_value().encode())


class PushReceiver:
    """Turns pushed requests into robot states: the part of push mode that knows the bus."""

    def __init__(
        self,
        config: PushConfig,
        context: ConnectorContext,
        known: set[str],
        on_push: Callable[[RobotHandle], None] | None = None,
    ):
        self.config = config
        self.context = context
        self.known = known
        self.on_push = on_push
        self.prefix = config.path.rstrip("/")
        self.state = StateNormalizer(config.state) if config.state is not None else None
        self.telemetry = TelemetryNormalizer(config.telemetry) if config.telemetry else None
        self.robot_id = compile_mapping({"id": config.robot_id}) if config.robot_id is not None else None
        self.credentials = expected_credentials(config.auth) if config.auth is not None else None

    async def serve(self, req: Request) -> Response:
        """The answer to one pushed request (the :class:`HttpServer` handler)."""
        try:
            status, doc = await self._handle(req)
        except PushError as exc:
            if not exc.counted:
                self.context.counters.reject(f"push_{exc.status}")
            self.context.ratelog.warning(
                f"push:{exc.status}", "push %s %s refused: %s", req.method, req.path[:100], exc.message
            )
            return Response.error(exc.status, exc.message)
        except Exception as exc:  # counted here, answered 500; the endpoint and the other robots go on
            self.context.counters.reject("push_500")
            self.context.ratelog.error(
                "push:500", "push %s %s failed: %s: %s", req.method, req.path[:100], type(exc).__name__, exc
            )
            return Response.error(500, "internal error")
        return Response.json(status, doc)

    async def _handle(self, req: Request) -> tuple[int, Any]:
        if self.credentials is not None and not self.credentials.met_by(req):
            raise PushError(401, "bad or missing credentials")
        if req.path != self.prefix and not req.path.startswith(self.prefix + "/"):
            raise PushError(404, f"nothing at {req.path[:100]}; push to {self.prefix}/<robot_id>")
        if req.method not in ("POST", "PUT"):
            raise PushError(405, f"{req.method} is not allowed; POST the robot's document")
        rest = req.path[len(self.prefix) :].strip("/")
        path_id = rest or None
        if path_id is not None and "/" in path_id:
            raise PushError(404, f"nothing at {req.path[:100]}")
        try:
            if not req.body.strip():  # a poll's empty answer may mean "nothing new"; a push must carry JSON
                raise BadResponse("the body is empty, not JSON")
            doc = decode_json(req.body, "the body")
        except BadResponse as exc:
            known = path_id is not None and path_id in self.known
            if known:
                handle = self.context.robot(str(path_id))
                handle.reject(exc.category, str(exc))
            raise PushError(400, str(exc), counted=known) from None
        docs = doc if isinstance(doc, list) and self.robot_id is not None and path_id is None else [doc]
        problems = []
        for i, item in enumerate(docs):
            if i and not i % _SLICE:
                await asyncio.sleep(0)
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


def push_server(config: PushConfig, receiver: PushReceiver, name: str) -> HttpServer:
    """The HTTP server of a push endpoint (not started)."""
    ctx = receiver.context
    return HttpServer(
        receiver.serve,
        host=config.host,
        port=config.port,
        limits=config.limits,
        max_body=config.max_body,
        ssl=config.tls.context() if config.tls else None,
        name=f"{name} push",
        log=ctx.log,
        log_interval=ctx.ratelog.interval,
        browsers=False,  # robots push; a web page must not (docs/security.md, promise 23)
    )
