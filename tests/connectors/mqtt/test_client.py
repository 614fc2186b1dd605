"""The event-loop MQTT client: what it reads off the stream, from real brokers and from a scripted peer.

The client decodes MQTT 3.1.1 QoS 0 PUBLISH packets itself and hands every
other packet to paho whole. Against a real broker these tests check that
every size, flag and QoS arrives intact and in order, on both protocols;
against a scripted peer on a real socket they check what no broker sends:
packets split at every byte, a topic that is not UTF-8, a malformed length,
the stream ending inside a packet.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
import threading
import time
from collections.abc import AsyncIterator

import pytest

from fleetmesh.connectors.mqtt.address import parse_broker_url
from fleetmesh.connectors.mqtt.broker import Broker
from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.gateway.backoff import BackoffConfig
from fleetmesh.gateway.testing import wait_until

from .conftest import MQTT5_BROKERS, Publisher, ScriptedPeer, broker_protocols, publish_packet

FAST = BackoffConfig(initial=0.05, maximum=0.2, jitter=0)


class Received:
    """Every batch the client delivered, and every connection change."""

    def __init__(self) -> None:
        self.messages: list[Incoming] = []
        self.batches = 0
        self.changes: list[bool] = []

    def on_messages(self, batch: list[Incoming]) -> None:
        self.batches += 1
        self.messages.extend(batch)

    def on_connection(self, up: bool, reason: str) -> None:
        self.changes.append(up)


@contextlib.asynccontextmanager
async def running_client(
    url: str,
    protocol: str = "3.1.1",
    filters: tuple[str, ...] = ("t/#",),
    qos: int = 1,
    max_packet: int | None = None,
    keepalive: int = 30,
) -> AsyncIterator[tuple[MQTTClient, Received]]:
    got = Received()
    client = MQTTClient(
        ClientSettings(
            parse_broker_url(url),
            "reader-test",
            protocol=protocol,
            backoff=FAST,
            connect_timeout=3.0,
            max_packet=max_packet,
            keepalive=keepalive,
        ),
        got.on_messages,
        got.on_connection,
    )
    for f in filters:
        client.subscribe(f, qos)
    task = asyncio.create_task(client.run())
    try:
        await wait_until(lambda: client.connected, message="connected")
        yield client, got
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.close()


SIZES = [0, 1, 2, 126, 127, 128, 16_383, 16_384, 70_000, 200_000]


@pytest.mark.parametrize(("broker_kind", "protocol"), broker_protocols())
async def test_every_size_qos_and_flag_arrives_intact_and_in_order(broker: Broker, protocol: str) -> None:
    sent: list[tuple[str, bytes, int]] = []
    async with running_client(broker.url, protocol) as (_, got):
        pub = Publisher(broker)
        await asyncio.sleep(0.2)  # the subscription is in place
        try:
            for i, size in enumerate(SIZES * 2):
                qos = i % 2  # interleaved; each QoS 1 publish is acknowledged before the next: one order
                payload = bytes((i + k) % 256 for k in range(size))
                topic = "t/ünï/çødé" if i % 3 == 0 else f"t/{i}"
                pub.publish(topic, payload, qos=qos)
                sent.append((topic, payload, qos))
            await wait_until(lambda: len(got.messages) >= len(sent), message="every message")
        finally:
            pub.close()
    assert [(m.topic, m.payload) for m in got.messages] == [(t, p) for t, p, _ in sent]
    if broker.kind == "amqtt":  # amqtt delivers at the subscription's QoS, not min(publish, subscription)
        assert all(m.qos >= q for m, (_, _, q) in zip(got.messages, sent, strict=True))
    else:
        assert [m.qos for m in got.messages] == [q for _, _, q in sent]
    assert not any(m.retain for m in got.messages)


async def test_retained_messages_carry_the_flag(broker: Broker) -> None:
    pub = Publisher(broker)
    try:
        pub.publish("t/kept", b"old", qos=1, retain=True)
        async with running_client(broker.url, qos=0) as (_, got):
            await wait_until(lambda: got.messages, message="the retained message")
            pub.publish("t/live", b"new", qos=0)
            await wait_until(lambda: len(got.messages) == 2, message="the live message")
    finally:
        pub.close()
    assert [(m.topic, m.payload, m.retain) for m in got.messages] == [
        ("t/kept", b"old", True),
        ("t/live", b"new", False),
    ]


async def test_a_burst_is_delivered_in_batches(broker: Broker) -> None:
    async with running_client(broker.url, qos=0) as (_, got):
        pub = Publisher(broker)
        await asyncio.sleep(0.2)
        try:
            for i in range(3000):
                pub.client.publish("t/burst", str(i), 0)
            await wait_until(lambda: len(got.messages) == 3000, message="the burst")
        finally:
            pub.close()
    assert [m.payload for m in got.messages] == [str(i).encode() for i in range(3000)]
    assert got.batches < 3000


async def test_packets_split_at_every_byte_are_reassembled(peer: ScriptedPeer) -> None:
    stream = b"".join(publish_packet(f"t/{i}".encode(), bytes([i]) * (i * 40), retain=i == 2) for i in range(6))

    def dribble(conn: socket.socket) -> None:
        for k in range(len(stream)):
            conn.sendall(stream[k : k + 1])
            if k % 7 == 0:
                threading.Event().wait(0.001)

    peer.scripts.append(dribble)
    async with running_client(peer.url, qos=0) as (_, got):
        await wait_until(lambda: len(got.messages) == 6, message="six messages")
    assert [(m.topic, m.payload, m.retain) for m in got.messages] == [
        (f"t/{i}", bytes([i]) * (i * 40), i == 2) for i in range(6)
    ]


async def test_a_topic_that_is_not_utf8_is_dropped_and_logged(
    peer: ScriptedPeer, caplog: pytest.LogCaptureFixture
) -> None:
    peer.scripts.append(
        lambda conn: conn.sendall(publish_packet(b"t/\xff\xfe", b"bad") + publish_packet(b"t/ok", b"good"))
    )
    with caplog.at_level(logging.WARNING):
        async with running_client(peer.url, qos=0) as (_, got):
            await wait_until(lambda: got.messages, message="the good message")
            await asyncio.sleep(0.1)
    assert [(m.topic, m.payload) for m in got.messages] == [("t/ok", b"good")]
    assert "not UTF-8" in caplog.text


@pytest.mark.parametrize("max_packet", [None, 50])
@pytest.mark.parametrize("ending", ["cut inside a packet", "malformed length"])
async def test_a_broken_stream_loses_the_connection_and_it_comes_back(
    peer: ScriptedPeer, ending: str, max_packet: int | None
) -> None:
    whole = publish_packet(b"t/a", b"before")
    if ending == "cut inside a packet":
        tail = publish_packet(b"t/b", b"x" * 500)[:100]
    else:
        tail = b"\x30\xff\xff\xff\xff\xff" + b"j" * 100

    def script(conn: socket.socket) -> None:
        conn.sendall(whole + tail)
        if ending == "cut inside a packet":
            conn.shutdown(socket.SHUT_WR)

    peer.scripts.append(script)
    peer.scripts.append(lambda conn: conn.sendall(publish_packet(b"t/c", b"after")))
    async with running_client(peer.url, qos=0, max_packet=max_packet) as (client, got):
        # (with a 50-byte max_packet, the cut 500-byte message is reported as oversized: left out here)
        await wait_until(
            lambda: [m.payload for m in got.messages if not m.oversize] == [b"before", b"after"],
            timeout=60,
            message="the message before the break and the one after the reconnect",
        )
        assert got.changes[:3] == [True, False, True]
        assert client.connects == 2 and peer.connections == 2


@pytest.mark.brokers(*MQTT5_BROKERS)
async def test_mqtt5_properties_arrive_and_order_holds(broker: Broker) -> None:
    """MQTT 5 messages with properties go through paho's parser, those without through ours: one order."""
    from paho.mqtt.packettypes import PacketTypes
    from paho.mqtt.properties import Properties

    async with running_client(broker.url, "5", qos=0) as (_, got):
        pub = Publisher(broker, protocol="5")
        await asyncio.sleep(0.2)
        try:
            for i in range(6):
                props = None
                if i % 2:
                    props = Properties(PacketTypes.PUBLISH)
                    props.ResponseTopic = f"t/reply/{i}"
                    props.CorrelationData = bytes([i])
                pub.client.publish(f"t/{i}", str(i), 0, properties=props)
            await wait_until(lambda: len(got.messages) == 6, message="six messages")
        finally:
            pub.close()
    assert [m.payload for m in got.messages] == [str(i).encode() for i in range(6)]
    for i, m in enumerate(got.messages):
        assert getattr(m.properties, "ResponseTopic", None) == (f"t/reply/{i}" if i % 2 else None)
        assert getattr(m.properties, "CorrelationData", None) == (bytes([i]) if i % 2 else None)


@pytest.mark.parametrize("qos", [0, 1, 2])
async def test_an_oversized_publish_is_skipped_without_buffering_it(peer: ScriptedPeer, qos: int) -> None:
    """QoS 0, 1 and 2 alike: the payload is dropped as it arrives, its topic and size delivered, and at
    QoS 1 and 2 it is acknowledged (after the batch), or the broker's in-flight window would stall on it."""
    mids = (7, 8) if qos else (None, None)
    big = publish_packet(b"t/big", b"z" * 3_000_000, mid=mids[0], qos=qos)
    stream = big + publish_packet(b"t/after", b"ok", mid=mids[1], qos=qos)
    ack = {1: 4, 2: 7}.get(qos, 4)  # PUBACK, or PUBCOMP once the broker released the message
    peak = [0]

    def trickle(conn: socket.socket) -> None:
        for k in range(0, len(stream), 50_000):
            conn.sendall(stream[k : k + 50_000])
            threading.Event().wait(0.002)

    peer.scripts.append(trickle)
    got = Received()
    client = MQTTClient(
        ClientSettings(parse_broker_url(peer.url), "oversize", backoff=FAST, max_packet=10_000),
        got.on_messages,
        got.on_connection,
    )
    client.subscribe("t/#", qos)
    task = asyncio.create_task(client.run())
    try:

        async def watched() -> bool:
            reader = client._client.socket()
            if reader is not None:
                peak[0] = max(peak[0], len(reader.buf))  # type: ignore[attr-defined]
            return len(got.messages) == 2

        await wait_until(watched, interval=0.001, message="the skipped message and the next one")
        if qos:
            await wait_until(lambda: len(peer.pubacks(ack)) == 2, message="both acknowledged")
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.close()
    skipped, after = got.messages
    assert (skipped.topic, skipped.payload, skipped.oversize, skipped.qos) == ("t/big", b"", 3_000_000, qos)
    assert (after.topic, after.payload, after.oversize) == ("t/after", b"ok", 0)
    assert client.connects == 1  # no reconnect: the stream stayed in step
    assert peak[0] < 200_000  # a few reads' worth, never the 3 MB message
    if qos:
        assert skipped.mid == 7 and peer.pubacks(ack) == [7, 8]


async def test_a_dropped_oversized_qos2_message_leaves_no_mark_on_its_packet_id(peer: ScriptedPeer) -> None:
    """An oversized QoS 2 message whose topic is not UTF-8 is dropped after its handshake; the next QoS 2
    message with the same packet id (free again after the PUBCOMP) arrives whole, not taken for oversized."""

    def script(conn: socket.socket) -> None:
        def send() -> None:
            conn.sendall(publish_packet(b"t/\xff", b"z" * 500, mid=7, qos=2))
            while peer.pubacks(7) != [7]:  # the handshake done: id 7 is free
                threading.Event().wait(0.01)
            conn.sendall(publish_packet(b"t/ok", b"whole", mid=7, qos=2))

        threading.Thread(target=send, daemon=True).start()

    peer.scripts.append(script)
    async with running_client(peer.url, qos=2, max_packet=100) as (client, got):
        await wait_until(lambda: got.messages and peer.pubacks(7) == [7, 7], message="the second message")
    [m] = got.messages
    assert (m.topic, m.payload, m.oversize, m.qos, m.mid) == ("t/ok", b"whole", 0, 2, 7)
    assert client.connects == 1


async def test_a_batch_whose_handler_fails_is_not_acknowledged(
    peer: ScriptedPeer, caplog: pytest.LogCaptureFixture
) -> None:
    """Only what was handed over is acknowledged: a batch its handler raised on is not (the connector
    isolates each message's failure, so this is its last line of defence)."""
    first_handled = threading.Event()

    def script(conn: socket.socket) -> None:
        conn.sendall(publish_packet(b"t/a", b"boom", mid=1) + publish_packet(b"t/b", b"x", mid=2))
        first_handled.wait(10)
        conn.sendall(publish_packet(b"t/c", b"fine", mid=3))

    peer.scripts.append(script)
    got = Received()

    def on_messages(batch: list[Incoming]) -> None:
        got.on_messages(batch)
        if any(m.payload == b"boom" for m in batch):
            first_handled.set()
            raise RuntimeError("handler bug")

    client = MQTTClient(
        ClientSettings(parse_broker_url(peer.url), "failing", backoff=FAST), on_messages, got.on_connection
    )
    client.subscribe("t/#", 1)
    task = asyncio.create_task(client.run())
    try:
        with caplog.at_level(logging.ERROR):
            await wait_until(lambda: len(got.messages) == 3, message="three messages")
            await wait_until(lambda: peer.pubacks(), message="a PUBACK")
            await asyncio.sleep(0.1)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.close()
    assert peer.pubacks() == [3] and client.connects == 1
    assert "handler failed on a batch of 2" in caplog.text


async def test_a_frozen_broker_is_left_after_the_keepalive_and_the_client_reconnects(broker: Broker) -> None:
    """Keepalive runs on the event loop: a broker that freezes (SIGSTOP: no PINGRESP, nothing) is
    noticed within about twice the keepalive, the connection dropped, and made again once it thaws."""
    assert broker.process is not None
    got = Received()
    client = MQTTClient(
        ClientSettings(parse_broker_url(broker.url), "keepalive", keepalive=1, backoff=FAST, connect_timeout=2.0),
        got.on_messages,
        got.on_connection,
    )
    client.subscribe("t/#", 0)
    task = asyncio.create_task(client.run())
    pub: Publisher | None = None
    try:
        await wait_until(lambda: client.connected, message="connected")
        broker.process.send_signal(signal.SIGSTOP)
        try:
            await wait_until(lambda: False in got.changes, message="the frozen broker noticed")
        finally:
            broker.process.send_signal(signal.SIGCONT)
        await wait_until(lambda: client.connected and got.changes[-1], message="connected again")
        pub = Publisher(broker)

        def publish_until_seen() -> bool:
            assert pub is not None
            pub.client.publish("t/back", b"again", 0)
            return any(m.payload == b"again" for m in got.messages)

        await wait_until(publish_until_seen, message="a message on the new connection")
    finally:
        if pub is not None:
            pub.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.close()
    assert got.changes[:2] == [True, False] and client.connects >= 2


async def test_a_broker_that_keeps_sending_is_not_left_for_a_late_pingresp(peer: ScriptedPeer) -> None:
    """A broker whose PINGRESP waits behind more than a keepalive's worth of messages (a backlog: amqtt
    queues every in-flight message ahead of it) is alive, and its messages keep coming: the client
    stays connected. The messages the client decodes itself count as bytes received for paho's keepalive,
    which otherwise saw nothing since the SUBACK and closed the connection a keepalive after its ping,
    losing the broker's in-flight QoS 1 messages with the clean session."""
    sent = 60

    def stream(conn: socket.socket) -> None:  # the peer answers no ping until this returns
        for i in range(sent):
            conn.sendall(publish_packet(f"t/{i}".encode(), b"x"))
            time.sleep(0.05)  # 3 s: three keepalives

    peer.scripts.append(stream)
    async with running_client(peer.url, qos=0, keepalive=1) as (client, got):
        await wait_until(lambda: len(got.messages) == sent, timeout=30, message="every message")
        await wait_until(lambda: any(k >> 4 == 12 for k, _ in peer.received), message="a ping after the stream")
        await asyncio.sleep(0.5)  # its PINGRESP is answered now
    assert got.changes == [True] and client.connects == 1 and peer.connections == 1


async def test_qos1_messages_are_acknowledged_once_handled(peer: ScriptedPeer) -> None:
    """Every QoS 1 message gets its PUBACK, after the batch it came in was handed over, and a
    dropped one (a topic that is not UTF-8) is acknowledged too, or the broker's window would stall."""
    stream = b"".join(publish_packet(f"t/{i}".encode(), f"m{i}".encode(), mid=100 + i) for i in range(4))
    stream += publish_packet(b"t/\xff", b"bad", mid=200) + publish_packet(b"t/zero", b"q0")
    peer.scripts.append(lambda conn: conn.sendall(stream))
    async with running_client(peer.url, qos=1) as (_, got):
        await wait_until(lambda: len(got.messages) == 5, message="five messages")
        await wait_until(lambda: len([k for k, _ in peer.received if k >> 4 == 4]) == 5, message="five PUBACKs")
    assert [(m.payload, m.qos, m.mid) for m in got.messages] == [
        (b"m0", 1, 100),
        (b"m1", 1, 101),
        (b"m2", 1, 102),
        (b"m3", 1, 103),
        (b"q0", 0, 0),
    ]
    assert sorted(peer.pubacks()) == [100, 101, 102, 103, 200]


async def test_a_refused_subscription_is_logged_with_its_filter(
    peer: ScriptedPeer, caplog: pytest.LogCaptureFixture
) -> None:
    """A SUBACK refusing one of the filters (0x80) was logged as "the broker refused a subscription:
    Unspecified error", naming no filter: with several subscribed, the operator could not tell whose
    messages would never come. The line now names the refused filter, at each connect."""
    peer.suback = b"\x01\x80\x00"
    with caplog.at_level(logging.ERROR):
        async with running_client(peer.url, filters=("a/+", "b/#", "c/x")):
            await wait_until(lambda: "refused" in caplog.text, message="the refusal logged")
    refused = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refused) == 1 and "'b/#'" in refused[0], refused
    assert "a/+" not in refused[0] and "c/x" not in refused[0]


async def test_a_subscription_granted_a_lower_qos_is_logged(
    peer: ScriptedPeer, caplog: pytest.LogCaptureFixture
) -> None:
    """A broker may grant less than asked (``max_qos 0``): the QoS 1 subscription then loses what a broken
    connection holds, which was said nowhere."""
    peer.suback = b"\x00\x01"
    with caplog.at_level(logging.WARNING):
        async with running_client(peer.url, filters=("a/+", "b/#"), qos=1):
            await wait_until(lambda: "granted" in caplog.text, message="the lower QoS logged")
    granted = [r.getMessage() for r in caplog.records if "granted" in r.getMessage()]
    assert len(granted) == 1 and "QoS 0 for 'a/+', not 1" in granted[0], granted
