"""An asyncio face on one paho-mqtt 2.x client.

paho runs its network loop on its own thread (``loop_start``). Incoming
messages are appended to a buffer under a lock and handed to the event loop
in batches with ``loop.call_soon_threadsafe``: one wake-up carries every
message that arrived meanwhile, so the loop is not woken per message. A full
buffer (``max_buffer``) makes the network thread wait, which pushes back on
the broker through TCP instead of dropping anything.

Reconnection is driven from asyncio with the gateway's :class:`Backoff`
(paho's own reconnect is off): :meth:`MQTTClient.run` connects, waits for the
CONNACK, subscribes every registered filter (again after each reconnect,
since sessions are clean by default), and on a lost connection waits a
backoff delay and starts over.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode, MQTTProtocolVersion
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode

from fleetmesh.connectors.mqtt.address import BrokerAddress
from fleetmesh.connectors.mqtt.config import TLSConfig
from fleetmesh.connectors.mqtt.errors import BrokerConnectError, NotConnectedError, PublishError
from fleetmesh.gateway.backoff import Backoff, BackoffConfig

__all__ = ["ClientSettings", "Incoming", "MQTTClient"]

log = logging.getLogger(__name__)

_PAHO_LOG = logging.getLogger("fleetmesh.connectors.mqtt.paho")


class _QuietClosedSocket(logging.Filter):
    """paho logs an ERROR each time its loop runs once more after the socket closed: routine here."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Client is not connected")


_PAHO_LOG.addFilter(_QuietClosedSocket())

_BATCH = 512
"""Messages handled per loop callback before yielding to other tasks."""

_LINGER = 0.002
"""Seconds the loop keeps collecting after a batch before it needs a wake-up from paho's thread again."""


@dataclass(slots=True)
class Incoming:
    """One received message, copied out of paho's object on the network thread."""

    topic: str
    payload: bytes
    qos: int
    retain: bool
    properties: Properties | None = None


@dataclass
class ClientSettings:
    """Everything needed to reach the broker."""

    address: BrokerAddress
    client_id: str
    protocol: str = "3.1.1"
    keepalive: int = 30
    username: str | None = None
    password: str | None = None
    tls: TLSConfig | None = None
    clean_session: bool = True
    connect_timeout: float = 10.0
    backoff: BackoffConfig | None = None
    max_buffer: int = 100_000
    will: tuple[str, bytes, int, bool] | None = None
    """(topic, payload, qos, retain) the broker publishes if we vanish."""


def _tls_context(tls: TLSConfig | None) -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(tls.ca_file) if tls and tls.ca_file else None)
    if tls is not None:
        if tls.cert_file is not None:
            password = tls.key_password.get_secret_value() if tls.key_password else None
            ctx.load_cert_chain(str(tls.cert_file), str(tls.key_file) if tls.key_file else None, password)
        if tls.ciphers:
            ctx.set_ciphers(tls.ciphers)
        if not tls.verify_hostname:
            ctx.check_hostname = False
    return ctx


class MQTTClient:
    """One broker connection: subscriptions kept across reconnects, batched delivery, acknowledged publishes.

    ``on_messages(batch)`` runs on the event loop with a list of :class:`Incoming`;
    ``on_connection(up, reason)`` runs on the loop when the connection comes up or goes down.
    """

    def __init__(
        self,
        settings: ClientSettings,
        on_messages: Callable[[list[Incoming]], None],
        on_connection: Callable[[bool, str], None] | None = None,
        logger: logging.Logger | None = None,
    ):
        self.settings = settings
        self.on_messages = on_messages
        self.on_connection = on_connection
        self.log = logger or log
        self.v5 = settings.protocol == "5"
        self.connected = False
        self.connects = 0
        self.subscriptions: dict[str, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._buffer: list[Incoming] = []
        self._lock = threading.Lock()
        self._scheduled = False
        self._room = threading.Event()
        self._room.set()
        self._connack: asyncio.Future[ReasonCode] | None = None
        self._lost: asyncio.Event = asyncio.Event()
        self._acks: dict[int, asyncio.Future[ReasonCode | None]] = {}
        self._closing = False
        self._client = self._make_client()

    # ------------------------------------------------------------------ setup

    def _make_client(self) -> paho.Client:
        s = self.settings
        protocol = MQTTProtocolVersion.MQTTv5 if self.v5 else MQTTProtocolVersion.MQTTv311
        kwargs: dict[str, Any] = {"client_id": s.client_id, "protocol": protocol, "reconnect_on_failure": False}
        if not self.v5:
            kwargs["clean_session"] = s.clean_session
        client = paho.Client(CallbackAPIVersion.VERSION2, **kwargs)
        client.enable_logger(_PAHO_LOG)
        if s.username is not None:
            client.username_pw_set(s.username, s.password)
        if s.address.tls or s.tls is not None:
            client.tls_set_context(_tls_context(s.tls))
            if s.tls is not None and not s.tls.verify_hostname:
                client.tls_insecure_set(True)
        if s.will is not None:
            topic, payload, qos, retain = s.will
            client.will_set(topic, payload, qos, retain)
        client.max_queued_messages_set(0)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_publish = self._on_publish
        client.on_subscribe = self._on_subscribe
        return client

    def subscribe(self, topic_filter: str, qos: int) -> None:
        """Subscribe ``topic_filter`` now (if connected) and after every reconnect."""
        qos = max(qos, self.subscriptions.get(topic_filter, 0))
        self.subscriptions[topic_filter] = qos
        if self.connected:
            self._client.subscribe(topic_filter, qos)

    # ------------------------------------------------------------------ paho thread

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: we are shutting down
            loop.call_soon_threadsafe(fn, *args)

    def _on_connect(self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode,
                    properties: Properties | None) -> None:
        try:
            if not reason.is_failure and self.subscriptions:
                client.subscribe([(f, q) for f, q in self.subscriptions.items()])
            self._call(self._connack_arrived, reason)
        except Exception:  # never let an exception kill paho's thread
            self.log.exception("MQTT on_connect failed")

    def _on_disconnect(self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode,
                       properties: Properties | None) -> None:
        self._call(self._disconnected, str(reason))

    def _on_message(self, client: paho.Client, userdata: Any, msg: paho.MQTTMessage) -> None:
        try:
            item = Incoming(msg.topic, bytes(msg.payload), msg.qos, msg.retain, msg.properties if self.v5 else None)
        except Exception:  # a topic that is not UTF-8
            self.log.warning("dropped a message whose topic is not UTF-8: %r", msg._topic[:80])
            return
        while True:
            with self._lock:
                if len(self._buffer) < self.settings.max_buffer or self._closing:
                    self._buffer.append(item)
                    wake = not self._scheduled
                    self._scheduled = True
                    break
                self._room.clear()
            self._room.wait(0.5)
        if wake:
            self._call(self._drain)

    def _on_publish(self, client: paho.Client, userdata: Any, mid: int, reason: ReasonCode,
                    properties: Properties | None) -> None:
        # No lock here: paho holds its own out-message lock while calling this. The waiter is
        # registered on the loop before it yields, so this scheduled call always finds it.
        self._call(self._acked, mid, reason)

    def _on_subscribe(self, client: paho.Client, userdata: Any, mid: int, reasons: list[ReasonCode],
                      properties: Properties | None) -> None:
        for rc in reasons:
            if rc.is_failure:
                self.log.error("the broker refused a subscription: %s", rc)

    # ------------------------------------------------------------------ loop side

    def _drain(self) -> None:
        with self._lock:
            batch = self._buffer[:_BATCH]
            del self._buffer[:_BATCH]
            more = bool(self._buffer)
            if len(self._buffer) < self.settings.max_buffer:
                self._room.set()
        try:
            self.on_messages(batch)
        except Exception:
            self.log.exception("MQTT message handler failed on a batch of %d", len(batch))
        if self._loop is None:
            return
        if more:
            self._loop.call_soon(self._drain)
        else:
            # Stay scheduled a moment: what arrives meanwhile is taken in one go, without a
            # cross-thread wake-up per message when the loop keeps up with the network.
            self._loop.call_later(_LINGER, self._linger)

    def _linger(self) -> None:
        with self._lock:
            if not self._buffer:
                self._scheduled = False
                return
        self._drain()

    def _connack_arrived(self, reason: ReasonCode) -> None:
        if self._connack is not None and not self._connack.done():
            self._connack.set_result(reason)

    def _disconnected(self, reason: str) -> None:
        self._lost.set()
        if self._connack is not None and not self._connack.done():
            self._connack.set_exception(BrokerConnectError(f"connection closed before CONNACK: {reason}"))
        for fut in self._acks.values():
            if not fut.done():
                fut.set_exception(NotConnectedError(f"connection lost before the broker acknowledged ({reason})"))
        self._acks.clear()

    def _acked(self, mid: int, reason: ReasonCode) -> None:
        fut = self._acks.pop(mid, None)
        if fut is not None and not fut.done():
            fut.set_result(reason)

    # ------------------------------------------------------------------ lifecycle

    async def connect(self) -> None:
        """Connect once and wait for a successful CONNACK; raise BrokerConnectError otherwise."""
        self._loop = asyncio.get_running_loop()
        s = self.settings
        self._lost.clear()
        self._connack = self._loop.create_future()
        kwargs: dict[str, Any] = {}
        if self.v5:
            kwargs["clean_start"] = s.clean_session
        try:
            await self._loop.run_in_executor(
                None, lambda: self._client.connect(s.address.host, s.address.port, s.keepalive, **kwargs))
        except (OSError, ssl.SSLError, ValueError) as exc:
            raise BrokerConnectError(f"cannot connect to {s.address.url}: {exc}") from exc
        self._client.loop_start()
        try:
            reason = await asyncio.wait_for(self._connack, s.connect_timeout)
        except TimeoutError:
            await self._stop_loop()
            raise BrokerConnectError(f"no CONNACK from {s.address.url} within {s.connect_timeout} s") from None
        except BrokerConnectError:
            await self._stop_loop()
            raise
        if reason.is_failure:
            await self._stop_loop()
            raise BrokerConnectError(f"{s.address.url} refused the connection: {reason}")
        self.connected = True
        self.connects += 1

    async def _stop_loop(self) -> None:
        self.connected = False
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self._client.loop_stop)

    async def run(self) -> None:
        """Stay connected until cancelled: connect, wait for the loss, back off, reconnect."""
        backoff = Backoff(self.settings.backoff)
        while True:
            try:
                await self.connect()
            except BrokerConnectError as exc:
                self._notify(False, str(exc))
                await backoff.wait()
                continue
            backoff.reset()
            self._notify(True, f"connected to {self.settings.address.url}")
            await self._lost.wait()
            await self._stop_loop()
            self._notify(False, f"connection to {self.settings.address.url} lost")
            await backoff.wait()

    def _notify(self, up: bool, reason: str) -> None:
        if self.on_connection is not None:
            try:
                self.on_connection(up, reason)
            except Exception:
                self.log.exception("MQTT connection handler failed")

    async def close(self) -> None:
        """Disconnect cleanly and stop paho's thread."""
        self._closing = True
        self._room.set()
        if self.connected:
            self._client.disconnect()
        await self._stop_loop()

    # ------------------------------------------------------------------ publish

    async def publish(self, topic: str, payload: bytes | str, qos: int = 0, retain: bool = False,
                      properties: Properties | None = None, timeout: float = 10.0) -> None:
        """Publish; for QoS 1 and 2 wait until the broker acknowledges it (PUBACK / PUBCOMP)."""
        if not self.connected:
            raise NotConnectedError(f"not connected to {self.settings.address.url}")
        assert self._loop is not None
        info = self._client.publish(topic, payload, qos, retain, properties)
        if info.rc != MQTTErrorCode.MQTT_ERR_SUCCESS:
            raise NotConnectedError(f"publish to {topic} failed: {paho.error_string(info.rc)}")
        if qos == 0:
            return
        fut: asyncio.Future[ReasonCode | None] = self._loop.create_future()
        self._acks[info.mid] = fut
        try:
            reason = await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            self._acks.pop(info.mid, None)
            raise PublishError(f"the broker did not acknowledge the publish to {topic} within {timeout} s") from None
        if reason is not None and reason.is_failure:
            raise PublishError(f"the broker refused the publish to {topic}: {reason}")

    def properties(self, **values: Any) -> Properties | None:
        """MQTT 5 PUBLISH properties (``ResponseTopic``, ``CorrelationData``, ...); None on 3.1.1."""
        if not self.v5:
            return None
        from paho.mqtt.packettypes import PacketTypes

        props = Properties(PacketTypes.PUBLISH)
        for name, value in values.items():
            setattr(props, name, value)
        return props
