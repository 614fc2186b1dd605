"""Property-based fuzzing of the REST connector's inbound paths through real HTTP: polled answers and pushed
bodies (random JSON, near-miss robot documents, bytes, non-UTF-8, huge, deep). Each input either becomes
states that validate against our own schema on the bus, or is one counted rejection or failure; nothing
raises out of the connector.

The default suite runs the active Hypothesis profile's sample; ``--hypothesis-profile=slow`` runs 10,000
inputs per path (the profile is registered in this folder's conftest when the root one does not)."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest
import requests
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from fleetmesh.connectors.rest.poller import EndpointPoller
from fleetmesh.gateway.testing import hostile_json, hostile_scalars, running_gateway, wait_until
from fleetmesh.schemas import RobotState, Telemetry

from .test_push import TOKEN, push_yaml

MAX = 65536

scalars = hostile_scalars()
json_values = hostile_json(scalars)
# near-misses of the example's MiR status document: the right keys, any values
robot_docs = st.fixed_dictionaries(
    {
        "position": st.one_of(json_values, st.fixed_dictionaries({"x": scalars, "y": scalars, "orientation": scalars})),
        "battery_percentage": scalars,
        "state_id": st.one_of(st.sampled_from([3, 4, 5, 8, 10, 12]), scalars),
    },
    optional={
        "errors": st.one_of(
            json_values,
            st.lists(st.fixed_dictionaries({"code": scalars, "description": scalars, "module": scalars}), max_size=3),
        ),
        "velocity": json_values,
        "battery_time_remaining": scalars,
        "mission_queue_id": scalars,
        "state_text": scalars,
    },
)


def _dumps(doc: Any) -> bytes:
    return json.dumps(doc, allow_nan=True).encode()


bodies = st.one_of(
    robot_docs.map(_dumps),
    json_values.map(_dumps),
    st.binary(max_size=200),
    st.binary(min_size=1, max_size=50).map(lambda b: b'{"position": "' + b + b'\xff"}'),  # not UTF-8
    st.integers(min_value=1, max_value=5000).map(lambda n: b"[" * n + b"]" * n),  # deep
    st.integers(min_value=1, max_value=3000).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
    st.sampled_from([MAX - 10, MAX + 1, 4 * MAX]).map(lambda n: b'"' + b"x" * n + b'"'),  # huge
    st.sampled_from([b"NaN", b"[1e999]", b'{"position": {"x": -Infinity}}', b"\xef\xbb\xbf{}", b"", b"  "]),
)

FUZZ = settings(deadline=None, database=None, suppress_health_check=list(HealthCheck))


class Published:
    """Every message the connector publishes, checked against our schema as it goes out."""

    def __init__(self) -> None:
        self.count = 0
        self.invalid: list[str] = []

    def __call__(self, key: str, model: BaseModel, data: bytes) -> None:
        self.count += 1
        kind = RobotState if key.endswith("/state") else Telemetry if "/telemetry/" in key else None
        if kind is None:
            return
        try:
            kind.model_validate_json(data)
        except ValueError as exc:
            self.invalid.append(f"{key}: {data[:200]!r}: {exc}")


def _outcomes(c: Any, failures: bool = True) -> int:
    return sum(c.rejected.values()) + (sum(c.failures.values()) if failures else 0)


@pytest.fixture
def robot() -> Iterator[tuple[int, list[bytes]]]:
    """A real HTTP robot whose answer is ``body[0]``."""
    body = [b"{}"]

    class Robot(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        disable_nagle_algorithm = True  # head and body leave at once, not 40 ms apart

        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body[0])))
            self.end_headers()
            self.wfile.write(body[0])

        def log_message(self, *args: Any) -> None:
            pass

    class Server(ThreadingHTTPServer):
        daemon_threads = True

        def handle_error(self, request: Any, client_address: Any) -> None:
            pass  # the client dropping a huge answer half-way is expected

    server = Server(("127.0.0.1", 0), Robot)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_port, body
    server.shutdown()
    server.server_close()


@pytest.mark.timeout(3600)  # the slow profile's 10,000 polls
async def test_polled_answers_become_valid_states_or_counted_rejections(robot, gw_yaml):
    port, body = robot
    text = gw_yaml(
        port,
        robots=[{"id": "fz-1", "base_url": f"http://127.0.0.1:{port}/r"}],
        period=3600,
        max_response=MAX,
        offline_after=1_000_000_000,
    )
    async with running_gateway(text) as gw:
        connector = gw.connectors[0]
        await wait_until(lambda: "fz-1" in connector.links, message="robot linked")
        published = Published()
        gw.contexts[connector.name].on_publish.append(published)
        poller = EndpointPoller(connector.links["fz-1"], connector.endpoints[0])
        counters = gw.stats.robots["mir/fz-1"]
        loop = asyncio.get_running_loop()
        tried: list[int] = []

        @FUZZ
        @given(bodies)
        def poll(answer: bytes) -> None:
            tried.append(len(answer))
            body[0] = answer
            before, outcomes, sent = counters.received, _outcomes(counters), published.count
            ok = asyncio.run_coroutine_threadsafe(poller.poll_once(), loop).result(30)
            if ok:
                assert published.count > sent or counters.unchanged, "a good answer published nothing"
            else:
                assert _outcomes(counters) == outcomes + 1, counters.as_dict()
            assert counters.received <= before + 1
            assert not published.invalid, published.invalid[:3]

        await asyncio.to_thread(poll)
        print(f"{len(tried)} polled answers, up to {max(tried)} bytes")
        assert gw.stats.connectors[connector.name].restarts == 0


@pytest.mark.timeout(3600)
async def test_pushed_bodies_become_valid_states_or_counted_rejections(example, monkeypatch):
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    from fleetmesh.gateway.testing import free_port

    port = free_port()
    async with running_gateway(push_yaml(example, port, max_body=MAX, stale_after=3600)) as gw:
        connector = gw.connectors[0]
        await wait_until(lambda: connector.push_port, message="push endpoint")
        published = Published()
        gw.contexts[connector.name].on_publish.append(published)
        conn_counters = gw.stats.connectors[connector.name]
        url = f"http://127.0.0.1:{port}/push/mir-1"
        session = requests.Session()
        session.headers["Authorization"] = f"Bearer {TOKEN}"
        tried: list[int] = []

        @FUZZ
        @given(bodies)
        def push(doc: bytes) -> None:
            tried.append(len(doc))
            outcomes, sent = _outcomes(conn_counters, failures=False), published.count
            r = session.post(url, data=doc, timeout=30)
            if r.status_code == 204:
                assert published.count > sent or conn_counters.unchanged, "a taken push published nothing"
            else:
                assert r.status_code in (400, 413, 422), (r.status_code, r.text[:200])
                assert "error" in r.json()
                if r.status_code != 413:  # refused before reading: counted by the HTTP server, not the robot
                    assert _outcomes(conn_counters, failures=False) == outcomes + 1, conn_counters.as_dict()
            assert not published.invalid, published.invalid[:3]

        try:
            await asyncio.to_thread(push)
        finally:
            session.close()
        print(f"{len(tried)} pushed bodies, up to {max(tried)} bytes")
        server = connector.push_server
        assert server is not None and server.stats()["errors"] == 0
        assert gw.stats.connectors[connector.name].restarts == 0
