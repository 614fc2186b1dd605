"""Fixtures of the operations tests: a platform's webhook endpoint, and HTTP GETs from a thread."""

from __future__ import annotations

import asyncio
import json
import ssl
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest


@dataclass
class Reply:
    """One HTTP answer."""

    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


async def http_get(url: str, *, headers: dict[str, str] | None = None,
                   context: ssl.SSLContext | None = None) -> Reply:
    """GET ``url`` with urllib on a thread (a real client, off the gateway's loop); 4xx/5xx are replies too."""

    def run() -> Reply:
        req = urllib.request.Request(url, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=10, context=context) as resp:
                return Reply(resp.status, {k.lower(): v for k, v in resp.headers.items()}, resp.read())
        except urllib.error.HTTPError as err:
            return Reply(err.code, {k.lower(): v for k, v in err.headers.items()}, err.read())

    return await asyncio.to_thread(run)


class Platform:
    """A platform's webhook endpoint: answers every POST with ``status``; counts the messages it took."""

    def __init__(self) -> None:
        self.status = 204
        self.messages = 0
        platform = self

        class Hook(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                if platform.status < 300:
                    platform.messages += len(body["messages"])
                self.send_response(platform.status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Hook)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"


@pytest.fixture
def platform() -> Iterator[Platform]:
    """A running webhook endpoint on 127.0.0.1."""
    p = Platform()
    threading.Thread(target=p.server.serve_forever, daemon=True).start()
    yield p
    p.server.shutdown()
    p.server.server_close()
