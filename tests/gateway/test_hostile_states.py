"""Non-finite numbers from robots never reach the bus: they are rejected, counted under ``non_finite``.

Through real connectors: MQTT payloads on a real Mosquitto broker, REST pushes over real HTTP. Every
message that does reach the bus is checked against our own schema and as strict JSON.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

import orjson
import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.connectors.mqtt.broker import Broker
from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import MESSAGES


class BusRecord:
    """Every sample under fleetmesh/robot/**, each checked against its schema as it arrives."""

    def __init__(self, bus: Bus):
        self.messages: list[Message] = []
        self.invalid: list[tuple[Message, str]] = []
        bus.subscribe(f"{keys.ROBOT}/**", self._on)

    def _on(self, msg: Message) -> None:
        self.messages.append(msg)
        schema = msg.encoding.rpartition("fleetmesh.")[2]
        try:
            doc = orjson.loads(msg.payload)  # strict JSON: no NaN, no Infinity
            if _has_null(doc):
                raise ValueError("a null (what a NaN becomes)")
            MESSAGES[schema].model_validate_json(msg.payload)
        except Exception as exc:
            self.invalid.append((msg, f"{type(exc).__name__}: {exc}"))

    def docs(self, suffix: str) -> list[Any]:
        return [json.loads(m.payload) for m in self.messages if m.key.endswith(suffix)]


def _has_null(doc: Any) -> bool:
    if doc is None:
        return True
    if isinstance(doc, dict):
        return any(_has_null(v) for v in doc.values())
    if isinstance(doc, list):
        return any(_has_null(v) for v in doc)
    return False


async def _stats(bus: Bus, gateway_id: str) -> Any:
    return (await bus.get(keys.stats(gateway_id)))[0].json()


HOSTILE_DOCS = [
    '{"x": 1, "y": 2, "seq": NaN}',
    '{"x": NaN, "y": 2, "seq": 1}',
    '{"x": 1, "y": Infinity, "seq": 2}',
    '{"x": 1e999, "y": 2, "seq": 3}',
    '{"x": -1e999, "y": 2, "seq": 4}',
    '{"x": 1, "y": 2, "seq": 5, "tags": {"a": [1, NaN]}}',
    '{"x": 1, "y": 2, "seq": 6, "v": NaN}',
    '{"x": 1, "y": 2, "seq": 7, "v": -Infinity}',
    '{"x": 1e306, "y": 2, "seq": 8}',  # finite, but 1e306 km is past a float: the unit makes it inf
    '{"x": 1' + "0" * 400 + ', "y": 2, "seq": 9}',  # an integer no float can hold
    '{"x": 1, "y": 1' + "0" * 400 + ', "seq": 10}',
]
"""Each must be refused as a whole: its state and its telemetry."""

STATE = "{pose.x: {path: x, unit: km}, pose.y: y, extra.seq: seq, extra.tags: {path: tags, optional: true}}"
TELEMETRY = "{t: {v: {path: v, optional: true}}}"


async def test_mqtt_payloads_with_non_finite_numbers_are_rejected_and_counted(broker: Broker) -> None:
    config = f"""
        gateway: {{id: gw-nf}}
        connectors:
          - type: mqtt
            name: m
            fleet: f
            broker: {broker.url}
            subscriptions:
              - topic: robots/+/state
                robot_id: {{topic_level: 1}}
                qos: 1
                state: {STATE}
                telemetry: {TELEMETRY}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        record = BusRecord(bus)
        pub = paho.Client(CallbackAPIVersion.VERSION2)
        pub.connect(broker.host, broker.port)
        pub.loop_start()
        try:
            good = '{"x": 0.5, "y": 2, "seq": 100, "v": 3.5}'
            await wait_until(
                lambda: _published(pub, good) and record.docs("/r1/state"),
                timeout=60,
                message="the connector subscribed and publishing",
            )
            for doc in HOSTILE_DOCS:
                _published(pub, doc)
            _published(pub, good.replace("100", "101"))
            await wait_until(
                lambda: any(d["extra"]["seq"] == 101 for d in record.docs("/r1/state")), message="the last good state"
            )
            stats = await _stats(bus, gw.id)
        finally:
            pub.loop_stop()
            pub.disconnect()
    assert record.invalid == []
    assert {d["extra"]["seq"] for d in record.docs("/r1/state")} <= {100, 101}
    assert {r["value"] for t in record.docs("/r1/telemetry/t") for r in t["readings"]} == {3.5}
    assert stats["robots"]["f/r1"]["rejected"] == {"non_finite": len(HOSTILE_DOCS)}
    assert "finite" in stats["robots"]["f/r1"]["last_error"]


def _published(pub: paho.Client, doc: str) -> bool:
    pub.publish("robots/r1/state", doc, qos=1).wait_for_publish(5)
    return True


async def test_rest_pushes_with_non_finite_numbers_are_refused_and_counted(post: Callable[[str, bytes], int]) -> None:
    port = free_port()
    config = f"""
        gateway: {{id: gw-push}}
        connectors:
          - type: rest
            name: p
            fleet: f
            robots: [r1]
            push: {{host: 127.0.0.1, port: {port}, path: /push, state: {STATE}, telemetry: {TELEMETRY}}}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        record = BusRecord(bus)
        url = f"http://127.0.0.1:{port}/push/r1"
        await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint")  # type: ignore[attr-defined]
        assert await asyncio.to_thread(post, url, b'{"x": 0.5, "y": 2, "seq": 100, "v": 3.5}') == 204
        for doc in HOSTILE_DOCS:
            status = await asyncio.to_thread(post, url, doc.encode())
            assert status == (422 if _strict_json(doc) else 400), doc
        await wait_until(lambda: record.docs("/r1/state"), message="the good state")
        await asyncio.sleep(0.3)  # anything wrongly published would have arrived by now
        stats = await _stats(bus, gw.id)
    assert record.invalid == []
    assert [d["extra"]["seq"] for d in record.docs("/r1/state")] == [100]
    not_json = sum(not _strict_json(doc) for doc in HOSTILE_DOCS)
    assert stats["robots"]["f/r1"]["rejected"] == {"non_finite": len(HOSTILE_DOCS) - not_json, "bad_json": not_json}


def _strict_json(doc: str) -> bool:
    """Whether the push endpoint's parser takes ``doc`` as JSON (400 otherwise): RFC 8259 has no NaN or
    Infinity, and numbers past a double or a 64-bit integer are refused too; the schema refuses the rest (422)."""
    try:
        orjson.loads(doc)
    except orjson.JSONDecodeError:
        return False
    return True
