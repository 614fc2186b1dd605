"""Malformed HTTP on raw sockets, at the push endpoint and the webhook command endpoint: a clear 400 (or 401),
the connection closed, and the endpoint goes on serving everyone else."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest

from fleetmesh.gateway.testing import WebhookPlatform, free_port, running_gateway, wait_until

from .test_push import TOKEN, push_yaml
from .test_webhook import webhook_yaml

GOOD = json.dumps(
    {"position": {"x": 1, "y": 2, "orientation": 0}, "battery_percentage": 50, "state_id": 3, "errors": []}
).encode()
AUTH = f"Authorization: Bearer {TOKEN}\r\n".encode()


def _post(path: str, extra: bytes, body: bytes) -> bytes:
    return b"POST " + path.encode() + b" HTTP/1.1\r\nHost: gw\r\n" + extra + b"\r\n" + body


MALFORMED = {
    "two Content-Length values": _post(
        "/push/mir-1", AUTH + b"Content-Length: 5\r\nContent-Length: %d\r\n" % len(GOOD), GOOD
    ),
    "space before the colon": _post("/push/mir-1", AUTH + b"Content-Length : %d\r\n" % len(GOOD), GOOD),
    "xchunked": _post(
        "/push/mir-1", AUTH + b"Transfer-Encoding: xchunked\r\n", b"%x\r\n%s\r\n0\r\n\r\n" % (len(GOOD), GOOD)
    ),
    "chunked and a length": _post(
        "/push/mir-1",
        AUTH + b"Transfer-Encoding: chunked\r\nContent-Length: 3\r\n",
        b"%x\r\n%s\r\n0\r\n\r\n" % (len(GOOD), GOOD),
    ),
    "bad request line": b"POST /push/mir-1 HTTP/1.1 extra\r\nHost: gw\r\n\r\n",
    "bare LF in a header name": _post("/push/mir-1", AUTH + b"Content\nLength: 2\r\n", b"{}"),
    "bad chunk size": _post("/push/mir-1", AUTH + b"Transfer-Encoding: chunked\r\n", b"zz\r\n{}\r\n0\r\n\r\n"),
}


@pytest.fixture
def push_port(monkeypatch: pytest.MonkeyPatch) -> int:
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    return free_port()


@pytest.mark.parametrize("case", list(MALFORMED))
async def test_a_malformed_push_gets_400_and_a_closed_connection(example, push_port, raw_http, case):
    async with running_gateway(push_yaml(example, push_port)) as gw:
        await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint")
        reply = await raw_http(push_port, MALFORMED[case])
        assert reply.status == 400, reply.data[:300]
        assert "error" in reply.json() and reply.closed
        assert reply.headers.get("connection") == "close"
        robot = gw.stats.robots["mir/mir-1"]
        assert robot.normalized == 0  # nothing of the malformed request was taken
        ok = await raw_http(
            push_port, _post("/push/mir-1", AUTH + b"Content-Length: %d\r\nConnection: close\r\n" % len(GOOD), GOOD)
        )
        assert ok.status == 204 and robot.normalized == 1


async def test_a_non_ascii_bearer_token_is_refused_at_the_push_endpoint(example, push_port, raw_http):
    async with running_gateway(push_yaml(example, push_port)) as gw:
        await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint")
        body = _post("/push/mir-1", "Authorization: Bearer tökén\r\nContent-Length: 2\r\n".encode(), b"{}")
        reply = await raw_http(push_port, body, wait=2.0)
        assert reply.status == 401
        assert gw.stats.connectors["mir-push"].rejected["push_401"] == 1


@pytest.fixture
def hook() -> Iterator[int]:
    """A platform's HTTP endpoint that takes every batch."""
    with WebhookPlatform() as platform:
        yield platform.port


COMMAND = json.dumps({"id": "c1", "fleet": "a", "robot_id": "sim-0", "action": {"type": "pause"}}).encode()


@pytest.mark.parametrize("token", ["tökén", "tok\x00en"])
async def test_the_webhook_endpoint_refuses_odd_tokens_and_goes_on(tmp_path, hook, raw_http, monkeypatch, token):
    monkeypatch.setenv("DASH_TOKEN", "tok")
    cmd_port = free_port()
    async with running_gateway(webhook_yaml(tmp_path, f"http://127.0.0.1:{hook}/hook", listen=cmd_port)) as gw:
        await wait_until(lambda: gw.extensions and gw.extensions[0].port, message="command endpoint")
        head = f"Authorization: Bearer {token}\r\nContent-Length: {len(COMMAND)}\r\n".encode()
        reply = await raw_http(cmd_port, _post("/commands", head, COMMAND), wait=2.0)
        assert reply.status in (400, 401), reply.data[:200]
        for case in ("two Content-Length values", "xchunked"):
            bad = await raw_http(cmd_port, MALFORMED[case].replace(b"/push/mir-1", b"/commands"))
            assert bad.status == 400 and bad.closed
        good = await raw_http(
            cmd_port,
            _post(
                "/commands",
                b"Authorization: Bearer tok\r\nConnection: close\r\nContent-Length: %d\r\n" % len(COMMAND),
                COMMAND,
            ),
        )
        assert good.status == 200 and good.json()["status"] == "succeeded"


SCHEMES_OF_ANY_CASE = ["bearer", "BEARER", "bEaReR", "Bearer "]
"""``Authorization: <scheme> <token>`` a client may send for Bearer (RFC 7235: the scheme is case-insensitive,
and one or more spaces follow it); the last one has two spaces."""
NOT_THE_TOKEN = ["Bearertok", "Basic tok", "bearer TOK", "bearer", "tok"]
"""What is no bearer token ``tok``: no space after the scheme, another scheme, the token in another case, none."""


async def test_the_webhook_endpoint_takes_the_bearer_scheme_in_any_case(tmp_path, hook, raw_http, monkeypatch):
    """``Authorization: bearer <token>`` was refused 401: the scheme was compared case-sensitively, though RFC
    7235 makes it case-insensitive. Now any case is taken, and still only the exact token."""
    monkeypatch.setenv("DASH_TOKEN", "tok")
    cmd_port = free_port()
    async with running_gateway(webhook_yaml(tmp_path, f"http://127.0.0.1:{hook}/hook", listen=cmd_port)) as gw:
        await wait_until(lambda: gw.extensions and gw.extensions[0].port, message="command endpoint")
        for scheme in SCHEMES_OF_ANY_CASE:
            head = f"Authorization: {scheme} tok\r\nConnection: close\r\nContent-Length: {len(COMMAND)}\r\n"
            reply = await raw_http(cmd_port, _post("/commands", head.encode(), COMMAND))
            assert reply.status == 200 and reply.json()["status"] == "succeeded", (scheme, reply.data[:200])
        for value in NOT_THE_TOKEN:
            head = f"Authorization: {value}\r\nConnection: close\r\nContent-Length: {len(COMMAND)}\r\n"
            reply = await raw_http(cmd_port, _post("/commands", head.encode(), COMMAND))
            assert reply.status == 401, (value, reply.data[:200])
        assert gw.extensions[0].stats()["commands"] == {"succeeded": len(SCHEMES_OF_ANY_CASE)}


async def test_the_push_endpoint_takes_the_bearer_scheme_in_any_case(example, push_port, raw_http):
    """The push endpoint compared ``Authorization`` whole, so ``bearer <token>`` was refused 401. Now the scheme
    is taken in any case, the token still exactly."""
    async with running_gateway(push_yaml(example, push_port)) as gw:
        await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint")
        for scheme in SCHEMES_OF_ANY_CASE:
            head = f"Authorization: {scheme} {TOKEN}\r\nConnection: close\r\nContent-Length: {len(GOOD)}\r\n"
            reply = await raw_http(push_port, _post("/push/mir-1", head.encode(), GOOD))
            assert reply.status == 204, (scheme, reply.data[:200])
        for value in (f"Bearer{TOKEN}", f"Basic {TOKEN}", f"bearer {TOKEN.swapcase()}", "bearer"):
            head = f"Authorization: {value}\r\nConnection: close\r\nContent-Length: {len(GOOD)}\r\n"
            reply = await raw_http(push_port, _post("/push/mir-1", head.encode(), GOOD))
            assert reply.status == 401, (value, reply.data[:200])
        assert gw.stats.robots["mir/mir-1"].normalized == len(SCHEMES_OF_ANY_CASE)
        assert gw.stats.connectors["mir-push"].rejected["push_401"] == 4
