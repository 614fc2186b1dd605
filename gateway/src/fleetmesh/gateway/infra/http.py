"""The gateway's HTTP/1.1 server: h11 (a maintained sans-I/O parser) under asyncio streams.

One server for every HTTP endpoint the gateway offers (the REST push
endpoint, the webhook command endpoint, the demo's web view)::

    async def handle(req: Request) -> Response:
        return Response.json(200, {"path": req.path})

    server = HttpServer(handle, host="127.0.0.1", port=0, limits=HttpLimits(), ssl=None, name="push")
    port = await server.start()
    ...
    await server.close()

What it guarantees, whatever the clients send:

* a malformed request (two Content-Length values, whitespace before a colon, a
  transfer coding other than ``chunked``, a bad request line, ...) is answered
  ``400`` with a JSON ``{"error": ...}`` and the connection is closed;
  a head over ``max_header_bytes`` gets ``431``, a body over ``max_body`` ``413``;
* at most ``max_connections`` connections are open; a new one past the cap
  closes the connection that has waited longest for a request head (an idle
  keep-alive or a slow client), else, when the client address holding the most
  connections holds at least two more than the newcomer's, that address's
  connection that has been sending its body longest; else the new one is closed;
* one client address holds at most ``max_connections_per_client`` of them
  (a quarter of ``max_connections`` unless set): a new one past it closes that
  address's own connection longest idle, or is itself closed;
* a request head must be complete ``header_timeout`` seconds after its first
  byte (or after the connection opened), a body ``body_timeout`` seconds after
  its head; a kept-alive connection may be silent ``idle_timeout`` seconds;
* once ``rate_grace`` seconds have passed, a head or a body must have come at
  ``min_rate`` bytes per second on average (408 below it): a client trickling
  bytes holds its connection for seconds, not for the whole timeout;
* accept errors (``EMFILE`` when the process is out of file descriptors) are
  logged at most once per ``log_interval`` and accepting pauses briefly;
* a handler that raises answers ``500`` (logged, rate-limited); the server
  goes on;
* with ``browsers=False``, a request carrying an ``Origin`` header is answered
  ``403`` before the handler sees it (counted ``browser``, logged
  rate-limited): every browser sends one on a POST, same-site or not, and no
  robot or platform client does, so a web page an operator opens cannot forge
  a push or a command through the browser (cross-site requests, DNS
  rebinding).

TLS: pass an :class:`ssl.SSLContext` (its ``verify_mode`` decides whether
clients must present a certificate); :attr:`Request.peercert` is the client's
verified certificate, if any. The handshake shares ``header_timeout``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import logging
import socket
import ssl as ssl_module
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any
from urllib.parse import unquote, urlsplit

import h11
import orjson
from pydantic import BaseModel, ConfigDict, Field

from fleetmesh.gateway.ratelimit import RateLimitedLog

__all__ = ["HttpError", "HttpLimits", "HttpServer", "Request", "Response"]

_READ = 65536
_ACCEPT_PAUSE = 0.5
"""Seconds accepting pauses after an accept error (out of file descriptors, memory, buffers)."""
_RESOURCE_ERRNOS = {errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM}


class HttpLimits(BaseModel):
    """Bounds of one HTTP endpoint: connections, sizes and times."""

    model_config = ConfigDict(extra="forbid")

    max_connections: int = Field(
        256,
        ge=1,
        le=65536,
        description="Connections open at once (keep it well under the process's file-descriptor limit).",
    )
    max_header_bytes: int = Field(16384, ge=1024, le=1 << 20, description="Largest request head (431 past it).")
    header_timeout: float = Field(10.0, gt=0, description="Seconds to send a whole request head.")
    body_timeout: float = Field(30.0, gt=0, description="Seconds to send a request body after its head.")
    idle_timeout: float = Field(60.0, gt=0, description="Seconds a kept-alive connection may stay silent.")
    max_connections_per_client: int | None = Field(
        None,
        ge=1,
        le=65536,
        description="Connections one client address may hold at once (null: a quarter of max_connections, at "
        "least 1); past it a new one closes that address's longest idle connection, or is closed.",
    )
    min_rate: float = Field(
        100.0,
        ge=0,
        description="Bytes per second a request head or body must average once rate_grace has passed (408 and "
        "closed below it: a trickling client cannot hold a connection for the whole timeout); 0 turns it off.",
    )
    rate_grace: float = Field(5.0, gt=0, description="Seconds a request head or body may take before min_rate applies.")

    @property
    def per_client(self) -> int:
        """The connections one client address may hold: ``max_connections_per_client`` or its default."""
        if self.max_connections_per_client is not None:
            return self.max_connections_per_client
        return max(1, self.max_connections // 4)


class HttpError(Exception):
    """Raised by a handler to answer ``status`` with ``{"error": message}``."""

    def __init__(self, status: int, message: str):
        self.status = status
        self.message = message
        super().__init__(f"{status}: {message}")


@dataclass(frozen=True, slots=True)
class Request:
    """One complete request: names lowercased, values as sent (bytes)."""

    method: str
    target: str
    headers: tuple[tuple[bytes, bytes], ...]
    body: bytes
    peer: Any = None
    peercert: dict[str, Any] | None = None

    @property
    def path(self) -> str:
        """The target's path, percent-decoded, without the query."""
        return unquote(urlsplit(self.target).path or "/")

    @property
    def query(self) -> str:
        """The target's query string (raw)."""
        return urlsplit(self.target).query

    def header(self, name: str) -> bytes | None:
        """The value of header ``name`` (repeated headers joined by ``, ``); None when absent."""
        key = name.lower().encode("ascii")
        values = [v for k, v in self.headers if k == key]
        return b", ".join(values) if values else None

    def credentials(self, scheme: str) -> bytes | None:
        """The credentials of the ``Authorization`` header when it is of ``scheme`` (``Bearer``, ``Basic``), as sent;
        None when there is none or it is of another scheme. The scheme is compared case-insensitively (RFC 7235
        section 2.1: ``bearer`` is ``Bearer``), and one or more spaces may follow it; the credentials themselves
        are compared by the caller, exactly."""
        value = self.header("authorization")
        if value is None:
            return None
        name, sep, rest = value.partition(b" ")
        if not sep or name.lower() != scheme.lower().encode("ascii"):
            return None
        return rest.lstrip(b" ")


@dataclass(frozen=True, slots=True)
class Response:
    """What a handler answers."""

    status: int
    body: bytes = b""
    content_type: str | None = None
    headers: tuple[tuple[str, str], ...] = field(default=())

    @classmethod
    def json(cls, status: int, doc: Any = None, headers: tuple[tuple[str, str], ...] = ()) -> Response:
        """A JSON answer (no body for 204 and 304)."""
        if status in (204, 304):
            return cls(status, headers=headers)
        return cls(status, orjson.dumps(doc if doc is not None else {}), "application/json", headers)

    @classmethod
    def error(cls, status: int, message: str) -> Response:
        """``{"error": message}``."""
        return cls.json(status, {"error": message})


Handler = Callable[[Request], Awaitable[Response]]


class _Timeout(Exception):
    def __init__(self, status: int | None, message: str, *, slow: bool = False):
        self.status = status
        self.message = message
        self.slow = slow


class _Conn:
    """One connection, for the caps: its client address, whether it waits for a request head or is reading a
    body, since when."""

    __slots__ = ("host", "reading", "since", "started", "task", "waiting")

    def __init__(self, host: str) -> None:
        self.host = host
        self.started = False
        self.waiting = True
        self.reading = False
        self.since = time.monotonic()
        self.task: asyncio.Task[None] | None = None


class HttpServer:
    """An HTTP/1.1 server around one request handler; see the module docstring."""

    def __init__(
        self,
        handler: Handler,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        limits: HttpLimits | None = None,
        max_body: int = 1 << 20,
        ssl: ssl_module.SSLContext | None = None,
        name: str = "http",
        log: logging.Logger | None = None,
        log_interval: float = 10.0,
        browsers: bool = True,
    ):
        self.handler = handler
        self.browsers = browsers
        self.host = host
        self.port = port
        self.limits = limits or HttpLimits()
        self.max_body = max_body
        self.ssl = ssl
        self.name = name
        self.log = log or logging.getLogger(f"fleetmesh.http.{name}")
        self.ratelog = RateLimitedLog(self.log, log_interval)
        self.counts: dict[str, int] = dict.fromkeys(
            (
                "accepted",
                "requests",
                "malformed",
                "timeouts",
                "slow",
                "evicted",
                "refused",
                "refused_client",
                "accept_errors",
                "errors",
                "browser",
            ),
            0,
        )
        self._sock: socket.socket | None = None
        self._acceptor: asyncio.Task[None] | None = None
        self._conns: set[_Conn] = set()
        self._by_host: dict[str, set[_Conn]] = {}

    @property
    def listening(self) -> bool:
        """Whether the server accepts connections."""
        return self._acceptor is not None

    @property
    def connections(self) -> int:
        """Connections open now."""
        return len(self._conns)

    def stats(self) -> dict[str, int]:
        """JSON-ready counters: accepted, requests, malformed, timeouts, slow (closed under ``min_rate``), evicted,
        refused (at the cap), refused_client (at the per-client cap), accept_errors, errors, browser (refused for
        an ``Origin``: ``browsers=False``); and open."""
        return {**self.counts, "open": len(self._conns)}

    async def start(self) -> int:
        """Listen; returns the port (useful with port 0). Raises OSError when the address is busy."""
        infos = await asyncio.get_running_loop().getaddrinfo(
            self.host, self.port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
        family, type_, proto, _, addr = infos[0]
        sock = socket.socket(family, type_, proto)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(addr)
            sock.listen(1024)  # a burst of connections waits in the kernel, not in a SYN retry
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"cannot listen on {self.host}:{self.port}: {exc.strerror}") from exc
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self.port = int(sock.getsockname()[1])
        self._acceptor = asyncio.create_task(self._accept(sock), name=f"http {self.name} accept")
        return self.port

    async def close(self) -> None:
        """Stop listening and drop the open connections."""
        if self._acceptor is not None:
            self._acceptor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._acceptor
            self._acceptor = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        tasks = [c.task for c in self._conns if c.task is not None]
        for t in tasks:
            t.cancel()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(2.0):
                await asyncio.gather(*tasks, return_exceptions=True)

    # ------------------------------------------------------------------ accepting

    async def _accept(self, sock: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                client, addr = await loop.sock_accept(sock)
            except OSError as exc:
                self.counts["accept_errors"] += 1
                self.ratelog.warning(
                    "accept", "%s endpoint cannot accept a connection: %s", self.name, exc.strerror or exc
                )
                # out of descriptors: shed the longest idle connection so the next accept can succeed
                shed = exc.errno in _RESOURCE_ERRNOS and self._evict("out of file descriptors")
                await asyncio.sleep(0.01 if shed else _ACCEPT_PAUSE)
                continue
            host = _host(addr)
            if not self._admit(host):
                client.close()
                continue
            self.counts["accepted"] += 1
            conn = _Conn(host)
            self._conns.add(conn)
            self._by_host.setdefault(host, set()).add(conn)
            conn.task = asyncio.create_task(self._connection(conn, client), name=f"http {self.name} connection")
            conn.task.add_done_callback(functools.partial(self._ended, conn, client))

    def _admit(self, host: str) -> bool:
        """Whether a new connection from ``host`` may open, after making room for it; counts and logs a refusal."""
        mine = self._by_host.get(host, set())
        per_client = self.limits.per_client
        if len(mine) >= per_client:
            if self._evict(f"at its {per_client}-connection cap for {host}", mine):
                return True
            self.counts["refused_client"] += 1
            self.ratelog.warning(
                "client_cap",
                "%s endpoint: %s holds %d connections, every one busy (its per-client cap): closed a new one",
                self.name,
                host,
                per_client,
            )
            return False
        cap = self.limits.max_connections
        if len(self._conns) < cap:
            return True
        if self._evict(f"at its {cap}-connection cap") or self._evict_fair(host, len(mine)):
            return True
        self.counts["refused"] += 1
        self.ratelog.warning(
            "full", "%s endpoint at its %d-connection cap with every connection busy: closed a new one", self.name, cap
        )
        return False

    def _evict_fair(self, host: str, held: int) -> bool:
        """Close the connection that has been reading its body longest at the address holding the most
        connections, when that address holds at least two more than ``host`` (which holds ``held``); False
        otherwise. Slow bodies from one address cannot shut out another; a request in its handler is never cut."""
        top = max(self._by_host.values(), key=len, default=set())
        reading = [c for c in top if c.reading]
        if len(top) < held + 2 or not reading:
            return False
        oldest = min(reading, key=lambda c: c.since)
        self.counts["evicted"] += 1
        self.ratelog.warning(
            "evict_fair",
            "%s endpoint full: closed a body-reading connection of %s (%d connections) for one from %s",
            self.name,
            oldest.host,
            len(top),
            host,
        )
        self._drop(oldest)
        return True

    def _drop(self, conn: _Conn) -> None:
        self._conns.discard(conn)
        same = self._by_host.get(conn.host)
        if same is not None:
            same.discard(conn)
            if not same:
                del self._by_host[conn.host]
        if conn.task is not None:
            conn.task.cancel()

    def _ended(self, conn: _Conn, client: socket.socket, task: asyncio.Task[None]) -> None:
        if not conn.started:
            # cancelled (evicted) before its first step: no code of the task ran to close the socket
            client.close()
            self._drop(conn)
        exc = None if task.cancelled() else task.exception()
        if exc is not None:
            self.counts["errors"] += 1
            self.ratelog.error(
                "connection", "%s endpoint: a connection failed: %s: %s", self.name, type(exc).__name__, exc
            )

    def _evict(self, why: str, among: set[_Conn] | None = None) -> bool:
        """Close the connection (of ``among``, else of all) that has waited longest for a request head; False
        when none waits."""
        waiting = [c for c in (self._conns if among is None else among) if c.waiting]
        if not waiting:
            return False
        oldest = min(waiting, key=lambda c: c.since)
        self.counts["evicted"] += 1
        self.ratelog.warning("evict", "%s endpoint %s: closed the longest idle connection", self.name, why)
        self._drop(oldest)
        return True

    async def _connection(self, conn: _Conn, client: socket.socket) -> None:
        conn.started = True
        try:
            await self._open(conn, client)
        finally:
            self._drop(conn)

    async def _open(self, conn: _Conn, client: socket.socket) -> None:
        try:
            reader, writer = await self._streams(client)
        except (OSError, TimeoutError) as exc:  # ssl.SSLError is an OSError
            client.close()
            self.counts["timeouts" if isinstance(exc, TimeoutError) else "malformed"] += 1
            self.ratelog.warning("handshake", "%s endpoint: connection setup failed: %s", self.name, type(exc).__name__)
            return
        except BaseException:
            client.close()
            raise
        try:
            await self._serve(conn, reader, writer)
        except (ConnectionError, OSError, TimeoutError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    async def _streams(self, client: socket.socket) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        """Streams over an accepted socket, after the TLS handshake when there is one."""
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=_READ, loop=loop)
        protocol = asyncio.StreamReaderProtocol(reader, loop=loop)
        async with asyncio.timeout(self.limits.header_timeout):
            transport, _ = await loop.connect_accepted_socket(
                lambda: protocol,
                client,
                ssl=self.ssl,
                ssl_handshake_timeout=self.limits.header_timeout if self.ssl is not None else None,
            )
        return reader, asyncio.StreamWriter(transport, protocol, reader, loop)

    # ------------------------------------------------------------------ one connection

    async def _serve(self, conn: _Conn, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        h = h11.Connection(h11.SERVER, max_incomplete_event_size=self.limits.max_header_bytes)
        peer = writer.get_extra_info("peername")
        peercert = writer.get_extra_info("peercert") if self.ssl is not None else None
        first = True
        while True:
            conn.waiting, conn.since = True, time.monotonic()
            try:
                req = await self._read_request(conn, h, reader, writer, first, peer, peercert)
            except h11.RemoteProtocolError as exc:
                self.counts["malformed"] += 1
                status = 431 if exc.error_status_hint == 431 else 400
                self.ratelog.warning(
                    "malformed", "%s endpoint: malformed request from %s: %s", self.name, _host(peer), exc
                )
                await self._send(h, writer, Response.error(status, f"malformed request: {exc}"), close=True)
                return
            except _Timeout as exc:
                self.counts["slow" if exc.slow else "timeouts"] += 1
                if exc.slow:
                    self.ratelog.warning(
                        "slow", "%s endpoint: closed a connection from %s: %s", self.name, _host(peer), exc.message
                    )
                if exc.status is not None:
                    await self._send(h, writer, Response.error(exc.status, exc.message), close=True)
                return
            except HttpError as exc:
                self.counts["malformed"] += 1
                await self._send(h, writer, Response.error(exc.status, exc.message), close=True)
                return
            if req is None:
                return
            first = False
            self.counts["requests"] += 1
            response = await self._answer(req)
            await self._send(h, writer, response, head_only=req.method == "HEAD")
            if h.our_state is h11.MUST_CLOSE or h.their_state is not h11.DONE:
                return
            h.start_next_cycle()

    async def _read_request(
        self,
        conn: _Conn,
        h: h11.Connection,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        first: bool,
        peer: Any,
        peercert: Any,
    ) -> Request | None:
        limits = self.limits
        loop = asyncio.get_running_loop()
        started = False
        head: h11.Request | None = None
        body = bytearray()
        # a phase (the head, then the body) ends by its hard end, or earlier when it falls under min_rate;
        # the wait for a kept-alive connection's next head is no phase (idle_timeout alone)
        begun = loop.time()
        got = 0
        hard = begun + (limits.header_timeout if first else limits.idle_timeout)
        when = self._rate_deadline(begun, got, hard) if first else hard
        try:
            async with asyncio.timeout_at(when) as deadline:
                while True:
                    event = h.next_event()
                    if event is h11.NEED_DATA:
                        if h.they_are_waiting_for_100_continue:
                            writer.write(h.send(h11.InformationalResponse(status_code=100, headers=[])))
                        data = await reader.read(_READ)
                        if data and not started:
                            started = True
                            if not first:
                                begun = loop.time()
                                hard = begun + limits.header_timeout
                        if head is None:
                            got += len(data)
                            when = self._rate_deadline(begun, got, hard)
                            deadline.reschedule(when)
                        h.receive_data(data)
                        continue
                    if isinstance(event, h11.Request):
                        head = event
                        self._check_head(event)
                        begun, got = loop.time(), 0
                        hard = begun + limits.body_timeout
                        when = self._rate_deadline(begun, got, hard)
                        deadline.reschedule(when)
                        # busy with a request: not one to evict for a new connection, but while its body comes,
                        # one to evict for a fair share
                        conn.waiting, conn.reading, conn.since = False, True, time.monotonic()
                    elif isinstance(event, h11.Data):
                        body += event.data
                        if len(body) > self.max_body:
                            raise HttpError(413, f"body over the {self.max_body}-byte limit")
                        got += len(event.data)
                        when = self._rate_deadline(begun, got, hard)
                        deadline.reschedule(when)
                    elif isinstance(event, h11.EndOfMessage):
                        assert head is not None
                        conn.reading = False  # in the handler now: never cut for a fair share
                        return Request(
                            head.method.decode("ascii").upper(),
                            head.target.decode("ascii", "replace"),
                            tuple(head.headers),
                            bytes(body),
                            peer,
                            peercert,
                        )
                    elif isinstance(event, h11.ConnectionClosed):
                        if head is not None or started:
                            raise h11.RemoteProtocolError("connection closed in the middle of a request")
                        return None
                    else:  # PAUSED cannot happen before we answer
                        return None
        except TimeoutError:
            part = "body" if head is not None else "request head"
            if when < hard:
                status = 408 if head is not None or started else None
                raise _Timeout(status, f"{part} slower than {limits.min_rate:g} B/s", slow=True) from None
            if head is not None:
                raise _Timeout(408, f"body not complete within {limits.body_timeout:g} s") from None
            if started:
                raise _Timeout(408, f"request head not complete within {limits.header_timeout:g} s") from None
            raise _Timeout(None, "idle") from None

    def _rate_deadline(self, begun: float, got: int, hard: float) -> float:
        """When a phase begun at ``begun`` with ``got`` bytes so far falls under ``min_rate`` (``hard`` at most)."""
        rate = self.limits.min_rate
        if rate <= 0:
            return hard
        return min(hard, begun + max(self.limits.rate_grace, got / rate))

    def _check_head(self, head: h11.Request) -> None:
        # h11 bounds only a head still incomplete in its buffer; one that came whole is measured here
        size = len(head.method) + len(head.target) + sum(len(n) + len(v) + 4 for n, v in head.headers)
        if size > self.limits.max_header_bytes:
            raise HttpError(431, f"request head over the {self.limits.max_header_bytes}-byte limit")
        names = {name for name, _ in head.headers}
        if b"content-length" in names and b"transfer-encoding" in names:
            # RFC 9112 6.1: both framings in one request is how requests are smuggled past proxies
            raise h11.RemoteProtocolError("both Content-Length and Transfer-Encoding")
        for name, value in head.headers:
            if name == b"content-length" and int(value) > self.max_body:
                raise HttpError(413, f"body of {int(value)} bytes is over the {self.max_body}-byte limit")

    async def _answer(self, req: Request) -> Response:
        if not self.browsers and (origin := req.header("origin")) is not None:
            self.counts["browser"] += 1
            shown = origin[:100].decode("latin-1")
            self.ratelog.warning(
                "browser",
                "%s endpoint: refused %s %s from a web page (Origin %r)",
                self.name,
                req.method,
                req.path[:100],
                shown,
            )
            return Response.error(403, "requests from web pages are refused here (the request has an Origin header)")
        try:
            return await self.handler(req)
        except HttpError as exc:
            return Response.error(exc.status, exc.message)
        except Exception:
            self.counts["errors"] += 1
            if self.ratelog.error(
                "handler", "%s endpoint: the handler failed on %s %s", self.name, req.method, req.path[:100]
            ):
                self.log.debug("handler traceback", exc_info=True)
            return Response.error(500, "internal error")

    async def _send(
        self,
        h: h11.Connection,
        writer: asyncio.StreamWriter,
        response: Response,
        *,
        close: bool = False,
        head_only: bool = False,
    ) -> None:
        if h.our_state not in (h11.IDLE, h11.SEND_RESPONSE):
            return
        headers = [("content-length", str(len(response.body)))]
        if response.content_type:
            headers.append(("content-type", response.content_type))
        headers += list(response.headers)
        if close:
            headers.append(("connection", "close"))
        try:
            out = h.send(h11.Response(status_code=response.status, headers=headers, reason=_reason(response.status)))
            if response.body and not head_only:
                out += h.send(h11.Data(data=response.body))
            out += h.send(h11.EndOfMessage())
        except h11.LocalProtocolError:
            return  # the peer's protocol error left nothing we may send
        writer.write(out)
        async with asyncio.timeout(self.limits.body_timeout):
            await writer.drain()


def _reason(status: int) -> bytes:
    try:
        return HTTPStatus(status).phrase.encode("ascii")
    except ValueError:
        return b""


def _host(peer: Any) -> str:
    return str(peer[0]) if isinstance(peer, tuple) and peer else "?"
