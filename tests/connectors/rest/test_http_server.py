"""The gateway's shared HTTP server (fleetmesh.gateway.infra.http) on its own: framing, limits, errors and TLS with
client certificates, over real sockets."""

from __future__ import annotations

import asyncio
import ssl
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
import requests

from fleetmesh.gateway.infra.http import HttpError, HttpLimits, HttpServer, Request, Response


async def _echo(req: Request) -> Response:
    if req.path == "/boom":
        raise RuntimeError("handler bug")
    if req.path == "/teapot":
        raise HttpError(418, "short and stout")
    cert = req.peercert or {}
    subject = dict(x[0] for x in cert.get("subject", ()))
    return Response.json(
        200,
        {
            "method": req.method,
            "path": req.path,
            "query": req.query,
            "len": len(req.body),
            "auth": (req.header("authorization") or b"").decode("latin-1"),
            "client": subject.get("commonName"),
        },
    )


@pytest.fixture
async def server() -> AsyncIterator[HttpServer]:
    s = HttpServer(_echo, limits=HttpLimits(max_header_bytes=2048), max_body=4096, name="test")
    await s.start()
    yield s
    await s.close()


async def test_keep_alive_pipelining_head_and_100_continue(server, raw_http):
    two = (
        b"GET /a?x=1 HTTP/1.1\r\nHost: h\r\n\r\n"
        b"POST /b%20c HTTP/1.1\r\nHost: h\r\nContent-Length: 3\r\n\r\nabc"
        b"HEAD /c HTTP/1.1\r\nHost: h\r\nConnection: close\r\n\r\n"
    )
    reply = await raw_http(server.port, two)
    assert reply.closed and reply.data.count(b"HTTP/1.1 200 OK") == 3
    assert b'"path":"/a","query":"x=1","len":0' in reply.data and b'"path":"/b c","query":"","len":3' in reply.data
    assert reply.data.rstrip().endswith(b"content-type: application/json\r\nConnection: close")  # HEAD: no body
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    writer.write(b"POST /d HTTP/1.1\r\nHost: h\r\nExpect: 100-continue\r\nContent-Length: 2\r\n\r\n")
    assert (await reader.readuntil(b"\r\n\r\n")).startswith(b"HTTP/1.1 100 ")
    writer.write(b"ok")
    assert (await reader.readuntil(b"\r\n\r\n")).startswith(b"HTTP/1.1 200 ")
    writer.close()


async def test_limits_and_errors_are_answers_and_the_server_goes_on(server, raw_http):
    big_head = b"GET / HTTP/1.1\r\nHost: h\r\nX-Big: " + b"a" * 4096 + b"\r\n\r\n"
    assert (await raw_http(server.port, big_head)).status == 431
    too_long = b"POST / HTTP/1.1\r\nHost: h\r\nContent-Length: 5000\r\n\r\n"
    r = await raw_http(server.port, too_long)
    assert r.status == 413 and r.closed and "over the 4096-byte limit" in r.json()["error"]
    chunk = b"800\r\n" + b"x" * 2048 + b"\r\n"
    r = await raw_http(server.port, b"POST / HTTP/1.1\r\nHost: h\r\nTransfer-Encoding: chunked\r\n\r\n" + chunk * 3)
    assert r.status == 413 and r.closed
    r = await raw_http(server.port, b"GET /boom HTTP/1.1\r\nHost: h\r\nConnection: close\r\n\r\n")
    assert r.status == 500 and r.json() == {"error": "internal error"}
    r = await raw_http(server.port, b"GET /teapot HTTP/1.1\r\nHost: h\r\nConnection: close\r\n\r\n")
    assert r.status == 418 and r.json() == {"error": "short and stout"}
    r = await raw_http(
        server.port, "GET / HTTP/1.1\r\nHost: h\r\nAuthorization: Bearer tökén\r\nConnection: close\r\n\r\n".encode()
    )
    assert r.status == 200 and r.json()["auth"] == "Bearer tökén".encode().decode("latin-1")
    stats = server.stats()
    assert stats["errors"] == 1 and stats["malformed"] == 3 and stats["open"] == 0


async def test_tls_with_client_certificates(pki: Path):
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(pki / "ca.pem"))
    ctx.load_cert_chain(pki / "server.pem", pki / "server.key")
    ctx.verify_mode = ssl.CERT_REQUIRED
    s = HttpServer(_echo, ssl=ctx, name="tls")
    port = await s.start()
    url = f"https://127.0.0.1:{port}/x"
    client_cert = (str(pki / "client.pem"), str(pki / "client.key"))

    def get(**tls: Any) -> requests.Response:
        return requests.get(url, timeout=5, **tls)

    try:
        r = await asyncio.to_thread(get, verify=str(pki / "ca.pem"), cert=client_cert)
        assert r.status_code == 200 and r.json()["client"] == "client"
        with pytest.raises(requests.exceptions.RequestException):  # no client certificate: no session
            await asyncio.to_thread(get, verify=str(pki / "ca.pem"))
        with pytest.raises(requests.exceptions.SSLError):  # the system's CAs do not know the server's
            await asyncio.to_thread(get)
        with pytest.raises(requests.exceptions.RequestException):  # a client certificate of another CA: none
            await asyncio.to_thread(
                get, verify=str(pki / "ca.pem"), cert=(str(pki / "self.pem"), str(pki / "self.key"))
            )
        r = await asyncio.to_thread(get, verify=str(pki / "ca.pem"), cert=client_cert)
        assert r.status_code == 200  # failed handshakes cost the server nothing
        assert s.stats()["malformed"] >= 1
    finally:
        await s.close()


async def test_a_busy_port_fails_start_with_oserror(server):
    other = HttpServer(_echo, port=server.port)
    with pytest.raises(OSError):
        await other.start()
    assert not other.listening
