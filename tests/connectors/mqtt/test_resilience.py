"""Broker restarts, malformed payloads and QoS 1 delivery, against real broker processes."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import socket
import threading
import time
from typing import Any

import pytest

from fleetmesh.gateway.testing import (
    FAULTS,
    Relay,
    consumer_bus,
    fault,
    running_gateway,
    wait_until,
)

from .conftest import acknowledged, publish_packet


def config(broker_url: str, subscriptions: str, **extra: Any) -> str:
    extra = {"keepalive": 5, **extra}
    lines = "".join(f"        {k}: {v}\n" for k, v in extra.items())
    return f"""
    gateway: {{log_interval: 30}}
    connectors:
      - type: mqtt
        name: dev
        fleet: lab
        broker: {broker_url}
        offline_after: 1
        backoff: {{initial: 0.1, maximum: 0.5}}
{lines}        subscriptions:
{subscriptions}
    """


def connected(gw: Any) -> bool:
    client = gw.contexts["dev"].connector.client
    return client is not None and client.connected


TELEMETRY = """          - topic: dev/+/data
            robot_id: {topic_level: 1}
            qos: 1
            telemetry: {seq: {n: {path: n}}}
"""


class BrokerPeer:
    """The test broker as the fault matrix's peer (a real process: killed, frozen, thawed, started again)."""

    def __init__(self, broker: Any):
        self.broker = broker

    def kill(self) -> None:
        self.broker.process.kill()
        self.broker.process.wait(10)
        self.broker.process = None

    def freeze(self) -> None:
        self.broker.process.send_signal(signal.SIGSTOP)

    def thaw(self) -> None:
        self.broker.process.send_signal(signal.SIGCONT)

    async def start(self) -> None:
        await asyncio.to_thread(self.broker.start)


@pytest.mark.parametrize("kind", FAULTS)
async def test_fault_matrix(kind: str, broker: Any, publisher: Any, record: Any) -> None:
    """The broker killed (then restarted), frozen (SIGSTOP), slow (each chunk 0.3 s late through a relay)
    or sending garbage (a malformed packet). QoS 1 messages numbered 0..149: 50 before, 50 during, 50
    after the fault. Figures: never a duplicate; nothing lost before or after; during the fault nothing
    lost on a slow link (no reconnect), and a broken connection is noticed (offline, counted), comes back
    by itself and is resubscribed: every message published once it is back arrives."""
    relay = await Relay(broker.port).start()
    extra = {"keepalive": 5, "connect_timeout": 2}
    try:
        async with (
            running_gateway(config(f"mqtt://127.0.0.1:{relay.port}", TELEMETRY, **extra)) as gw,
            consumer_bus(gw) as bus,
        ):
            seq = record(bus, "fleetmesh/robot/lab/dev-1/telemetry/seq")
            presence = record(bus, "fleetmesh/robot/lab/dev-1/presence")
            counters = gw.stats.connector("dev")
            client = gw.contexts["dev"].connector.client  # type: ignore[attr-defined]

            def values() -> list[int]:
                return [r["readings"][0]["value"] for r in seq.json()]

            async def publish(numbers: range) -> None:
                await acknowledged(
                    [publisher.client.publish("dev/dev-1/data", json.dumps({"n": n}), qos=1) for n in numbers]
                )

            def publish_until_seen(marker: int) -> bool:
                publisher.client.publish("dev/dev-1/data", json.dumps({"n": marker}), qos=0)
                return marker in values()

            await wait_until(lambda: publish_until_seen(-1), message="subscribed")
            await publish(range(0, 50))
            await wait_until(lambda: set(range(50)) <= set(values()), message="0..49")
            async with fault(kind, BrokerPeer(broker), relay, garbage=b"\xf0\x00" * 8):
                if kind in ("slow", "garbage"):
                    await publish(range(50, 100))
                if kind != "slow":
                    await wait_until(
                        lambda: (presence.last() or {}).get("status") == "offline",
                        timeout=60,
                        message="offline while the connection is broken",
                    )
                else:
                    await wait_until(
                        lambda: set(range(50, 100)) <= set(values()), timeout=60, message="50..99 through the slow link"
                    )
            await wait_until(
                lambda: client.connected and publish_until_seen(-2),
                timeout=60,
                message="connected and subscribed again",
            )
            await publish(range(100, 150))
            await wait_until(lambda: set(range(100, 150)) <= set(values()), message="100..149")
            got = [n for n in values() if n >= 0]
            lost = sorted(set(range(150)) - set(got))
            assert len(got) == len(set(got)), "a duplicate"
            assert got == sorted(got), "out of order"
            if kind == "slow":
                assert lost == [] and client.connects == 1 and counters.failures["broker"] == 0
            else:
                assert all(50 <= n < 100 for n in lost)  # only what was sent while the link was broken
                assert counters.failures["broker"] >= 1 and counters.reconnects >= 1
                assert "lost" in next(p for p in presence.json() if p["status"] == "offline")["reason"]
                assert presence.last()["status"] == "online"
            assert counters.restarts == 0 and not counters.rejected  # a lost broker is no bad payload
    finally:
        await relay.close()


MALFORMED = """          - topic: dev/+/json
            robot_id: {topic_level: 1}
            state:
              battery.percent: {path: batt, unit: fraction}
              operational_state: {path: mode, map: {RUN: moving, IDLE: idle}}
          - topic: ids/json
            robot_id: {path: id}
            telemetry: {t: {v: value}}
          - topic: dev/+/line
            format: text
            pattern: 'v=(?P<v>\\d+)'
            robot_id: {topic_level: 1}
            telemetry: {t: {v: {path: v, type: int}}}
"""


async def test_malformed_payloads_are_counted_and_logged_rate_limited(
    broker: Any, publisher: Any, record: Any, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="fleetmesh.connector.dev")
    async with running_gateway(config(broker.url, MALFORMED, max_payload=1000)) as gw, consumer_bus(gw) as bus:
        states = record(bus, "fleetmesh/robot/lab/d1/state")
        await wait_until(lambda: connected(gw), message="connected")
        time.sleep(0.2)
        for payload in (
            b"{not json",
            b"[1, 2]",
            json.dumps({"batt": "lots", "mode": "RUN"}),
            json.dumps({"batt": 0.5, "mode": "FLYING"}),
            json.dumps({"x": "y" * 2000}),
        ):
            publisher.publish("dev/d1/json", payload)
        publisher.publish("dev/d1/line", "garbage")
        publisher.publish("dev/d1/json", b"[" + b"1," * 100_000 + b"1]", qos=0)  # dropped unbuffered by the client
        publisher.publish("ids/json", {"value": 1})
        publisher.publish("ids/json", {"id": "bad id/x", "value": 1})
        publisher.publish("ids/json", b"\xff\xfe")
        for _ in range(50):
            publisher.publish("dev/d1/json", b"{still not json", qos=0)
        publisher.publish("dev/d1/json", {"batt": 0.25, "mode": "IDLE"})

        await wait_until(lambda: states.last(), message="the good state after the bad ones")
        assert states.last()["battery"]["percent"] == 25.0 and states.last()["operational_state"] == "idle"
        robot = gw.stats.robot("dev", "lab", "d1")
        assert dict(robot.rejected) == {"bad_json": 51, "mapping": 3, "too_large": 2, "no_match": 1}
        assert robot.received == 58 and robot.normalized == 1
        connector = gw.stats.connector("dev")
        assert connector.rejected["robot_id"] == 2 and connector.rejected["bad_json"] == 52
        assert connector.restarts == 0
        assert "not JSON" in str(robot.last_error)

    bad_json_lines = [r for r in caplog.records if "lab/d1: rejected (bad_json)" in r.getMessage()]
    assert len(bad_json_lines) == 1, "51 bad payloads within the log interval: one line"
    assert any("(mapping)" in r.getMessage() and "missing 'batt'" in r.getMessage() for r in caplog.records)
    assert any("(robot_id)" in r.getMessage() for r in caplog.records)


async def test_qos1_loses_nothing_between_broker_and_bus(broker: Any, publisher: Any, record: Any) -> None:
    devices, per_device = 5, 1000
    async with running_gateway(config(broker.url, TELEMETRY)) as gw, consumer_bus(gw) as bus:
        seq = record(bus, "fleetmesh/robot/lab/*/telemetry/seq")
        await wait_until(lambda: connected(gw), message="connected")
        time.sleep(0.3)
        infos = [
            publisher.client.publish(f"dev/load-{d}/data", json.dumps({"n": i}), qos=1)
            for i in range(per_device)
            for d in range(devices)
        ]
        await acknowledged(infos)
        total = devices * per_device
        counters, client = gw.stats.connector("dev"), gw.contexts["dev"].connector.client  # type: ignore[attr-defined]
        await wait_until(
            lambda: len(seq.messages) >= total,
            timeout=60,
            message=lambda: (
                f"{total} messages on the bus (got {len(seq.messages)}; the connector received "
                f"{counters.received}, published {counters.normalized}, connected {client.connects} times)"
            ),
        )
        got = {(m.key.split("/")[3], m.json()["readings"][0]["value"]) for m in seq.messages}
        assert len(seq.messages) == total and len(got) == total
        assert counters.received == total and counters.normalized == total and client.connects == 1


DEEP = b'{"n": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
"""Too deep for any JSON parser's recursion (orjson refuses it, the stdlib's raised RecursionError)."""


async def test_a_poison_message_loses_none_of_its_read_batch(peer: Any, record: Any) -> None:
    """One read batch (a scripted peer sends it in one write): 3 good QoS 1 messages, a deeply nested
    one, 3 good ones. The bad one is counted; the 6 good ones reach the bus; all 7 are acknowledged."""
    go = threading.Event()
    stream = b"".join(publish_packet(b"dev/d1/data", json.dumps({"n": i}).encode(), mid=1 + i) for i in range(3))
    stream += publish_packet(b"dev/d1/data", DEEP, mid=4)
    stream += b"".join(publish_packet(b"dev/d1/data", json.dumps({"n": i}).encode(), mid=2 + i) for i in range(3, 6))

    def script(conn: socket.socket) -> None:
        go.wait(10)
        conn.sendall(stream)

    peer.scripts.append(script)
    async with running_gateway(config(peer.url, TELEMETRY, max_payload=300_000)) as gw, consumer_bus(gw) as bus:
        seq = record(bus, "fleetmesh/robot/lab/d1/telemetry/seq")
        await wait_until(lambda: connected(gw), message="connected")
        go.set()
        await wait_until(lambda: len(peer.pubacks()) == 7, message="seven PUBACKs")
        await wait_until(lambda: len(seq.messages) == 6, message="the six good messages")
        robot = gw.stats.robot("dev", "lab", "d1")
        assert dict(robot.rejected) == {"too_deep": 1} and robot.received == 7
        assert gw.stats.connector("dev").restarts == 0
    assert [m["readings"][0]["value"] for m in seq.json()] == list(range(6))
    assert sorted(peer.pubacks()) == list(range(1, 8))


@pytest.mark.parametrize("qos", [1, 2])
async def test_bad_and_oversized_messages_do_not_stall_their_neighbours(
    broker: Any, publisher: Any, record: Any, qos: int
) -> None:
    """Against a real broker, one burst at QoS 1 or 2: good, deep, 25 oversized (more than the broker's
    in-flight window of 20: each must be acknowledged once dropped and counted), good."""
    subscriptions = TELEMETRY.replace("qos: 1", f"qos: {qos}")
    async with running_gateway(config(broker.url, subscriptions, max_payload=10_000)) as gw, consumer_bus(gw) as bus:
        seq = record(bus, "fleetmesh/robot/lab/d1/telemetry/seq")
        await wait_until(lambda: connected(gw), message="connected")
        time.sleep(0.2)
        infos = [publisher.client.publish("dev/d1/data", json.dumps({"n": i}), qos=qos) for i in range(3)]
        infos.append(publisher.client.publish("dev/d1/data", b"[" * 3000 + b"]" * 3000, qos=qos))
        infos += [publisher.client.publish("dev/d1/data", b"x" * 200_000, qos=qos) for _ in range(25)]
        infos += [publisher.client.publish("dev/d1/data", json.dumps({"n": i}), qos=qos) for i in range(3, 6)]
        await acknowledged(infos)
        await wait_until(lambda: len(seq.messages) == 6, message="the six good messages")
        robot = gw.stats.robot("dev", "lab", "d1")
        await wait_until(lambda: robot.received == 32, message="all 32 counted")
        assert dict(robot.rejected) == {"too_deep": 1, "too_large": 25}
    assert [m["readings"][0]["value"] for m in seq.json()] == list(range(6))


async def test_long_ever_new_topics_do_not_grow_memory(broker: Any, publisher: Any) -> None:
    """The connector remembers each topic's routes and levels, up to 50,000 topics: a robot publishing
    under ``dev/#`` on ever new 60 kB topics made it hold each one twice (the topic and its levels),
    350 MB for 2,000 of them, gigabytes before the cache was cleared. What it holds is now bounded in
    characters too; every message is still handled."""
    subs = """          - topic: dev/#
            robot_id: {path: id}
            qos: 1
            telemetry: {t: {v: v}}
"""
    async with running_gateway(config(broker.url, subs)) as gw:
        connector: Any = gw.contexts["dev"].connector
        await wait_until(lambda: connected(gw), message="connected")
        await wait_until(lambda: "dev/#" in connector.client.subscriptions, message="subscribed")
        publisher.publish("dev/first", {"id": "r1", "v": 0})
        robot = await wait_until(lambda: gw.contexts["dev"].robots.get(("lab", "r1")), message="r1")
        n = 300
        await acknowledged(
            [publisher.client.publish(f"dev/{i:04d}/" + "x" * 60_000, b'{"id": "r1", "v": 1}', 1) for i in range(n)]
        )
        await wait_until(lambda: robot.counters.received >= n + 1, message="every message handled")
        held = sum(len(topic) for topic in connector._topics)
        assert held <= 4_000_000, f"{held} characters of topics held"
