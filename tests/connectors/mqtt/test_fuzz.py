"""Fuzzing the MQTT connector's inbound path (hypothesis): payloads and topics of every kind, batch by batch.

Each example is a read batch handed to the connector exactly as its client hands one over, on the
gateway's own event loop (the gateway runs in a thread: hypothesis drives examples synchronously),
with a real broker connection behind it. Whatever the batch holds (JSON with NaN, Infinity, huge
numbers, deep nesting; bytes that are no text; payloads past ``max_payload``; robot ids that are no
key segment), nothing escapes the connector, nothing it counts as its own failure (``internal``)
happens, every matched message is received and then counted (on the bus, unchanged or rejected),
and what reaches the bus validates against our schema.

Below the connector, the client's own parser gets packet streams on a real socket from a scripted peer:
topics of any bytes (most not UTF-8), payloads past ``max_packet``, QoS 0 and 1.
``FLEETMESH_FUZZ=slow`` (or ``--hypothesis-profile=slow``): 10,000 examples each.
"""

from __future__ import annotations

import asyncio
import json
import math
import queue
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from paho.mqtt.client import topic_matches_sub

from fleetmesh.connectors.mqtt.address import parse_broker_url
from fleetmesh.connectors.mqtt.broker import start_broker
from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.gateway.backoff import BackoffConfig
from fleetmesh.gateway.infra.counters import Counters
from fleetmesh.gateway.testing import GatewayThread, LoopThread, Published, wait_until

from .conftest import ScriptedPeer, publish_packet

pytestmark = pytest.mark.timeout(1800)  # the slow profile runs 10,000 examples

MAX_PAYLOAD = 4096
FILTERS = ("fz/+/json", "fz/+/text", "ids/json")
CONFIG = """
gateway: {{id: fuzz-mqtt, log_interval: 3600}}
connectors:
  - type: mqtt
    name: dev
    fleet: fz
    broker: {url}
    max_payload: {max_payload}
    subscriptions:
      - topic: fz/+/json
        robot_id: {{topic_level: 1}}
        qos: 1
        state:
          battery.percent: {{path: batt, unit: fraction}}
          pose.x: {{path: x, default: 0}}
          pose.y: {{path: y, default: 0}}
          operational_state: {{path: mode, map: {{RUN: moving, IDLE: idle}}, default: unknown}}
        telemetry: {{t: {{v: {{path: v, default: 0}}}}}}
      - topic: fz/+/text
        format: text
        pattern: 'v=(?P<v>-?[0-9.eE+]+)'
        robot_id: {{topic_level: 1}}
        telemetry: {{t: {{v: {{path: v, type: float}}}}}}
      - topic: ids/json
        robot_id: {{path: id}}
        presence: {{path: online}}
        telemetry: {{t: {{v: value}}}}
"""


class Harness:
    """The gateway in its thread, every bus message it publishes, and its MQTT connector."""

    def __init__(self, gt: GatewayThread):
        gw = self.gw = gt.gateway
        self.gt = gt
        self.connector: Any = gw.contexts["dev"].connector
        self.counters: Counters = gw.stats.connector("dev")
        self.published = Published(gw, "dev")

    def feed(self, batch: list[Incoming]) -> None:
        self.gt.run(self.connector._on_messages, batch)


@pytest.fixture(scope="module")
def harness() -> Iterator[Harness]:
    with start_broker(prefer="mosquitto") as broker:
        gt = GatewayThread(CONFIG.format(url=broker.url, max_payload=MAX_PAYLOAD))
        try:
            h = Harness(gt)
            gt.call(
                wait_until(
                    lambda: h.connector.client is not None and h.connector.client.connected,
                    message="connected to the broker",
                )
            )
            yield h
        finally:
            gt.close()


json_leaves = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=10**30, max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
)
json_values = st.recursive(
    json_leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
odd_floats = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0])
numbers = odd_floats | st.floats(allow_nan=True, allow_infinity=True) | st.floats(-1e3, 1e3) | json_values
documents = st.fixed_dictionaries(
    {"batt": st.floats(0, 1)},
    optional={
        "x": numbers,
        "y": numbers,
        "mode": st.sampled_from(["RUN", "IDLE", "FLY"]) | json_values,
        "v": numbers,
        "id": st.sampled_from(["r1", "r2"]) | st.text(max_size=12) | json_values,
        "online": st.sampled_from(["online", "offline", "maybe"]) | json_values,
        "value": numbers,
    },
) | st.fixed_dictionaries({}, optional={"batt": numbers, "x": numbers, "v": numbers, "id": json_values})
payloads = st.one_of(
    documents.map(lambda d: json.dumps(d, allow_nan=True).encode()),
    json_values.map(lambda v: json.dumps(v, allow_nan=True).encode()),
    st.binary(max_size=300),
    st.text(max_size=200).map(str.encode),
    st.text(max_size=60).map(lambda t: f"v={t}".encode("utf-8", "surrogatepass")),
    st.integers(900, 5000).map(lambda n: b"[" * n + b"]" * n),
    st.integers(900, 3000).map(lambda n: b'{"v":' * n + b"1" + b"}" * n),
    st.integers(1, 4000).map(lambda n: b"9" * n),
    st.sampled_from([b"NaN", b"Infinity", b"-Infinity", b'{"batt": NaN, "v": 1e999}', b"x" * (MAX_PAYLOAD + 1)]),
)
segments = st.sampled_from(["r1", "r2", "r 3", "", "+", "#", "a" * 300, "ü", "*", "$x"]) | st.text(max_size=12)
topics = st.one_of(
    st.builds(lambda s, kind: f"fz/{s}/{kind}", segments, st.sampled_from(["json", "text"])),
    st.just("ids/json"),
    st.text(max_size=30),
)
chaos = st.builds(
    lambda topic, payload, qos, retain, oversize: Incoming(
        topic,
        b"" if oversize else payload,
        qos,
        retain,
        oversize=MAX_PAYLOAD + oversize if oversize else 0,
        mid=7 if qos else 0,
    ),
    topics,
    payloads,
    st.sampled_from([0, 1]),
    st.booleans(),
    st.sampled_from([0, 0, 0, 1, 10**7]),
)
well_formed = st.one_of(  # what a real device sends, with odd values: most of them must get through
    st.builds(
        lambda r, d: Incoming(f"fz/{r}/json", json.dumps(d, allow_nan=True).encode(), 1, False, mid=9),
        st.sampled_from(["r1", "r2"]),
        documents,
    ),
    st.builds(
        lambda r, v: Incoming(f"fz/{r}/text", f"v={v}".encode(), 0, False),
        st.sampled_from(["r1", "r2"]),
        numbers.map(lambda x: json.dumps(x, allow_nan=True)) | st.integers(300, 400).map(lambda n: "9" * n),
    ),
    st.builds(lambda d: Incoming("ids/json", json.dumps(d, allow_nan=True).encode(), 0, False), documents),
)
messages = well_formed | chaos


@example(batch=[Incoming("fz/r1/json", b'{"x": NaN, "y": Infinity, "batt": 0.5, "v": NaN}', 1, False, mid=1)])
@example(
    batch=[
        Incoming("fz/r1/json", b'{"x": 1e999, "batt": 0.5}', 0, False),
        Incoming("fz/r1/text", b"v=1e999", 0, False),
        Incoming("fz/r1/json", b"[" * 3000, 1, False, mid=2),
    ]
)
@given(batch=st.lists(messages, min_size=1, max_size=6))
def test_fuzzed_batches_reach_the_bus_valid_or_are_counted(harness: Harness, batch: list[Incoming]) -> None:
    counters = harness.counters
    before = (counters.received, counters.normalized + counters.unchanged + sum(counters.rejected.values()))
    harness.feed(batch)  # raises here if anything escaped the connector
    matched = sum(any(topic_matches_sub(f, m.topic) for f in FILTERS) for m in batch)
    assert counters.rejected["internal"] == 0, counters.last_error
    assert counters.received - before[0] == matched
    outcomes = counters.normalized + counters.unchanged + sum(counters.rejected.values()) - before[1]
    assert outcomes >= matched, counters.as_dict()
    harness.published.assert_valid()


# --------------------------------------------------------------------------- the wire, below the connector

MAX_PACKET = 2000


class Wire:
    """One long connection from a scripted peer (a real socket) to the event-loop client, fed packet
    streams by the test; the client's deliveries and the peer's PUBACKs are recorded."""

    def __init__(self) -> None:
        self.peer = ScriptedPeer()
        self.outbox: queue.Queue[bytes | None] = queue.Queue()
        self.peer.scripts.append(self._script)
        self.got: list[Incoming] = []
        self.thread = LoopThread()
        self.client = MQTTClient(
            ClientSettings(
                parse_broker_url(self.peer.url),
                "fuzz-wire",
                max_packet=MAX_PACKET,
                backoff=BackoffConfig(initial=0.05, maximum=0.2, jitter=0),
            ),
            self.got.extend,
        )
        self.client.subscribe("#", 1)

    def _script(self, conn: Any) -> None:
        def send() -> None:
            while (data := self.outbox.get()) is not None:
                conn.sendall(data)

        threading.Thread(target=send, daemon=True).start()

    def send(self, data: bytes, sync: int) -> list[Incoming]:
        """Send ``data`` then a sync message; returns what the client delivered before the sync."""
        start = len(self.got)
        self.outbox.put(data + publish_packet(b"sync", str(sync).encode()))

        async def synced() -> None:
            await wait_until(
                lambda: self.got and self.got[-1].topic == "sync" and self.got[-1].payload == str(sync).encode(),
                timeout=10,
                interval=0.001,
                message=f"sync {sync}",
            )

        self.thread.run(synced())
        return self.got[start:-1]


@pytest.fixture(scope="module")
def wire() -> Iterator[Wire]:
    w = Wire()
    with w.thread:
        task = asyncio.run_coroutine_threadsafe(w.client.run(), w.thread.loop)

        async def connected() -> None:
            await wait_until(lambda: w.client.connected, message="connected")

        w.thread.run(connected())
        try:
            yield w
        finally:
            w.outbox.put(None)
            task.cancel()
            w.thread.run(w.client.close())
            w.peer.close()


packets = st.tuples(
    st.binary(max_size=24) | st.text(max_size=24).map(lambda t: t.encode("utf-8", "surrogatepass")),
    st.binary(max_size=200) | st.integers(MAX_PACKET - 40, MAX_PACKET + 300).map(lambda n: b"p" * n),
    st.sampled_from([0, 1]),
    st.booleans(),
    st.integers(1, 0xFFFF),
)
_syncs = iter(range(10**9))


def _utf8(raw: bytes) -> str | None:
    try:
        return raw.decode()
    except UnicodeDecodeError:
        return None


@given(stream=st.lists(packets, max_size=12))
def test_fuzzed_publish_packets_arrive_whole_or_dropped_and_all_acknowledged(
    wire: Wire, stream: list[tuple[bytes, bytes, int, bool, int]]
) -> None:
    """Any topic bytes (most not UTF-8), any payload (some past ``max_packet``), QoS 0 and 1, in one
    stream: each message arrives intact and in order, oversized ones as their size only, a topic that is
    not UTF-8 is dropped; every QoS 1 message is acknowledged; the connection never drops."""
    data = b"".join(publish_packet(t, p, retain=r, mid=mid if q else None) for t, p, q, r, mid in stream)
    acks_before = len(wire.peer.pubacks())
    got = wire.send(data, next(_syncs))
    expected = []
    for topic, payload, qos, retain, _mid in stream:
        name = _utf8(topic)
        if name is None:
            continue
        size = len(publish_packet(topic, payload, mid=1 if qos else None))
        big = size > MAX_PACKET
        expected.append((name, b"" if big else payload, qos, retain, len(payload) if big else 0))
    assert [(m.topic, m.payload, m.qos, m.retain, m.oversize) for m in got] == expected
    mids = sorted(mid for _t, _p, q, _r, mid in stream if q)

    async def acked() -> None:
        await wait_until(
            lambda: len(wire.peer.pubacks()) >= acks_before + len(mids),
            timeout=10,
            interval=0.001,
            message="the PUBACKs",
        )

    wire.thread.run(acked())
    assert sorted(wire.peer.pubacks()[acks_before:]) == mids
    assert wire.client.connects == 1
