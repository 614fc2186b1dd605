"""An asyncio face on one paho-mqtt 2.x client, driven by the event loop itself.

paho's network loop does not get a thread: its socket is watched by the
event loop (paho's external-loop callbacks: ``add_reader`` for
``loop_read``, ``add_writer`` while paho has bytes to send, ``loop_misc``
once a second for keepalive). Messages are handed to ``on_messages`` in
batches, on the loop, as they are read: no locks, no cross-thread wake-ups,
and a slow handler pushes back on the broker through TCP by not reading.

The socket paho gets is wrapped (:class:`_PacketReader`, through the same
``SocketLike`` seam paho uses for WebSockets) so that the loop reads the
stream in 64 KiB pieces and takes whole packets off it: QoS 0 and 1
PUBLISH packets (on MQTT 5, those without properties), the bulk of
telemetry, are decoded right there; every other packet is handed to paho's
parser whole. paho on its own would make three system calls per message and
build a message object with a condition variable for each. QoS 1 and 2
messages are acknowledged (paho's manual acks) once handled, that is, once
they are on the bus, not merely received.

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
from fleetmesh.gateway.sdk import Backoff, BackoffConfig

__all__ = ["ClientSettings", "Incoming", "MQTTClient"]

log = logging.getLogger(__name__)

_PAHO_LOG = logging.getLogger("fleetmesh.connectors.mqtt.paho")


class _QuietClosedSocket(logging.Filter):
    """paho logs an ERROR when asked to read once more after the socket closed: routine here."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Client is not connected")


_PAHO_LOG.addFilter(_QuietClosedSocket())

_READ_SIZE = 65536
"""Bytes asked of the kernel per read."""

_PACKETS_PER_TURN = 1000
"""Packets read (and their messages handled) per loop turn before yielding to other tasks."""

_MISC_PERIOD = 1.0
"""Seconds between paho's keepalive checks."""


class _PacketReader:
    """The socket paho is given: it reads the stream itself, a packet at a time, for the event loop.

    The loop's reader (:meth:`MQTTClient._read`) takes whole packets off the
    buffer: the common ones, PUBLISH at QoS 0 and 1 (on MQTT 5, without
    properties), it decodes directly; every other packet it lets paho read,
    by allowing exactly that packet's bytes to paho's ``recv``. So paho's
    parser always starts on a packet boundary and never sees a partial
    packet, and pings, acknowledgements of our publishes, QoS 2 and MQTT 5
    properties stay paho's. QoS 1 and 2 messages, whichever way they came,
    are acknowledged through paho's manual acks once their batch is handled.

    A PUBLISH longer than ``max_packet`` is never buffered whole: its topic
    (and packet id) is kept, the rest dropped as it arrives (:meth:`skip`),
    so a flood of oversized messages cannot grow memory. At QoS 2 the packet
    is replaced by the same PUBLISH without payload (:meth:`replace_head`),
    so that paho still runs the QoS 2 handshake for it.

    One ``recv`` of up to 64 KiB serves a few hundred small messages. A read
    error or the end of the stream is kept and handed to paho on its next
    read, so that paho closes the connection its usual way. Everything else
    (``send``, ``fileno``, ``close``, TLS) is the wrapped socket's.
    """

    __slots__ = ("_allowed", "_error", "_skip", "_sock", "buf", "pos")

    def __init__(self, sock: Any):
        self._sock = sock
        self.buf = bytearray()
        self.pos = 0
        self._allowed = 0
        self._skip = 0
        self._error: BaseException | None = None

    def fill(self) -> bool:
        """Read what the kernel has; False when nothing came (would block, closed or failed)."""
        if self._error is not None:
            return False
        try:
            data = self._sock.recv(_READ_SIZE)
        except (BlockingIOError, ssl.SSLWantReadError, ssl.SSLWantWriteError):
            return False
        except OSError as exc:
            self._error = exc
            return False
        if not data:
            self._error = EOFError()
            return False
        if self._skip:
            dropped = min(self._skip, len(data))
            self._skip -= dropped
            data = data[dropped:]
        if self.pos:
            del self.buf[: self.pos]
            self.pos = 0
        self.buf += data
        return True

    @property
    def failed(self) -> bool:
        """The stream ended or broke: paho's next read will say so."""
        return self._error is not None

    def skip(self, end: int) -> None:
        """Drop the packet at the head, up to ``end``: what is buffered now, the rest as it arrives."""
        if end <= len(self.buf):
            self.pos = end
            return
        self._skip = end - len(self.buf)
        del self.buf[:]
        self.pos = 0

    def replace_head(self, end: int, packet: bytes) -> None:
        """Put ``packet`` in place of the packet at the head, which ends at ``end`` (its bytes not
        buffered yet are dropped as they arrive)."""
        if end <= len(self.buf):
            self.buf[self.pos : end] = packet
            return
        self._skip = end - len(self.buf)
        self.buf[self.pos :] = packet

    def header(self) -> tuple[int, int, int] | None:
        """(first byte, start of the variable header, end) of the packet at the head, whole or not;
        None until its fixed header is in."""
        buf, pos = self.buf, self.pos
        n = len(buf)
        if n - pos < 2:
            return None
        length, mult, i = 0, 1, pos + 1
        while True:
            if i >= n:
                return None
            byte = buf[i]
            length += (byte & 127) * mult
            i += 1
            if byte < 128:
                break
            mult *= 128
            if i - pos > 4:  # a malformed length: paho reads it and reports the protocol error
                return buf[pos], n, n
        return buf[pos], i, i + length

    def allow(self, end: int) -> None:
        """Let paho's ``recv`` take the bytes up to ``end``."""
        self._allowed = end - self.pos

    def recv(self, bufsize: int) -> bytes:
        if self._allowed <= 0:
            if self._error is None:
                raise BlockingIOError
            del self.buf[:]  # a packet cut short by the end of the stream is no packet
            self.pos = 0
            if isinstance(self._error, EOFError):
                return b""
            raise self._error
        take = min(bufsize, self._allowed)
        data = bytes(self.buf[self.pos : self.pos + take])
        self.pos += take
        self._allowed -= take
        return data

    def pending(self) -> int:
        return 0  # nothing for paho's own select loop: the event loop reads

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


class _Client(paho.Client):
    def _create_socket(self) -> Any:
        return _PacketReader(super()._create_socket())


@dataclass(slots=True)
class Incoming:
    """One received message, copied out of paho's object."""

    topic: str
    payload: bytes
    qos: int
    retain: bool
    properties: Properties | None = None
    oversize: int = 0
    """Bytes of a payload longer than the client's ``max_packet``, dropped unread (``payload`` is empty)."""
    mid: int = 0
    """Packet identifier (QoS 1 and 2): the client acknowledges it once the batch is handled."""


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
    will: tuple[str, bytes, int, bool] | None = None
    """(topic, payload, qos, retain) the broker publishes if we vanish."""
    max_packet: int | None = None
    """Publishes (any QoS) longer than this are skipped unbuffered and delivered with ``oversize`` set
    (the broker is not told a Maximum Packet Size: it would drop them uncounted)."""


def _remaining_length(n: int) -> bytes:
    """MQTT's variable-length encoding of a packet's remaining length."""
    out = bytearray()
    while True:
        n, digit = n >> 7, n & 127
        out.append(digit | (128 if n else 0))
        if not n:
            return bytes(out)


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
        self._loop_thread: int | None = None
        self._batch: list[Incoming] = []
        self._oversize_mids: dict[int, int] = {}
        """Sizes of QoS 2 messages handed to paho without their payload, by packet id."""
        self._fd: int | None = None
        self._misc: asyncio.Task[None] | None = None
        self._connack: asyncio.Future[ReasonCode] | None = None
        self._lost: asyncio.Event = asyncio.Event()
        self._acks: dict[int, asyncio.Future[ReasonCode | None]] = {}
        self._given_up: set[int] = set()
        """Packet ids of QoS 1 and 2 publishes whose caller stopped waiting (timed out, cancelled) while the
        connection stayed up: paho's until that connection ends (a late PUBACK still completes them)."""
        self._subscribing: dict[int, list[str]] = {}
        """The filters of each SUBSCRIBE not acknowledged yet, by packet id: the SUBACK's codes are theirs."""
        self._client = self._make_client()

    # ------------------------------------------------------------------ setup

    def _make_client(self) -> paho.Client:
        s = self.settings
        protocol = MQTTProtocolVersion.MQTTv5 if self.v5 else MQTTProtocolVersion.MQTTv311
        kwargs: dict[str, Any] = {"client_id": s.client_id, "protocol": protocol, "reconnect_on_failure": False}
        if not self.v5:
            kwargs["clean_session"] = s.clean_session
        client = _Client(CallbackAPIVersion.VERSION2, **kwargs)
        client.connect_timeout = s.connect_timeout  # the TCP connect and TLS handshake (paho's own is 5 s)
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
        client.manual_ack_set(True)  # acknowledged after handling: see _read
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_publish = self._on_publish
        client.on_subscribe = self._on_subscribe
        client.on_socket_open = self._on_socket_open
        client.on_socket_close = self._on_socket_close
        client.on_socket_register_write = self._on_register_write
        client.on_socket_unregister_write = self._on_unregister_write
        return client

    def subscribe(self, topic_filter: str, qos: int) -> None:
        """Subscribe ``topic_filter`` now (if connected) and after every reconnect."""
        qos = max(qos, self.subscriptions.get(topic_filter, 0))
        self.subscriptions[topic_filter] = qos
        if self.connected:
            self._subscribe([(topic_filter, qos)])

    def _subscribe(self, filters: list[tuple[str, int]]) -> None:
        rc, mid = self._client.subscribe(filters)
        if rc == MQTTErrorCode.MQTT_ERR_SUCCESS and mid is not None:
            self._subscribing[mid] = [f for f, _ in filters]

    # ------------------------------------------------------------------ paho callbacks

    def _on_loop(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn`` on the event loop: now when called there, else soon (connect runs in a worker thread)."""
        loop = self._loop
        if loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            fn(*args)
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: we are shutting down
            loop.call_soon_threadsafe(fn, *args)

    def _on_socket_open(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._on_loop(self._watch, sock.fileno())

    def _on_socket_close(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._on_loop(self._unwatch, sock.fileno())

    def _on_register_write(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._on_loop(self._watch_write, sock.fileno())

    def _on_unregister_write(self, client: paho.Client, userdata: Any, sock: Any) -> None:
        self._on_loop(self._unwatch_write, sock.fileno())

    def _on_connect(
        self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode, properties: Properties | None
    ) -> None:
        if not reason.is_failure and self.subscriptions:
            self._subscribing.clear()  # packet ids are the connection's
            self._subscribe(list(self.subscriptions.items()))
        self._connack_arrived(reason)

    def _on_disconnect(
        self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode, properties: Properties | None
    ) -> None:
        self._on_loop(self._disconnected, str(reason))

    def _on_message(self, client: paho.Client, userdata: Any, msg: paho.MQTTMessage) -> None:
        # the mark goes with the message, delivered or dropped: its packet id is free for the next one
        oversize = self._oversize_mids.pop(msg.mid, 0) if msg.qos == 2 else 0
        try:
            topic = msg.topic
        except UnicodeDecodeError:
            self._drop_bad_topic(msg._topic, msg.qos, msg.mid)
            return
        self._batch.append(
            Incoming(
                topic,
                bytes(msg.payload),
                msg.qos,
                msg.retain,
                msg.properties if self.v5 and not oversize else None,
                oversize=oversize,
                mid=msg.mid,
            )
        )

    def _on_publish(
        self, client: paho.Client, userdata: Any, mid: int, reason: ReasonCode, properties: Properties | None
    ) -> None:
        self._acked(mid, reason)

    def _on_subscribe(
        self, client: paho.Client, userdata: Any, mid: int, reasons: list[ReasonCode], properties: Properties | None
    ) -> None:
        filters = self._subscribing.pop(mid, [])
        for i, rc in enumerate(reasons):
            name = filters[i] if i < len(filters) else None
            if rc.is_failure:
                self.log.error("the broker refused the subscription to %r: %s; its messages will not come", name, rc)
            elif name is not None and rc.value < (asked := self.subscriptions.get(name, 0)):
                self.log.warning(
                    "the broker granted QoS %d for %r, not %d: messages may be lost on the way", rc.value, name, asked
                )

    # ------------------------------------------------------------------ the loop's side of the socket

    def _watch(self, fd: int) -> None:
        assert self._loop is not None
        self._fd = fd
        self._loop.add_reader(fd, self._read)
        if self._misc is None:
            self._misc = self._loop.create_task(self._keepalive())

    def _unwatch(self, fd: int) -> None:
        assert self._loop is not None
        if fd < 0:  # already closed
            return
        self._loop.remove_reader(fd)
        self._loop.remove_writer(fd)
        if self._fd == fd:
            self._fd = None
            if self._misc is not None:
                self._misc.cancel()
                self._misc = None

    def _watch_write(self, fd: int) -> None:
        if self._loop is not None and fd == self._fd:
            self._loop.add_writer(fd, self._client.loop_write)

    def _unwatch_write(self, fd: int) -> None:
        if self._loop is not None and fd >= 0:
            self._loop.remove_writer(fd)

    def _read(self) -> None:
        client = self._client
        reader: Any = client.socket()
        if not isinstance(reader, _PacketReader):
            return
        batch = self._batch
        v5 = self.v5
        limit = self.settings.max_packet
        got_bytes = False
        for _ in range(_PACKETS_PER_TURN):
            head = reader.header()
            if head is not None:
                first, start, end = head
                # (start < end: not a malformed length, which paho must see to report it)
                if (
                    limit is not None
                    and end - reader.pos > limit
                    and first & 0xF0 == 0x30
                    and first & 6 < 6
                    and start < end
                ):
                    if self._oversized(reader, first, start, end):
                        continue
                    head = None  # its topic is not in yet
                elif end > len(reader.buf):
                    head = None
            if head is None:
                if reader.fill():
                    got_bytes = True
                    continue
                if reader.failed:  # paho finds out on its read and closes the connection
                    client.loop_read()
                break
            qos = (first >> 1) & 3
            if first & 0xF0 == 0x30 and qos < 2 and end - start >= 2:  # PUBLISH at QoS 0 or 1, any DUP, RETAIN
                buf = reader.buf
                topic_end = start + 2 + (buf[start] << 8 | buf[start + 1])
                body = topic_end + 2 * qos  # past the packet identifier
                if v5:  # only without properties (no topic alias, no correlation data): paho takes the rest
                    body = body + 1 if body < end and buf[body] == 0 else end + 1
                if body <= end:  # else malformed, or MQTT 5 properties: paho's parser
                    mid = buf[topic_end] << 8 | buf[topic_end + 1] if qos else 0
                    reader.pos = end
                    try:
                        topic = buf[start + 2 : topic_end].decode()
                    except UnicodeDecodeError:
                        self._drop_bad_topic(bytes(buf[start + 2 : topic_end]), qos, mid)
                        continue
                    batch.append(Incoming(topic, bytes(buf[body:end]), qos, bool(first & 1), mid=mid))
                    continue
            reader.allow(end)
            client.loop_read()
            if client.socket() is not reader:  # the connection closed (a protocol error)
                break
        else:  # the budget is spent but bytes are left in the buffer, where the selector cannot see them
            assert self._loop is not None
            self._loop.call_soon(self._read)
        if got_bytes:
            self._heard()
        if batch:
            self._batch = []
            try:
                self.on_messages(batch)
            except Exception:  # not handed over: not acknowledged (the handler isolates each message itself)
                self.log.exception("MQTT message handler failed on a batch of %d", len(batch))
                return
            acked = False
            for m in batch:  # acknowledged once handled (on the bus or counted), not merely received
                if m.qos:
                    client.ack(m.mid, m.qos)
                    acked = True
            if acked and client.want_write():
                client.loop_write()  # now, not a loop turn later: the broker's in-flight window waits on them

    def _heard(self) -> None:
        """Tell paho's keepalive that bytes came: it counts only those its own parser read, and would
        otherwise take a broker streaming messages (its PINGRESP behind them) for a dead one."""
        client = self._client
        with client._msgtime_mutex:
            client._last_bytes_received = paho.time_func()

    def _drop_bad_topic(self, raw: bytes, qos: int, mid: int) -> None:
        """A message whose topic is not UTF-8: logged and dropped, and acknowledged (QoS 1, 2) so
        that the broker's in-flight window does not wait on it."""
        self.log.warning("dropped a message whose topic is not UTF-8: %r", raw[:80])
        if qos:
            self._client.ack(mid, qos)

    def _oversized(self, reader: _PacketReader, first: int, start: int, end: int) -> bool:
        """Skip a PUBLISH longer than ``max_packet``, delivering its topic and size (a QoS 1 or 2 one is
        acknowledged with its batch); False while its topic and packet id are not buffered yet."""
        buf = reader.buf
        if start + 2 > len(buf):
            return False
        topic_end = start + 2 + (buf[start] << 8 | buf[start + 1])
        qos = (first >> 1) & 3
        body = topic_end + 2 * (qos > 0)
        if body > len(buf):
            return False
        mid = buf[topic_end] << 8 | buf[topic_end + 1] if qos else 0
        if qos == 2:  # paho keeps the handshake's state: it gets the message without its payload
            head = bytes(buf[start:body]) + (b"\x00" if self.v5 else b"")  # (MQTT 5: no properties)
            self._oversize_mids[mid] = end - body
            reader.replace_head(end, bytes([first]) + _remaining_length(len(head)) + head)
            return True
        raw = bytes(buf[start + 2 : topic_end])
        reader.skip(end)
        try:
            topic = raw.decode()
        except UnicodeDecodeError:
            self._drop_bad_topic(raw, qos, mid)
            return True
        self._batch.append(Incoming(topic, b"", qos, bool(first & 1), oversize=end - body, mid=mid))
        return True

    async def _keepalive(self) -> None:
        while True:
            await asyncio.sleep(_MISC_PERIOD)
            self._client.loop_misc()

    def _connack_arrived(self, reason: ReasonCode) -> None:
        if self._connack is not None and not self._connack.done():
            self._connack.set_result(reason)

    def _disconnected(self, reason: str) -> None:
        self._lost.set()
        self.connected = False
        if self._connack is not None and not self._connack.done():
            self._connack.set_exception(BrokerConnectError(f"connection closed before CONNACK: {reason}"))
        self._forget_publishes({*self._acks, *self._given_up})
        for fut in self._acks.values():
            if not fut.done():
                fut.set_exception(NotConnectedError(f"connection lost before the broker acknowledged ({reason})"))
        self._acks.clear()
        self._given_up.clear()

    def _forget_publishes(self, mids: set[int]) -> None:
        """Take publishes we no longer wait for out of paho's queue: paho sends every unacknowledged QoS 1
        and 2 publish again after a reconnect, and a command answered ``unreachable`` or ``timeout`` must
        not reach its robot later (an egress's buffer sends its own again)."""
        client = self._client
        with client._out_message_mutex:
            for mid in mids:
                client._out_messages.pop(mid, None)

    def _acked(self, mid: int, reason: ReasonCode) -> None:
        self._given_up.discard(mid)
        fut = self._acks.pop(mid, None)
        if fut is not None and not fut.done():
            fut.set_result(reason)

    # ------------------------------------------------------------------ lifecycle

    async def connect(self) -> None:
        """Connect once and wait for a successful CONNACK; raise BrokerConnectError otherwise."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        s = self.settings
        self._lost.clear()
        self._connack = self._loop.create_future()
        kwargs: dict[str, Any] = {}
        if self.v5:
            kwargs["clean_start"] = s.clean_session
        try:  # a blocking TCP connect and TLS handshake: off the loop
            await self._loop.run_in_executor(
                None, lambda: self._client.connect(s.address.host, s.address.port, s.keepalive, **kwargs)
            )
        except (OSError, ssl.SSLError, ValueError) as exc:
            await self._drop()
            raise BrokerConnectError(f"cannot connect to {s.address.url}: {exc}") from exc
        try:
            async with asyncio.timeout(s.connect_timeout):
                reason = await self._connack
        except TimeoutError:
            await self._drop()
            raise BrokerConnectError(f"no CONNACK from {s.address.url} within {s.connect_timeout} s") from None
        except BrokerConnectError:
            await self._drop()
            raise
        if reason.is_failure:
            await self._drop()
            raise BrokerConnectError(f"{s.address.url} refused the connection: {reason}")
        self.connected = True
        self.connects += 1
        self._oversize_mids.clear()  # packet ids are the connection's: a resent message is marked again

    async def _drop(self) -> None:
        """Close the socket, politely when it is still up (a DISCONNECT first, so no last will)."""
        self.connected = False
        if self._client.socket() is None:
            return
        if self._client.disconnect() == MQTTErrorCode.MQTT_ERR_SUCCESS:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await self._lost.wait()
        sock = self._client.socket()
        if sock is not None:  # the DISCONNECT could not be written: close it ourselves
            self._unwatch(sock.fileno())
            with contextlib.suppress(OSError):
                sock.close()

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
            await self._drop()
            self._notify(False, f"connection to {self.settings.address.url} lost")
            await backoff.wait()

    def _notify(self, up: bool, reason: str) -> None:
        if self.on_connection is not None:
            try:
                self.on_connection(up, reason)
            except Exception:
                self.log.exception("MQTT connection handler failed")

    async def close(self) -> None:
        """Disconnect cleanly."""
        await self._drop()

    # ------------------------------------------------------------------ publish

    async def publish(
        self,
        topic: str,
        payload: bytes | str,
        qos: int = 0,
        retain: bool = False,
        properties: Properties | None = None,
        timeout: float = 10.0,
    ) -> None:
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
            async with asyncio.timeout(timeout):
                reason = await fut
        except TimeoutError:
            raise PublishError(f"the broker did not acknowledge the publish to {topic} within {timeout} s") from None
        finally:
            if self._acks.pop(info.mid, None) is not None:  # given up (timed out, cancelled), still connected
                self._given_up.add(info.mid)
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
