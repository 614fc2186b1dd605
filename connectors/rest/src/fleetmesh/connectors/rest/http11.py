"""Just enough HTTP/1.1 server-side parsing for the push endpoint: request line, headers,
Content-Length or chunked bodies, ``Expect: 100-continue``, keep-alive."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote, urlsplit

from fleetmesh.connectors.rest.errors import PushError

__all__ = ["HttpRequest", "Raw", "read_request", "render_response", "serve_connection"]

REASONS = {200: "OK", 202: "Accepted", 204: "No Content", 400: "Bad Request", 401: "Unauthorized",
           404: "Not Found", 405: "Method Not Allowed", 408: "Request Timeout", 411: "Length Required",
           413: "Payload Too Large", 422: "Unprocessable Content", 431: "Request Header Fields Too Large",
           500: "Internal Server Error", 505: "HTTP Version Not Supported"}


@dataclass(frozen=True)
class Raw:
    """A response body that is not JSON: bytes and their media type."""

    body: bytes
    content_type: str


@dataclass
class HttpRequest:
    """A parsed request."""

    method: str
    path: str
    version: str
    headers: dict[str, str]
    body: bytes

    @property
    def keep_alive(self) -> bool:
        """Whether the connection stays open after the answer."""
        conn = self.headers.get("connection", "").lower()
        return conn != "close" if self.version == "HTTP/1.1" else conn == "keep-alive"


async def read_request(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, max_body: int) -> HttpRequest | None:
    """The next request on a connection; None at a clean end of stream; :class:`PushError` when malformed."""
    try:
        head = await reader.readuntil(b"\r\n\r\n")
    except asyncio.IncompleteReadError as exc:
        if not exc.partial.strip():
            return None
        raise PushError(400, "incomplete request head") from None
    except asyncio.LimitOverrunError:
        raise PushError(431, "request head too large") from None
    lines = head[:-4].decode("latin-1").split("\r\n")
    try:
        method, target, version = lines[0].split(" ")
    except ValueError:
        raise PushError(400, f"bad request line {lines[0][:80]!r}") from None
    if version not in ("HTTP/1.1", "HTTP/1.0"):
        raise PushError(505, f"unsupported version {version[:20]!r}")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if not sep or not name.strip():
            raise PushError(400, f"bad header line {line[:80]!r}")
        headers[name.strip().lower()] = value.strip()
    path = unquote(urlsplit(target).path or "/")
    if headers.get("expect", "").lower() == "100-continue":
        writer.write(b"HTTP/1.1 100 Continue\r\n\r\n")
    if "chunked" in headers.get("transfer-encoding", "").lower():
        body = await _read_chunked(reader, max_body)
    else:
        try:
            length = int(headers.get("content-length", "0"))
        except ValueError:
            raise PushError(400, "bad Content-Length") from None
        if length < 0:
            raise PushError(400, "bad Content-Length")
        if length > max_body:
            raise PushError(413, f"body of {length} bytes is over the {max_body}-byte limit")
        try:
            body = await reader.readexactly(length) if length else b""
        except asyncio.IncompleteReadError:
            raise PushError(400, "body shorter than Content-Length") from None
    return HttpRequest(method.upper(), path, version, headers, body)


async def _read_chunked(reader: asyncio.StreamReader, max_body: int) -> bytes:
    body = bytearray()
    try:
        while True:
            size_line = await reader.readuntil(b"\r\n")
            try:
                size = int(size_line.split(b";", 1)[0].strip(), 16)
            except ValueError:
                raise PushError(400, "bad chunk size") from None
            if size == 0:
                while (await reader.readuntil(b"\r\n")) != b"\r\n":
                    pass
                return bytes(body)
            if len(body) + size > max_body:
                raise PushError(413, f"body over the {max_body}-byte limit")
            body += await reader.readexactly(size)
            await reader.readexactly(2)
    except (asyncio.IncompleteReadError, asyncio.LimitOverrunError):
        raise PushError(400, "incomplete chunked body") from None


def render_response(status: int, doc: Any = None, *, close: bool = False,
                    headers: tuple[tuple[str, str], ...] = ()) -> bytes:
    """An HTTP/1.1 response with a JSON body (none for 204), or a :class:`Raw` one."""
    lines = [f"HTTP/1.1 {status} {REASONS.get(status, 'Status')}"]
    body = b""
    if isinstance(doc, Raw):
        body = doc.body
        lines += [f"Content-Type: {doc.content_type}", f"Content-Length: {len(body)}"]
    elif status != 204:
        body = json.dumps(doc if doc is not None else {}, separators=(",", ":")).encode()
        lines += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
    lines += [f"{k}: {v}" for k, v in headers]
    if close:
        lines.append("Connection: close")
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body


async def serve_connection(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    handle: Callable[[HttpRequest], Awaitable[tuple[int, Any]]],
    *,
    max_body: int,
    idle_timeout: float,
) -> None:
    """Serve one HTTP/1.1 connection: requests in turn (keep-alive) until the client closes, asks to
    close, sends a malformed request (answered with its status) or is idle for ``idle_timeout``."""
    try:
        while True:
            try:
                async with asyncio.timeout(idle_timeout):
                    req = await read_request(reader, writer, max_body)
            except PushError as exc:
                writer.write(render_response(exc.status, {"error": exc.message}, close=True))
                await writer.drain()
                return
            except TimeoutError:
                return
            if req is None:
                return
            status, doc = await handle(req)
            writer.write(render_response(status, doc, close=not req.keep_alive))
            await writer.drain()
            if not req.keep_alive:
                return
    except (ConnectionError, OSError):
        return
    finally:
        writer.close()
