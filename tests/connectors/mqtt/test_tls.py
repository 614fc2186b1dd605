"""mqtts:// with a private CA and a client certificate, against Mosquitto with require_certificate."""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import json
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
from fleetmesh.gateway.testing import Cert, Relay, consumer_bus, free_port, make_pki, running_gateway, wait_until

PKI_CERTS = (
    "server",
    "client",
    Cert("rogue", issuer="rogue-ca"),
    Cert("expired", valid="expired"),
    Cert("future", valid="future"),
    Cert("elsewhere", san="DNS:elsewhere.test"),
)
"""The broker's certificates (``server``, and the bad ones a client must refuse) and the client's."""


@contextlib.contextmanager
def tls_mosquitto(pki: Path, server_cert: str = "server") -> Iterator[int]:
    """Mosquitto on a free port with ``server_cert`` of :func:`make_pki`'s PKI, requiring client certificates
    of its CA; yields the port."""
    binary = mosquitto_path()
    if binary is None:
        pytest.fail("mosquitto is not installed: ./run test installs it as root (apt-get install mosquitto)")
    port = free_port()
    conf = pki / f"mosquitto-{port}.conf"
    # run as ourselves: as root, mosquitto would switch to the mosquitto user, who cannot read the PKI's folder
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nuser {getpass.getuser()}\n"
        f"cafile {pki / 'ca.pem'}\ncertfile {pki / f'{server_cert}.pem'}\n"
        f"keyfile {pki / f'{server_cert}.key'}\nrequire_certificate true\n"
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
        yield port
    finally:
        proc.terminate()
        proc.wait(5)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_pki(tmp_path_factory.mktemp("pki"), *PKI_CERTS)


@pytest.fixture
def tls_broker(pki: Path) -> Iterator[tuple[int, Path]]:
    with tls_mosquitto(pki) as port:
        yield port, pki


def tls_publisher(port: int, pki: Path) -> paho.Client:
    """A paho client on the TLS broker with the client certificate, its network loop running."""
    pub = paho.Client(CallbackAPIVersion.VERSION2)
    pub.tls_set(
        ca_certs=str(pki / "ca.pem"),
        certfile=str(pki / "client.pem"),
        keyfile=str(pki / "client.key"),
        cert_reqs=ssl.CERT_REQUIRED,
    )
    pub.connect("127.0.0.1", port)
    pub.loop_start()
    return pub


def config(
    port: int, pki: Path, name: str, client_cert: str | None, verify_hostname: bool = True, connect_timeout: float = 10
) -> str:
    """A gateway with an MQTT connector ``name`` on the TLS broker, presenting ``client_cert`` (if any)."""
    cert = f"cert_file: {pki / f'{client_cert}.pem'}, key_file: {pki / f'{client_cert}.key'}, " if client_cert else ""
    return f"""
    connectors:
      - type: mqtt
        name: {name}
        fleet: secure
        broker: mqtts://127.0.0.1:{port}
        tls: {{ca_file: {pki / "ca.pem"}, {cert}verify_hostname: {str(verify_hostname).lower()}}}
        backoff: {{initial: 0.1, maximum: 0.3}}
        connect_timeout: {connect_timeout}
        subscriptions:
          - topic: s/+/t
            robot_id: {{topic_level: 1}}
            telemetry: {{t: {{v: v}}}}
    """


async def test_mqtts_with_a_client_certificate(tls_broker: tuple[int, Path], record: Any) -> None:
    port, pki = tls_broker
    pub = tls_publisher(port, pki)
    try:
        async with running_gateway(config(port, pki, "tls", "client")) as gw, consumer_bus(gw) as bus:
            seen = record(bus, "fleetmesh/robot/secure/s1/telemetry/t")
            client = gw.contexts["tls"].connector.client  # type: ignore[attr-defined]
            await wait_until(lambda: client is not None and client.connected, message="TLS connect")

            def publish_until_seen() -> bool:
                pub.publish("s/s1/t", json.dumps({"v": 42}), qos=0)
                return any(t["readings"][0]["value"] == 42 for t in seen.json())

            await wait_until(publish_until_seen, message="telemetry over TLS")
    finally:
        pub.disconnect()
        pub.loop_stop()


async def test_a_refused_handshake_is_retried_and_reported(tls_broker: tuple[int, Path]) -> None:
    port, pki = tls_broker
    async with running_gateway(config(port, pki, "nocert", None)) as gw:
        counters = gw.stats.connector("nocert")
        # TLS 1.3: the broker checks the client certificate after the handshake, then hangs up
        await wait_until(
            lambda: counters.last_error and "before CONNACK" in counters.last_error,
            timeout=60,
            message="the refused connection reported",
        )
        first = counters.last_error_at
        await wait_until(lambda: counters.last_error_at != first, message="a retry")
        assert not gw.contexts["nocert"].connector.client.connected  # type: ignore[attr-defined]
        assert counters.restarts == 0


async def test_a_client_certificate_of_another_ca_is_refused(tls_broker: tuple[int, Path]) -> None:
    port, pki = tls_broker
    async with running_gateway(config(port, pki, "rogue", "rogue")) as gw:
        counters = gw.stats.connector("rogue")
        await wait_until(
            lambda: counters.last_error and "before CONNACK" in counters.last_error,
            timeout=60,
            message="the refused connection reported",
        )
        assert not gw.contexts["rogue"].connector.client.connected  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("server_cert", "verify_hostname", "error"),
    [
        ("rogue", True, "unable to get local issuer certificate"),
        ("expired", True, "certificate has expired"),
        ("future", True, "certificate is not yet valid"),
        ("elsewhere", True, "IP address mismatch"),
        ("expired", False, "certificate has expired"),  # verify_hostname: false checks everything else still
    ],
)
async def test_a_broker_certificate_that_must_not_be_trusted_is_refused(
    pki: Path, server_cert: str, verify_hostname: bool, error: str
) -> None:
    with tls_mosquitto(pki, server_cert) as port:
        async with running_gateway(config(port, pki, "bad", "client", verify_hostname)) as gw:
            counters = gw.stats.connector("bad")
            await wait_until(
                lambda: counters.last_error and error in counters.last_error,
                timeout=60,
                message=f"the {server_cert} certificate refused",
            )
            assert "CERTIFICATE_VERIFY_FAILED" in (counters.last_error or "")
            assert not gw.contexts["bad"].connector.client.connected  # type: ignore[attr-defined]


async def test_verify_hostname_false_takes_a_broker_certificate_for_another_host(pki: Path) -> None:
    with tls_mosquitto(pki, "elsewhere") as port:
        async with running_gateway(config(port, pki, "lax", "client", verify_hostname=False)) as gw:
            connector: Any = gw.contexts["lax"].connector
            await wait_until(lambda: connector.client and connector.client.connected, message="connect")
            assert gw.stats.connector("lax").last_error is None


async def test_a_burst_and_large_messages_over_tls_arrive_whole_and_in_order(tls_broker: tuple[int, Path]) -> None:
    """TLS hands the reader records of up to 16 KiB and keeps decrypted bytes of its own: every
    message of a burst, small and large, QoS 0 and 1, still arrives whole and in order."""
    port, pki = tls_broker
    tls = TLSConfig(ca_file=pki / "ca.pem", cert_file=pki / "client.pem", key_file=pki / "client.key")
    got: list[Incoming] = []
    client = MQTTClient(ClientSettings(parse_broker_url(f"mqtts://127.0.0.1:{port}"), "tls-burst", tls=tls), got.extend)
    client.subscribe("b/#", 1)
    task = asyncio.create_task(client.run())
    pub = tls_publisher(port, pki)
    try:
        await wait_until(lambda: client.connected, message="TLS connect")
        await asyncio.sleep(0.3)
        sent = [
            (f"b/{i % 7}", bytes([i % 256]) * (50_000 if i % 100 == 0 else 40 + i % 300), i % 3 == 0)
            for i in range(2000)
        ]
        for topic, payload, qos1 in sent:
            pub.publish(topic, payload, 1 if qos1 else 0)
        await wait_until(lambda: len(got) >= len(sent), message="the whole burst")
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


async def test_connect_timeout_bounds_the_handshake_on_a_slow_link(tls_broker: tuple[int, Path]) -> None:
    """The TCP connect and the TLS handshake ran under paho's own 5 s, whatever connect_timeout said: a
    broker 3 s away each way (a satellite link, a loaded broker) never finished a handshake, and raising
    connect_timeout changed nothing. connect_timeout now bounds them too."""
    port, pki = tls_broker
    relay = await Relay(port).start()
    relay.delay = 3.0
    try:
        async with running_gateway(config(relay.port, pki, "far", "client", connect_timeout=40)) as gw:
            connector: Any = gw.contexts["far"].connector
            await wait_until(
                lambda: connector.client is not None and connector.client.connected,
                timeout=60,
                message=lambda: f"connected over the slow link ({gw.stats.connector('far').last_error})",
            )
    finally:
        await relay.close()
