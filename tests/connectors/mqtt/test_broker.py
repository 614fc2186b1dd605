"""The broker helper: a real Mosquitto or amqtt process on loopback, restartable on its port."""

from __future__ import annotations

import socket
import threading
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.connectors.mqtt.broker import start_broker
from fleetmesh.connectors.mqtt.errors import BrokerStartError


def roundtrip(broker: Any, topic: str = "t/x") -> bytes:
    got = threading.Event()
    box: list[bytes] = []
    client = paho.Client(CallbackAPIVersion.VERSION2)

    def on_message(c: paho.Client, u: Any, m: paho.MQTTMessage) -> None:
        box.append(bytes(m.payload))
        got.set()

    client.on_message = on_message
    subscribed = threading.Event()
    client.on_subscribe = lambda *a: subscribed.set()
    client.connect(broker.host, broker.port)
    client.loop_start()
    try:
        client.subscribe(topic, 1)
        assert subscribed.wait(5)
        client.publish(topic, b"ping", 1).wait_for_publish(5)
        assert got.wait(5)
        return box[0]
    finally:
        client.disconnect()
        client.loop_stop()


def test_start_restart_stop(broker: Any, broker_kind: str) -> None:
    assert broker.url == f"mqtt://127.0.0.1:{broker.port}" and broker.kind == broker_kind
    assert broker.supports_mqtt5 is (broker_kind == "mosquitto")
    assert roundtrip(broker) == b"ping"
    port = broker.port
    broker.restart()
    assert broker.port == port and roundtrip(broker) == b"ping"
    broker.stop()
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
        pass


@pytest.mark.brokers("mosquitto")
def test_mosquitto_config_keeps_qos1_messages(broker: Any, broker_kind: str) -> None:
    conf = (broker.log_path.parent / "mosquitto.conf").read_text()
    for line in (
        f"listener {broker.port} 127.0.0.1",
        "allow_anonymous true",
        "max_queued_messages 0",
        "persistence false",
    ):
        assert line in conf


def test_context_manager_and_bad_preference(broker_kind: str) -> None:
    with start_broker(prefer=broker_kind) as b:  # type: ignore[arg-type]
        port = b.port
        assert roundtrip(b) == b"ping"
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
        pass
    with pytest.raises(BrokerStartError, match="unknown broker"):
        start_broker(prefer="hivemq")  # type: ignore[arg-type]
