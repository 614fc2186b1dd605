"""Fuzzing the MQTT connector's inbound path (hypothesis): payloads and topics of every kind, batch by batch.

Each example is a read batch handed to the connector exactly as its client hands one over, on the
gateway's own event loop (the gateway runs in a thread: hypothesis drives examples synchronously),
with a real broker connection behind it. Whatever the batch holds (JSON with NaN, Infinity, huge
numbers, deep nesting; bytes that are no text; payloads past ``max_payload``; robot ids that are no
key segment), nothing escapes the connector, nothing it counts as its own failure (``internal``)
happens, every matched message is received and then counted (on the bus, unchanged or rejected),
and what reaches the bus validates against our schema.

Below the connector, the client's own parser gets packet streams on a real socket from a scripted peer:
topics of any bytes (most not UTF-8), payloads past ``max_packet``, QoS 0, 1 and 2 (the whole handshake),
cut at any bytes.
``FLEETMESH_FUZZ=slow`` (or ``--hypothesis-profile=slow``): 10,000 examples each.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import queue
import socket
import threading
import time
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
from fleetmesh.gateway.testing import GatewayThread, LoopThread, Published, hostile_json, wait_until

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


json_values = hostile_json(max_leaves=12)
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
    # lone surrogates: valid JSON escapes ("\ud800"), or their raw bytes, but no text (hostile_json has none)
    st.builds(
        lambda t, raw: json.dumps({"batt": 0.5, "v": t, "id": t, t: 1}, ensure_ascii=not raw).encode(
            "utf-8", "surrogatepass"
        ),
        st.text(st.characters(categories=["Cs"]), min_size=1, max_size=3),
        st.booleans(),
    ),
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
    st.sampled_from([0, 1, 2]),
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
@example(batch=[Incoming("fz/r1/json", b'{"batt": 0.5, "v": "\\ud800"}', 0, False)])  # was counted internal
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
    too_large = counters.rejected["too_large"]
    harness.feed(batch)  # raises here if anything escaped the connector
    matched = [m for m in batch if any(topic_matches_sub(f, m.topic) for f in FILTERS)]
    assert counters.rejected["internal"] == 0, counters.last_error
    assert counters.received - before[0] == len(matched)
    # at any QoS, a payload dropped unread (oversize) or read but too long is rejected as too large, and counted
    big = [m for m in matched if m.oversize or len(m.payload) > MAX_PAYLOAD]
    assert counters.rejected["too_large"] - too_large == len(big), counters.last_error
    outcomes = counters.normalized + counters.unchanged + sum(counters.rejected.values()) - before[1]
    assert outcomes >= len(matched), counters.as_dict()
    harness.published.assert_valid()


# --------------------------------------------------------------------------- the wire, below the connector

MAX_PACKET = 2000


class Wire:
    """One long connection from a scripted peer (a real socket) to the event-loop client, fed packet
    streams by the test, cut where the test says; the client's deliveries and the peer's view of the
    acknowledgements (PUBACK; PUBREC, answered with PUBREL, then PUBCOMP) are recorded."""

    def __init__(self) -> None:
        self.peer = ScriptedPeer()
        self.outbox: queue.Queue[list[list[bytes]] | None] = queue.Queue()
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

    def _script(self, conn: socket.socket) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def send() -> None:
            while (runs := self.outbox.get()) is not None:
                for run in runs:
                    with self.peer.lock:  # the peer's PUBRELs go between packets, never inside one
                        for chunk in run:
                            conn.sendall(chunk)
                            time.sleep(0.0005)  # so that the client's reads end where the chunks do (mostly)

        threading.Thread(target=send, daemon=True).start()

    def send(self, packets: list[bytes], cuts: list[int], sync: int, acks: dict[int, int]) -> list[Incoming]:
        """Send ``packets`` then a sync message, their bytes cut at the offsets ``cuts``; wait for the sync and
        until the peer has ``acks[kind]`` acknowledgements of each kind; returns what the client delivered."""
        start = len(self.got)
        packets = [*packets, publish_packet(b"sync", str(sync).encode())]
        data = b"".join(packets)
        bounds = list(itertools.accumulate(len(p) for p in packets))
        ends = sorted({c % len(data) for c in cuts} | set(bounds))
        chunks = [(b, data[a:b]) for a, b in zip([0, *ends], ends, strict=False) if b > a]
        runs: list[list[bytes]] = [[]]  # chunks grouped into runs of whole packets
        for end, chunk in chunks:
            runs[-1].append(chunk)
            if end in bounds:
                runs.append([])
        self.outbox.put(runs)

        def done() -> bool:
            synced = any(m.topic == "sync" and m.payload == str(sync).encode() for m in self.got[start:])
            return synced and all(len(self.peer.pubacks(kind)) >= n for kind, n in acks.items())

        async def waited() -> None:
            await wait_until(done, interval=0.001, message=f"sync {sync} and the acknowledgements")

        self.thread.run(waited())
        return [m for m in self.got[start:] if m.topic != "sync"]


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
    st.sampled_from([0, 1, 2]),
    st.booleans(),
    st.integers(1, 8) | st.integers(1, 0xFFFF),  # few ids: the next stream reuses them
).filter(lambda p: p[0] or p[2] < 2)
"""(topic, payload, qos, retain, packet id). Not an empty topic at QoS 2: paho, which reads QoS 2 packets,
takes it for the protocol error it is and closes the connection (the client's own reader delivers it)."""
_syncs = iter(range(10**9))
PUBACK, PUBREC, PUBCOMP = 4, 5, 7


def _utf8(raw: bytes) -> str | None:
    try:
        return raw.decode()
    except UnicodeDecodeError:
        return None


def _expected(stream: list[tuple[bytes, bytes, int, bool, int]], qos: set[int]) -> list[tuple[Any, ...]]:
    """(topic, payload, qos, retain, oversize) of what the client must deliver of ``stream`` at ``qos``, in order:
    an oversized message as its size only, none whose topic is not UTF-8."""
    out = []
    for topic, payload, q, retain, _mid in stream:
        name = _utf8(topic)
        if name is None or q not in qos:
            continue
        big = len(publish_packet(topic, payload, mid=1 if q else None)) > MAX_PACKET
        out.append((name, b"" if big else payload, q, retain, len(payload) if big else 0))
    return out


@example(  # an oversized QoS 2 message cut inside its fixed header, its topic, its packet id and its payload
    stream=[(b"t/big", b"p" * (MAX_PACKET + 10), 2, False, 3), (b"t/after", b"ok", 2, True, 4)], cuts=[1, 2, 6, 11, 500]
)
@given(
    stream=st.lists(packets, max_size=12, unique_by=lambda p: p[4]),  # (ids in flight at once are distinct)
    cuts=st.lists(st.integers(0, 30_000), max_size=10),
)
def test_fuzzed_publish_packets_arrive_whole_or_dropped_and_all_acknowledged(
    wire: Wire, stream: list[tuple[bytes, bytes, int, bool, int]], cuts: list[int]
) -> None:
    """Any topic bytes (most not UTF-8), any payload (some past ``max_packet``), QoS 0, 1 and 2, in one stream
    cut at any bytes: each message arrives intact and in order, oversized ones as their size only (which the
    connector rejects and counts), a topic that is not UTF-8 is dropped; every QoS 1 message is acknowledged,
    every QoS 2 one goes through its whole handshake (PUBREC, PUBREL, PUBCOMP), oversized or dropped alike;
    the connection never drops."""
    sent = [publish_packet(t, p, retain=r, mid=mid if q else None, qos=q) for t, p, q, r, mid in stream]
    mids = {q: sorted(mid for _t, _p, qq, _r, mid in stream if qq == q) for q in (1, 2)}
    before = {kind: len(wire.peer.pubacks(kind)) for kind in (PUBACK, PUBREC, PUBCOMP)}
    acks = {PUBACK: len(mids[1]), PUBREC: len(mids[2]), PUBCOMP: len(mids[2])}
    got = wire.send(sent, cuts, next(_syncs), {kind: before[kind] + n for kind, n in acks.items()})
    delivered = [(m.topic, m.payload, m.qos, m.retain, m.oversize) for m in got]
    # QoS 2 messages are delivered on PUBREL, a round trip later: in order among themselves
    assert [m for m in delivered if m[2] < 2] == _expected(stream, {0, 1})
    assert [m for m in delivered if m[2] == 2] == _expected(stream, {2})
    assert sorted(wire.peer.pubacks(PUBACK)[before[PUBACK] :]) == mids[1]
    assert sorted(wire.peer.pubacks(PUBREC)[before[PUBREC] :]) == mids[2]
    assert sorted(wire.peer.pubacks(PUBCOMP)[before[PUBCOMP] :]) == mids[2]
    assert wire.client._oversize_mids == {}  # no QoS 2 message left marked (a later one with its id would be)
    assert wire.client.connects == 1
