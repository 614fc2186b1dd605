"""The broker helper: a real Mosquitto or amqtt process on loopback, restartable on its port."""

from __future__ import annotations

import socket
import subprocess
import sys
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


def test_a_busy_port_is_refused_in_one_line(broker_kind: str) -> None:
    """start_broker(port) on a port another program listens on returned a Broker at once (the port took
    connections: the squatter's), its process already gone on "address in use"; the demo's broker command
    then printed a URL that was not ours. It now raises saying the port is in use, and the command exits 1
    with that one line (amqtt run on its own, too)."""
    with socket.create_server(("127.0.0.1", 0)) as squatter:
        port = squatter.getsockname()[1]
        with pytest.raises(BrokerStartError, match=f"port {port} on 127.0.0.1 is in use"):
            start_broker(port, prefer=broker_kind)  # type: ignore[arg-type]
        for module in ("fleetmesh.connectors.mqtt.broker", "fleetmesh.connectors.mqtt._amqtt_broker"):
            args = ["--port", str(port)] + (["--broker", broker_kind] if module.endswith(".broker") else [])
            done = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)
            lines = done.stderr.strip().splitlines()
            assert done.returncode == 1 and done.stdout == "", (module, done)
            assert len(lines) == 1 and str(port) in lines[0] and "in use" in lines[0], (module, lines)
    with start_broker(port, prefer=broker_kind) as b:  # type: ignore[arg-type]
        assert roundtrip(b) == b"ping"  # free again: ours
