"""mqtts:// with a private CA and a client certificate, against Mosquitto with require_certificate."""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import json
import shutil
import socket
import ssl
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.connectors.mqtt.address import parse_broker_url
from fleetmesh.connectors.mqtt.broker import mosquitto_path
from fleetmesh.connectors.mqtt.client import ClientSettings, Incoming, MQTTClient
from fleetmesh.connectors.mqtt.config import TLSConfig
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(d: Path) -> None:
    """A CA, a server certificate for 127.0.0.1 and a client certificate, all signed by the CA."""
    openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-days",
        "2",
        "-subj",
        "/CN=test-ca",
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        cwd=d,
    )
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name in ("server", "client"):
        openssl(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            f"/CN={name}",
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
            cwd=d,
        )
        openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "san.ext",
            "-out",
            f"{name}.crt",
            cwd=d,
        )


@pytest.fixture
def tls_broker(tmp_path: Path) -> Iterator[tuple[int, Path]]:
    binary = mosquitto_path()
    if binary is None or shutil.which("openssl") is None:
        pytest.skip("needs mosquitto and openssl")
    make_pki(tmp_path)
    port = free_port()
    conf = tmp_path / "mosquitto.conf"
    # run as ourselves: as root, mosquitto would switch to the mosquitto user, who cannot read tmp_path
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nuser {getpass.getuser()}\n"
        f"cafile {tmp_path / 'ca.crt'}\ncertfile {tmp_path / 'server.crt'}\n"
        f"keyfile {tmp_path / 'server.key'}\nrequire_certificate true\n"
    )
    proc = subprocess.Popen([binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60  # a bound for a stalled run, not a timing
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        yield port, tmp_path
    finally:
        proc.terminate()
        proc.wait(5)


def tls_publisher(port: int, pki: Path) -> paho.Client:
    """A paho client on the TLS broker with the client certificate, its network loop running."""
    pub = paho.Client(CallbackAPIVersion.VERSION2)
    pub.tls_set(
        ca_certs=str(pki / "ca.crt"),
        certfile=str(pki / "client.crt"),
        keyfile=str(pki / "client.key"),
        cert_reqs=ssl.CERT_REQUIRED,
    )
    pub.connect("127.0.0.1", port)
    pub.loop_start()
    return pub


def config(port: int, pki: Path, name: str, client_cert: bool) -> str:
    cert = f"cert_file: {pki / 'client.crt'}, key_file: {pki / 'client.key'}, " if client_cert else ""
    return f"""
    connectors:
      - type: mqtt
        name: {name}
        fleet: secure
        broker: mqtts://127.0.0.1:{port}
        tls: {{ca_file: {pki / "ca.crt"}, {cert}verify_hostname: true}}
        backoff: {{initial: 0.1, maximum: 0.3}}
        subscriptions:
          - topic: s/+/t
            robot_id: {{topic_level: 1}}
            telemetry: {{t: {{v: v}}}}
    """


async def test_mqtts_with_a_client_certificate(tls_broker: tuple[int, Path], record: Any) -> None:
    port, pki = tls_broker
    pub = tls_publisher(port, pki)
    try:
        async with running_gateway(config(port, pki, "tls", True)) as gw, consumer_bus(gw) as bus:
            seen = record(bus, "fleetmesh/robot/secure/s1/telemetry/t")
            client = gw.contexts["tls"].connector.client  # type: ignore[attr-defined]
            await wait_until(lambda: client is not None and client.connected, timeout=10, message="TLS connect")

            def publish_until_seen() -> bool:
                pub.publish("s/s1/t", json.dumps({"v": 42}), qos=0)
                return any(t["readings"][0]["value"] == 42 for t in seen.json())

            await wait_until(publish_until_seen, timeout=10, message="telemetry over TLS")
    finally:
        pub.disconnect()
        pub.loop_stop()


async def test_a_refused_handshake_is_retried_and_reported(tls_broker: tuple[int, Path]) -> None:
    port, pki = tls_broker
    async with running_gateway(config(port, pki, "nocert", False)) as gw:
        counters = gw.stats.connector("nocert")
        # TLS 1.3: the broker checks the client certificate after the handshake, then hangs up
        await wait_until(
            lambda: counters.last_error and "before CONNACK" in counters.last_error,
            timeout=10,
            message="the refused connection reported",
        )
        first = counters.last_error_at
        await wait_until(lambda: counters.last_error_at != first, timeout=10, message="a retry")
        assert not gw.contexts["nocert"].connector.client.connected  # type: ignore[attr-defined]
        assert counters.restarts == 0


async def test_a_burst_and_large_messages_over_tls_arrive_whole_and_in_order(tls_broker: tuple[int, Path]) -> None:
    """TLS hands the reader records of up to 16 KiB and keeps decrypted bytes of its own: every
    message of a burst, small and large, QoS 0 and 1, still arrives whole and in order."""
    port, pki = tls_broker
    tls = TLSConfig(ca_file=pki / "ca.crt", cert_file=pki / "client.crt", key_file=pki / "client.key")
    got: list[Incoming] = []
    client = MQTTClient(ClientSettings(parse_broker_url(f"mqtts://127.0.0.1:{port}"), "tls-burst", tls=tls), got.extend)
    client.subscribe("b/#", 1)
    task = asyncio.create_task(client.run())
    pub = tls_publisher(port, pki)
    try:
        await wait_until(lambda: client.connected, timeout=10, message="TLS connect")
        await asyncio.sleep(0.3)
        sent = [
            (f"b/{i % 7}", bytes([i % 256]) * (50_000 if i % 100 == 0 else 40 + i % 300), i % 3 == 0)
            for i in range(2000)
        ]
        for topic, payload, qos1 in sent:
            pub.publish(topic, payload, 1 if qos1 else 0)
        await wait_until(lambda: len(got) >= len(sent), timeout=30, message="the whole burst")
    finally:
        pub.disconnect()
        pub.loop_stop()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await client.close()
    # MQTT orders messages per topic and QoS (QoS 1 ones wait for the broker's in-flight window)
    assert sorted((m.topic, m.payload) for m in got) == sorted((t, p) for t, p, _ in sent)
    for topic in {t for t, _, _ in sent}:
        for qos in (0, 1):
            assert [m.payload for m in got if m.topic == topic and m.qos == qos] == [
                p for t, p, q1 in sent if t == topic and int(q1) == qos
            ]
