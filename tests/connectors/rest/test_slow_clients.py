"""Clients that trickle a request head or body, trying to hold every connection slot of the gateway's shared HTTP
server (fleetmesh.gateway.infra.http): the per-client cap, the fair share at the cap and the minimum rate keep
a normal client's request going through, and the attackers' connections are closed and counted. Real sockets on
127.0.0.x; the attackers are raw ``socket`` ones in a thread of their own."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager

import pytest
import requests

from fleetmesh.gateway.infra.http import HttpLimits, HttpServer, Request, Response
from fleetmesh.gateway.testing import wait_until

PUSH = b'{"position": {"x": 1, "y": 2}, "battery_percentage": 50, "errors": []}' * 40
"""A robot's push of a few kB."""
HEAD = b"POST /push/r HTTP/1.1\r\nHost: gw\r\nContent-Length: 5000\r\n\r\n"
"""A complete head announcing a body the attacker never finishes."""


async def _ok(req: Request) -> Response:
    return Response.json(200, {"len": len(req.body)})


@asynccontextmanager
async def _server(limits: HttpLimits) -> AsyncIterator[HttpServer]:
    server = HttpServer(_ok, limits=limits, max_body=8192, name="slow")
    await server.start()
    try:
        yield server
    finally:
        await server.close()


class Trickle:
    """``count`` raw connections from ``source`` to 127.0.0.1:``port``: each sends ``start``, then ``byte`` every
    ``every`` seconds, never the whole request, until the server closes it or the attack stops. ``replies[i]`` is
    what connection ``i`` got back, ``closed[i]`` whether the server closed it."""

    def __init__(self, port: int, source: str, start: bytes, byte: bytes, count: int, every: float = 0.05):
        self.byte = byte
        self.every = every
        self.socks = [socket.create_connection(("127.0.0.1", port), 5, (source, 0)) for _ in range(count)]
        for s in self.socks:
            s.sendall(start)
            s.setblocking(False)
        self.replies = [b""] * count
        self.closed = [False] * count
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            for i, s in enumerate(self.socks):
                if not self.closed[i]:
                    self._step(i, s)

    def _step(self, i: int, s: socket.socket) -> None:
        # read before sending: a byte sent after the server's answer and close makes it reset the connection
        if self._read(i, s):
            try:
                s.send(self.byte)
            except OSError:
                self._read(i, s)
                self.closed[i] = True  # reset or broken pipe: closed by the server

    def _read(self, i: int, s: socket.socket) -> bool:
        """Take what connection ``i`` has to read; whether it is still open."""
        try:
            while chunk := s.recv(4096):
                self.replies[i] += chunk
        except BlockingIOError:
            return True  # nothing more to read: still open
        except OSError:
            pass  # reset
        self.closed[i] = True
        return False

    def stop(self) -> None:
        """End the attack and close what is left."""
        self._stop.set()
        self._thread.join(5)
        for s in self.socks:
            s.close()


@contextmanager
def trickle(port: int, source: str, start: bytes, byte: bytes, count: int) -> Iterator[Trickle]:
    """A :class:`Trickle` attack, stopped at the end."""
    attack = Trickle(port, source, start, byte, count)
    try:
        yield attack
    finally:
        attack.stop()


async def _push(port: int) -> requests.Response:
    """A normal client's push from 127.0.0.1 (in a thread: the server runs on this loop)."""
    return await asyncio.to_thread(
        requests.post, f"http://127.0.0.1:{port}/push/r", data=PUSH, timeout=10, headers={"Connection": "close"}
    )


async def _push_until_through(port: int) -> requests.Response:
    """A normal client's push, again after each refused connection, as a robot retries; a timeout against a hang."""
    async with asyncio.timeout(30):
        while True:
            try:
                return await _push(port)
            except requests.ConnectionError:
                await asyncio.sleep(0.1)


async def test_one_address_trickling_bodies_cannot_take_every_slot():
    """Four slots, and one address opening connections that send a head and trickle the body: every slot was busy
    with a request for ``body_timeout`` each, so a robot's push was closed unanswered. Now that address holds at
    most its per-client cap (a quarter of the slots by default): a new one closes its own connection still in its
    head, or is refused and counted when its connection is in a body; the push goes through at once while the
    attack goes on."""
    async with _server(HttpLimits(max_connections=4, header_timeout=60, body_timeout=60)) as server:
        with trickle(server.port, "127.0.0.2", HEAD, b"x", 4) as first:
            await wait_until(lambda: sum(first.closed) == 3, 10, message="three of the address's four closed")
            with trickle(server.port, "127.0.0.2", HEAD, b"x", 4) as more:
                await wait_until(lambda: all(more.closed), 10, message="the address's next four refused")
                r = await _push(server.port)
                assert r.status_code == 200 and r.json() == {"len": len(PUSH)}
                assert first.closed.count(False) == 1  # the one within the cap still trickles
        stats = server.stats()
        assert stats["refused_client"] == 4 and stats["refused"] == 0 and stats["requests"] == 1


async def test_a_full_server_makes_room_for_another_address_by_closing_a_trickled_body():
    """One address may hold every slot when its cap says so; trickled bodies there left no room for anyone else.
    Now a new connection from another address closes that address's connection longest in its body, and the push
    goes through at once; the attacker's other connections are untouched."""
    limits = HttpLimits(max_connections=4, max_connections_per_client=4, header_timeout=60, body_timeout=60)
    async with _server(limits) as server:
        with trickle(server.port, "127.0.0.2", HEAD, b"x", 4) as attack:
            await wait_until(lambda: server.connections == 4, 10)
            r = await _push(server.port)
            assert r.status_code == 200 and r.json() == {"len": len(PUSH)}
            assert server.stats()["evicted"] == 1 and server.stats()["refused"] == 0
            await wait_until(lambda: sum(attack.closed) == 1, 10, message="one attacker connection closed")
            assert attack.replies[attack.closed.index(True)] == b""  # cut, not answered


@pytest.mark.parametrize("part", ["head", "body"])
async def test_trickled_heads_and_bodies_are_closed_under_the_minimum_rate(part):
    """Four slots held by four addresses, one connection each, trickling a head or a body at 20 B/s: neither cap
    helps (no address holds more than its share), and each slot was held for the whole 60-s timeout. Now, past
    the default 5-s grace, a connection under the default 100 B/s is answered 408 and closed, counted as slow,
    and a robot's push (retried, as robots do) gets through while the attackers keep trickling."""
    start, byte = (b"POST /push/r HTTP/1.1\r\nHost: gw\r\n", b"X") if part == "head" else (HEAD, b"x")
    async with _server(HttpLimits(max_connections=4, header_timeout=60, body_timeout=60)) as server:
        attacks = [trickle(server.port, f"127.0.0.{2 + i}", start, byte, 1) for i in range(4)]
        with attacks[0] as a, attacks[1] as b, attacks[2] as c, attacks[3] as d:
            await wait_until(lambda: server.connections == 4, 10)
            r = await _push_until_through(server.port)
            assert r.status_code == 200 and r.json() == {"len": len(PUSH)}
            await wait_until(lambda: all(x.closed[0] for x in (a, b, c, d)), 30, message="every attacker closed")
        stats = server.stats()
        # a connection still in its head is the one a new connection past the cap closes (as before): in the
        # head case the push may take one attacker's slot that way, the others end under the rate
        evicted = stats["evicted"] if part == "head" else 0
        assert stats["evicted"] == evicted and stats["slow"] == 4 - evicted and stats["timeouts"] == 0
        name = "request head" if part == "head" else "body"
        # the server closes with the attacker's latest bytes unread, so its kernel may reset the connection
        # and drop the 408 before the attacker reads it: every answer that came is the 408
        answered = [x.replies[0] for x in (a, b, c, d) if x.replies[0]]
        assert answered
        assert all(g.startswith(b"HTTP/1.1 408 ") and f"{name} slower than 100 B/s".encode() in g for g in answered)
        assert stats["requests"] == 1


async def test_a_robot_on_a_slow_link_is_not_cut_off():
    """The minimum rate never hurts a real client on a poor link: a push of 2 kB sent in 100-byte pieces at about
    1 kB/s, past a 1-s grace period, is answered 200, nothing counted as slow."""
    body = PUSH[:2000]
    async with _server(HttpLimits(rate_grace=1.0)) as server:
        head = b"POST /push/r HTTP/1.1\r\nHost: gw\r\nContent-Length: %d\r\nConnection: close\r\n\r\n" % len(body)
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(head)
        for i in range(0, len(body), 100):
            writer.write(body[i : i + 100])
            await writer.drain()
            await asyncio.sleep(0.1)
        async with asyncio.timeout(10):
            reply = await reader.read()
        writer.close()
        assert reply.startswith(b"HTTP/1.1 200 "), reply[:200]
        assert server.stats()["slow"] == 0
