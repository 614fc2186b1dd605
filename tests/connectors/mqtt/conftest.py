"""Fixtures for the MQTT connector tests: a real broker process, a real publishing client, simulators."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion

from fleetmesh.connectors.mqtt.broker import Broker, mosquitto_path, start_broker
from fleetmesh.gateway.infra.bus import Bus, Message

REPO = Path(__file__).resolve().parents[3]
ROBOTS = REPO / "examples" / "robots"


BROKERS = ("mosquitto", "amqtt")
MQTT5_BROKERS = ("mosquitto",)
"""amqtt speaks MQTT 3.1.1 only."""


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "brokers(*kinds): the brokers a test applies to (default: every one)")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Every test that uses a broker runs against Mosquitto and against the amqtt fallback
    (only the one named by ``$FLEETMESH_BROKER`` when it is set), or against the brokers its
    ``brokers`` marker names: a combination that does not apply is never generated, not skipped."""
    explicit = any("broker_kind" in str(m.args[0]) for m in metafunc.definition.iter_markers("parametrize"))
    if "broker_kind" in metafunc.fixturenames and not explicit:
        marker = metafunc.definition.get_closest_marker("brokers")
        kinds = list(marker.args) if marker else list(BROKERS)
        chosen = os.environ.get("FLEETMESH_BROKER")
        if chosen:
            kinds = [k for k in kinds if k == chosen]
        metafunc.parametrize("broker_kind", kinds)


def broker_protocols() -> list[tuple[str, str]]:
    """(broker, MQTT version) pairs for tests that run on both versions: MQTT 5 only where the broker has it."""
    chosen = os.environ.get("FLEETMESH_BROKER")
    pairs = [(b, "3.1.1") for b in BROKERS] + [(b, "5") for b in MQTT5_BROKERS]
    return [(b, v) for b, v in pairs if not chosen or b == chosen]


@pytest.fixture
def broker(broker_kind: str) -> Iterator[Broker]:
    """A broker process on 127.0.0.1, fresh for each test; ``broker_kind`` is mosquitto or amqtt."""
    if broker_kind == "mosquitto" and mosquitto_path() is None:
        pytest.fail("mosquitto is not installed: ./run test installs it as root (apt-get install mosquitto)")
    with start_broker(prefer=broker_kind) as b:  # type: ignore[arg-type]
        assert b.kind == broker_kind
        yield b


class Publisher:
    """A real paho client on the test broker, publishing what a device would."""

    def __init__(self, broker: Broker, protocol: str = "3.1.1"):
        version = MQTTProtocolVersion.MQTTv5 if protocol == "5" else MQTTProtocolVersion.MQTTv311
        self.client = paho.Client(CallbackAPIVersion.VERSION2, protocol=version)
        self.client.reconnect_delay_set(0.1, 0.5)  # type: ignore[arg-type]  # floats work
        self.received: list[paho.MQTTMessage] = []
        self._lock = threading.Lock()
        self.client.on_message = self._on_message
        self.client.connect(broker.host, broker.port, keepalive=10)
        self.client.loop_start()

    def _on_message(self, client: paho.Client, userdata: Any, msg: paho.MQTTMessage) -> None:
        with self._lock:
            self.received.append(msg)

    def publish(self, topic: str, payload: Any, qos: int = 1, retain: bool = False) -> None:
        """Publish (dicts as JSON) and wait until the broker has it."""
        if not isinstance(payload, str | bytes):
            payload = json.dumps(payload)
        info = self.client.publish(topic, payload, qos, retain)
        if qos:
            info.wait_for_publish(5)

    def subscribe(self, topic: str) -> None:
        result, _ = self.client.subscribe(topic, 1)
        assert result == 0

    def messages(self, topic_prefix: str = "") -> list[paho.MQTTMessage]:
        with self._lock:
            return [m for m in self.received if m.topic.startswith(topic_prefix)]

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def publisher(broker: Broker) -> Iterator[Publisher]:
    """A paho client connected to the test broker."""
    p = Publisher(broker)
    yield p
    p.close()


@contextlib.contextmanager
def processes() -> Iterator[Callable[..., subprocess.Popen[Any]]]:
    """``start(argv, **popen_args)`` starts a process; at the end every one still running is stopped (SIGTERM,
    then SIGKILL after 5 s)."""
    procs: list[subprocess.Popen[Any]] = []

    def start(argv: list[str], **popen_args: Any) -> subprocess.Popen[Any]:
        procs.append(subprocess.Popen(argv, **popen_args))
        return procs[-1]

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@pytest.fixture
def spawn() -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    """Start an example robot (``spawn("vda5050_agv.py", "--broker", url)``); every one is stopped after the test."""
    with processes() as start:
        yield lambda script, *args: start(
            [sys.executable, str(ROBOTS / script), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )


class Recorder:
    """Every bus message on a key expression, in arrival order."""

    def __init__(self, bus: Bus, keyexpr: str):
        self.messages: list[Message] = []
        bus.subscribe(keyexpr, self.messages.append)

    def json(self, key_suffix: str = "") -> list[Any]:
        return [m.json() for m in self.messages if m.key.endswith(key_suffix)]

    def last(self, key_suffix: str = "") -> Any:
        docs = self.json(key_suffix)
        return docs[-1] if docs else None


@pytest.fixture
def record() -> Callable[[Bus, str], Recorder]:
    """``record(bus, keyexpr)``: a Recorder."""
    return Recorder


# --------------------------------------------------------------------------- a scripted peer


def _remaining(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n % 128, n // 128
        out.append(byte | (128 if n else 0))
        if not n:
            return bytes(out)


async def acknowledged(infos: list[paho.MQTTMessageInfo], timeout: float = 30) -> None:
    """Wait until the broker has acknowledged every one of these publishes, in a thread: a wait on the
    event loop would freeze a gateway running on it, which then meets the whole burst at once."""

    def wait() -> None:
        for info in infos:
            info.wait_for_publish(timeout)

    await asyncio.to_thread(wait)


def publish_packet(
    topic: bytes, payload: bytes, retain: bool = False, mid: int | None = None, qos: int | None = None
) -> bytes:
    """A PUBLISH; with ``mid``, at QoS 1 (or ``qos``)."""
    qos = qos if qos is not None else 1 if mid is not None else 0
    body = len(topic).to_bytes(2, "big") + topic + (mid.to_bytes(2, "big") if mid is not None else b"") + payload
    return bytes([0x30 | qos << 1 | int(retain)]) + _remaining(len(body)) + body


class ScriptedPeer:
    """A TCP server on 127.0.0.1 that answers CONNECT and SUBSCRIBE like a broker, then sends what a
    test scripts, as slowly as it likes. Each connection runs ``script(conn)`` after the SUBACK."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.scripts: list[object] = []
        self.suback: bytes | None = None
        """The SUBACK's return codes (default: QoS 0, one code whatever was asked)."""
        self.connections = 0
        self.received: list[tuple[int, bytes]] = []  # (first byte, rest) of what the client sent after SUBACK
        self.lock = threading.Lock()
        """Held while the peer answers (PINGRESP, PUBREL): a script sending a packet in pieces from a thread of
        its own holds it until the packet is whole, so that no answer lands inside it."""
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def _read_packet(self, conn: socket.socket) -> tuple[int, bytes]:
        first = conn.recv(1)
        if not first:
            raise EOFError
        length, mult = 0, 1
        while True:
            byte = conn.recv(1)[0]
            length += (byte & 127) * mult
            mult *= 128
            if byte < 128:
                break
        body = b""
        while len(body) < length:
            body += conn.recv(length - len(body))
        return first[0], body

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            self.connections += 1
            script = self.scripts.pop(0) if self.scripts else None
            threading.Thread(target=self._session, args=(conn, script), daemon=True).start()

    def _session(self, conn: socket.socket, script: object) -> None:
        with conn:
            try:
                kind, _ = self._read_packet(conn)
                assert kind >> 4 == 1  # CONNECT
                conn.sendall(b"\x20\x02\x00\x00")  # CONNACK, accepted
                kind, body = self._read_packet(conn)
                assert kind >> 4 == 8  # SUBSCRIBE
                codes = self.suback or b"\x00"
                conn.sendall(b"\x90" + _remaining(2 + len(codes)) + body[:2] + codes)  # SUBACK
                if callable(script):
                    script(conn)
                while True:  # answer pings until the client goes
                    kind, rest = self._read_packet(conn)
                    self.received.append((kind, rest))
                    if kind >> 4 == 14:
                        return
                    reply = {12: b"\xd0\x00", 5: b"\x62\x02" + rest[:2]}.get(kind >> 4)  # PUBREC: release it
                    if reply:
                        with self.lock:
                            conn.sendall(reply)
            except (EOFError, OSError, IndexError):
                return

    def pubacks(self, kind: int = 4) -> list[int]:
        """Packet identifiers of the PUBACKs received (or of another acknowledgement ``kind``: 7,
        PUBCOMP, ends a QoS 2 message), in order."""
        return [int.from_bytes(rest[:2], "big") for first, rest in list(self.received) if first >> 4 == kind]

    def close(self) -> None:
        self.server.close()


@pytest.fixture
def peer() -> Iterator[ScriptedPeer]:
    p = ScriptedPeer()
    yield p
    p.close()


VDA5050_SCHEMAS = Path(__file__).resolve().parent / "vda5050_schemas"


class VDA5050Schemas:
    """The official VDA 5050 JSON schemas (vendored under vda5050_schemas/), one validator per version and topic."""

    def __init__(self) -> None:
        import re

        from jsonschema import Draft202012Validator

        self.validators: dict[tuple[str, str], Draft202012Validator] = {}
        for folder in sorted(p for p in VDA5050_SCHEMAS.iterdir() if p.is_dir()):
            for file in folder.glob("*.schema"):
                # 2.0.0/state.schema has a trailing comma in a list: the one repair, made here
                schema = json.loads(re.sub(r",(\s*[\]}])", r"\1", file.read_text()))
                Draft202012Validator.check_schema(schema)
                self.validators[(folder.name, file.stem)] = Draft202012Validator(schema)

    def errors(self, version: str, topic: str, doc: Any) -> list[str]:
        """Every violation of ``doc`` against the schema of ``topic`` in ``version``."""
        return [
            f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
            for e in self.validators[(version, topic)].iter_errors(doc)
        ]

    def check(self, version: str, topic: str, doc: Any) -> None:
        """Fail with every violation when ``doc`` does not validate."""
        problems = self.errors(version, topic, doc)
        assert not problems, f"{topic} ({version}) does not validate: {problems}\n{json.dumps(doc)[:2000]}"

    def check_messages(self, version: str, messages: list[paho.MQTTMessage]) -> int:
        """Validate MQTT messages by their topic's last level; returns how many were checked."""
        for m in messages:
            self.check(version, m.topic.rsplit("/", 1)[-1], json.loads(m.payload))
        return len(messages)


@pytest.fixture(scope="session")
def vda_schemas() -> VDA5050Schemas:
    """The official VDA 5050 2.0.0 and 2.1.0 schemas as validators."""
    return VDA5050Schemas()


def vda_egress_config(broker_url: str, version: str, buffer: Path, extra: str = "") -> str:
    """A gateway with one sim robot (acme/sim-0) and a platform ``mc`` that sees it through a VDA 5050
    egress to ``broker_url``: the robot as a VDA 5050 AGV, commanded by orders."""
    return f"""
        gateway: {{command_timeout: 30}}
        connectors:
          - {{type: sim, fleet: acme, robots: 1, rate: 20, speed: 4}}
        platforms:
          - id: mc
            insecure: true  # commands only through its egress; no token on the bus
            command: ["**"]
            egress:
              type: mqtt
              url: {broker_url}
              format: vda5050
              buffer: {{path: {buffer}}}
              vda5050:
                version: "{version}"
                map_id: hall
                factsheet: {{series_name: sim-carrier, speed_max: 4.0, max_order_nodes: 5}}
{extra}
    """
