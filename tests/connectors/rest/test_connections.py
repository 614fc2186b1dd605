"""Many idle or slow connections at the push endpoint: real pushes still get in, and the log stays small."""

from __future__ import annotations

import contextlib
import resource
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import requests
import yaml

from fleetmesh.gateway.testing import free_port

from .test_malformed import GOOD
from .test_push import TOKEN, push_yaml
from .test_slow_clients import Trickle

FD_LIMIT = 512
IDLE = 700


def _limit_fds() -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (FD_LIMIT, FD_LIMIT))


@contextlib.contextmanager
def gateway_process(tmp_path: Path, text: str, port: int, limit_fds: bool = False) -> Iterator[Path]:
    """A gateway in its own process (its own descriptor limit) from ``text``, its push endpoint on ``port``
    listening; yields the log file, stops it at the end."""
    doc = yaml.safe_load(text)
    doc["bus"] = {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    config = tmp_path / "gw.yaml"
    config.write_text(yaml.safe_dump(doc))
    log = tmp_path / "gw.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleetmesh.gateway.cli", "run", str(config)],
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=_limit_fds if limit_fds else None,
        )
    try:
        _wait_listening(port, proc, log)
        yield log
        assert proc.poll() is None, "the gateway died"
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def push(port: int, timeout: float) -> requests.Response:
    """mir-1's push of a good state, on a connection of its own."""
    return requests.post(
        f"http://127.0.0.1:{port}/push/mir-1",
        data=GOOD,
        timeout=timeout,
        headers={"Authorization": f"Bearer {TOKEN}", "Connection": "close"},
    )


def _wait_listening(port: int, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()[-2000:]
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError("the push endpoint never listened")


def test_idle_connections_past_the_fd_limit_do_not_starve_pushes(example, tmp_path, monkeypatch):
    """A gateway under a 512-descriptor limit, 700 connections that never send a byte: every push goes through,
    and the accept errors are a few lines, not one per attempt."""
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    idle: list[socket.socket] = []
    with gateway_process(tmp_path, push_yaml(example, port), port, limit_fds=True) as log:
        try:
            for _ in range(IDLE):
                s = socket.socket()
                s.setblocking(False)
                s.connect_ex(("127.0.0.1", port))
                idle.append(s)
            time.sleep(1.0)  # let the gateway take them in
            codes: list[int | str] = []
            for _ in range(18):
                try:
                    codes.append(push(port, timeout=3).status_code)
                except requests.RequestException as exc:
                    codes.append(type(exc).__name__)
        finally:
            for s in idle:
                s.close()
    text = log.read_text(errors="replace")
    assert codes == [204] * 18, codes
    assert text.count("Too many open files") <= 5, text[-3000:]
    assert len(text) < 20_000, f"{len(text)} bytes of log"


@pytest.mark.parametrize("slow", ["head", "body"])
def test_slow_clients_are_cut_off_and_pushes_go_on(example, tmp_path, monkeypatch, slow):
    """Clients that dribble a head or a body never finish: cut off with 408 after the configured time."""
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    # every client here is on 127.0.0.1: the per-client cap is the whole cap
    limits = {
        "max_connections": 8,
        "max_connections_per_client": 8,
        "header_timeout": 0.5,
        "body_timeout": 0.5,
        "idle_timeout": 1.0,
    }
    with gateway_process(tmp_path, push_yaml(example, port, limits=limits), port):
        start = b"POST /push/mir-1 HTTP/1.1\r\nHost: gw\r\n"
        if slow == "body":
            start += f"Authorization: Bearer {TOKEN}\r\nContent-Length: {len(GOOD)}\r\n\r\n".encode()
        dribblers = []
        # heads: twice the cap (the newest evict the oldest still in their heads); bodies: under the cap (a
        # connection sending its body is busy with a request, not one to evict)
        for _ in range(16 if slow == "head" else 4):
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(start[:-2] if slow == "head" else start)
            dribblers.append(s)
        replies = []
        for s in dribblers[-4:]:  # each sends a byte now and then, never the whole request
            got = b""
            try:
                for _ in range(40):
                    s.sendall(b"x" if slow == "body" else b"X-Slow: 1\r\n")
                    time.sleep(0.1)
                    s.settimeout(0.01)
                    try:
                        chunk = s.recv(4096)
                    except TimeoutError:
                        continue
                    got += chunk
                    if not chunk or b"\r\n\r\n" in got:
                        break
            except OSError:
                pass
            replies.append(got)
        r = requests.post(
            f"http://127.0.0.1:{port}/push/mir-1", data=GOOD, timeout=5, headers={"Authorization": f"Bearer {TOKEN}"}
        )
        assert r.status_code == 204
        for s in dribblers:
            s.close()
    assert all(g.startswith(b"HTTP/1.1 408 ") for g in replies), replies
    assert b"not complete within 0.5 s" in replies[0]


def test_trickled_bodies_from_many_addresses_are_cut_off_under_the_configured_rate(example, tmp_path, monkeypatch):
    """The push endpoint's ``limits:`` from the YAML: four addresses hold its four slots with heads and trickled
    bodies; under ``min_rate`` past ``rate_grace`` each is answered 408 and closed, and a robot's push, retried
    as robots do, is taken while the attackers keep going."""
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    limits = {"max_connections": 4, "body_timeout": 60, "min_rate": 100, "rate_grace": 0.5}
    head = f"POST /push/mir-1 HTTP/1.1\r\nHost: gw\r\nAuthorization: Bearer {TOKEN}\r\nContent-Length: 5000\r\n\r\n"
    with gateway_process(tmp_path, push_yaml(example, port, limits=limits), port):
        attacks = [Trickle(port, f"127.0.0.{2 + i}", head.encode(), b"x", 1) for i in range(4)]
        try:
            deadline = time.monotonic() + 30  # against a hang only
            while True:
                assert time.monotonic() < deadline, "the push never got in"
                try:
                    r = push(port, timeout=5)
                    break
                except requests.ConnectionError:
                    time.sleep(0.1)
            assert r.status_code == 204
            while not all(a.closed[0] for a in attacks):
                assert time.monotonic() < deadline, "an attacker was never cut off"
                time.sleep(0.1)
        finally:
            for a in attacks:
                a.stop()
    answered = [a.replies[0] for a in attacks if a.replies[0]]
    assert answered and all(b"408 " in g and b"body slower than 100 B/s" in g for g in answered), answered
