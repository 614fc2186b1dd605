"""One broken robot of every kind next to healthy ones, all on real servers: each failure stays that robot's,
counted under its own category; the healthy robots publish every state and the connector never restarts."""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import ssl
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import OperationalState

MAX_RESPONSE = 65536


class Misbehaving(BaseHTTPRequestHandler):
    """A robot per first path segment, each wrong in its own way."""

    def do_GET(self) -> None:
        kind = self.path.strip("/").split("/")[0]
        if kind == "garbage":
            self._answer(200, b"Oops <html>not json</html>", "text/html")
        elif kind == "500":
            self._answer(500, b'{"error_human": "Oops, internal"}')
        elif kind == "loud":  # its own words, a megabyte of them
            self._answer(500, json.dumps({"error_human": "Motor fault " + "x" * 1_000_000}).encode())
        elif kind == "auth":
            self._answer(401, b'{"error_human": "Unauthorized"}')
        elif kind == "latin1":
            self._answer(200, b'{"position": {"x": 1, "y": 2, "orientation": 0}, "name": "caf\xe9"}')
        elif kind == "huge":  # no Content-Length: the body streams until the client gives up
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            with contextlib.suppress(OSError):
                self.wfile.write(b"[" + b"1," * (8 * MAX_RESPONSE))
        else:
            self._answer(404, b"{}")

    def _answer(self, status: int, body: bytes, ctype: str = "application/json") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


def _serve(server: ThreadingHTTPServer) -> ThreadingHTTPServer:
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@pytest.fixture
def broken(pki: Path) -> Iterator[dict[str, str]]:
    """Base URLs of the broken robots, by the category each must be counted under."""
    plain = _serve(ThreadingHTTPServer(("127.0.0.1", 0), Misbehaving))
    tls = ThreadingHTTPServer(("127.0.0.1", 0), Misbehaving)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(pki / "self.pem", pki / "self.key")
    tls.socket = ctx.wrap_socket(tls.socket, server_side=True)
    _serve(tls)
    frozen = socket.socket()  # accepts (in the kernel) and never answers
    frozen.bind(("127.0.0.1", 0))
    frozen.listen(64)
    p = plain.server_port
    yield {
        "tls": f"https://127.0.0.1:{tls.server_port}/garbage",
        "connection": f"http://127.0.0.1:{free_port()}",
        "timeout": f"http://127.0.0.1:{frozen.getsockname()[1]}",
        "bad_json": f"http://127.0.0.1:{p}/garbage",
        "http_500": f"http://127.0.0.1:{p}/500",
        "auth": f"http://127.0.0.1:{p}/auth",
        "bad_encoding": f"http://127.0.0.1:{p}/latin1",
        "too_large": f"http://127.0.0.1:{p}/huge",
    }
    for s in (plain, tls):
        s.shutdown()
        s.server_close()
    frozen.close()


REJECTED = {"bad_json", "bad_encoding", "too_large"}  # the robot answered, the answer was unusable


async def test_each_broken_robot_fails_alone(sim_factory, gw_yaml, broken, example):
    sim = sim_factory(robots=2)
    robots: list[dict[str, Any]] = [{"id": f"ok-{n}", "base_url": f"{sim.url}/robots/{n}"} for n in (1, 2)]
    robots += [{"id": f"bad-{kind.replace('_', '-')}", "base_url": url} for kind, url in broken.items()]
    text = gw_yaml(sim.port, robots=robots, max_response=MAX_RESPONSE, timeouts={"connect": 0.5, "read": 0.5})
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        stats = gw.stats.robots

        def counted() -> bool:
            return all(
                (
                    stats[f"mir/bad-{k.replace('_', '-')}"].rejected
                    if k in REJECTED
                    else stats[f"mir/bad-{k.replace('_', '-')}"].failures
                )[k]
                >= 3
                for k in broken
            )

        await wait_until(counted, message="every broken robot counted under its category")
        seen = {n: stats[f"mir/ok-{n}"].received for n in (1, 2)}
        await wait_until(
            lambda: all(stats[f"mir/ok-{n}"].received >= seen[n] + 10 for n in (1, 2)),
            timeout=60,
            message="the healthy robots polled on",
        )
        assert gw.stats.connectors["mir"].restarts == 0
        for kind in broken:
            c = stats[f"mir/bad-{kind.replace('_', '-')}"]
            counts = c.rejected if kind in REJECTED else c.failures
            assert set(counts) == {kind}, (kind, c.as_dict())
        assert "certificate verify failed" in stats["mir/bad-tls"].last_error
        assert "not UTF-8" in stats["mir/bad-bad-encoding"].last_error
        assert f"over the {MAX_RESPONSE}-byte limit" in stats["mir/bad-too-large"].last_error
        for n in (1, 2):
            c = stats[f"mir/ok-{n}"]
            # every answer became a state (published, or the same as the last one): nothing lost, nothing failed
            assert not c.failures and not c.rejected and c.last_error is None, c.as_dict()
            per_answer = 1 + len(example["connectors"][0]["endpoints"][0]["telemetry"])  # the state + telemetry
            assert c.normalized + c.unchanged == c.received * per_answer
            state = (await client.states())[f"fleetmesh/robot/mir/ok-{n}/state"]
            assert state.operational_state == OperationalState.IDLE
            assert (await client.presence())[f"fleetmesh/robot/mir/ok-{n}/presence"].status.value == "online"


class Trickler:
    """A robot that answers one byte every 0.1 s, forever: within any read timeout, never done. ``head``
    trickles a header line, else the headers come whole and the body trickles."""

    def __init__(self, head: bool):
        self.head = head
        self.open = 0
        """Connections it is trickling into now."""
        self._stop = threading.Event()
        self._socket = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._socket.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            while not self._stop.is_set():
                conn, _ = self._socket.accept()
                threading.Thread(target=self._trickle, args=(conn,), daemon=True).start()

    def _trickle(self, conn: socket.socket) -> None:
        self.open += 1
        try:
            conn.recv(65536)
            start = b"HTTP/1.1 200 OK\r\nX-Slow: " if self.head else b"HTTP/1.1 200 OK\r\n\r\n"
            conn.sendall(start)
            while not self._stop.wait(0.1):
                conn.sendall(b"a" if self.head else b" ")
        except OSError:
            pass
        finally:
            self.open -= 1
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._socket.close()


@pytest.fixture
def tricklers() -> Iterator[list[Trickler]]:
    made = [Trickler(head=True), Trickler(head=False)]
    yield made
    for t in made:
        t.close()


async def test_robots_that_trickle_their_answers_hold_no_thread(sim_factory, gw_yaml, tricklers):
    """The read timeout holds per read, so a robot sending a byte within each never times out by it; the
    overall deadline cuts the exchange, and frees its thread: without that each poll given up kept one of the
    connector's threads until every thread trickled and the healthy robots went offline."""
    sim = sim_factory(robots=2)
    robots: list[dict[str, Any]] = [{"id": f"ok-{n}", "base_url": f"{sim.url}/robots/{n}"} for n in (1, 2)]
    robots += [{"id": f"slow-{i}", "base_url": t.url} for i, t in enumerate(tricklers)]
    workers = 3
    text = gw_yaml(sim.port, robots=robots, workers=workers, timeouts={"connect": 0.5, "read": 0.5, "total": 1.0})
    async with running_gateway(text) as gw:
        stats = gw.stats.robots

        def given_up(robot: str) -> int:
            return stats[robot].failures["timeout"] if robot in stats else 0

        await wait_until(
            lambda: all(given_up(f"mir/slow-{i}") >= 2 * workers for i in range(2)),
            timeout=60,
            message="each trickling robot given up on more often than there are threads",
        )
        seen = {n: stats[f"mir/ok-{n}"].received for n in (1, 2)}
        await wait_until(
            lambda: all(stats[f"mir/ok-{n}"].received >= seen[n] + 10 for n in (1, 2)),
            timeout=30,
            message="the healthy robots polled on",
        )
        for n in (1, 2):
            c = stats[f"mir/ok-{n}"]
            assert not c.failures and c.last_error is None, c.as_dict()
        await wait_until(lambda: all(t.open <= 1 for t in tricklers), message="no exchange given up stays open")


async def test_a_robots_own_words_are_cut_short_in_errors_and_the_log(gw_yaml, caplog):
    """A robot answering 500 with a megabyte of error text: the failure names its words, cut short, in the
    log, its last error and its presence. Before, the whole megabyte went into every failure line (one per
    status code and log interval) and every command reply."""
    caplog.set_level(logging.WARNING, "fleetmesh.connector")
    server = _serve(ThreadingHTTPServer(("127.0.0.1", 0), Misbehaving))
    try:
        port = server.server_port
        text = gw_yaml(port, robots=[{"id": "loud", "base_url": f"http://127.0.0.1:{port}/loud"}])
        async with running_gateway(text) as gw, consumer_bus(gw) as bus:
            counters = await wait_until(lambda: gw.stats.robots.get("mir/loud"), message="the robot polled")
            await wait_until(lambda: counters.failures["http_500"] >= 2, message="two failed polls")
            presence = (await FleetClient(bus).presence())["fleetmesh/robot/mir/loud/presence"]
        lines = [r.getMessage() for r in caplog.records if "loud" in r.getMessage()]
        assert lines and all("HTTP 500" in line and "Motor fault xxx" in line for line in lines)
        assert max(len(line) for line in lines) < 1000
        assert "Motor fault xxx" in (counters.last_error or "") and "Motor fault xxx" in presence.reason
    finally:
        server.shutdown()
        server.server_close()
