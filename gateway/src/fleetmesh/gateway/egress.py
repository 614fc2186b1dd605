"""Egress: the robots a platform may read, re-published to it in its own protocol, and its commands taken back.

A platform block with an ``egress:`` names an egress plugin by ``type``
(``mqtt`` from fleetmesh-connector-mqtt, ``webhook`` from
fleetmesh-connector-rest); its ``Config`` (an :class:`EgressConfig` subclass)
validates the rest of the block. An egress plugin subclasses :class:`Egress`::

    class MyEgress(Egress):
        type_name = "my"
        Config = MyEgressConfig

        def encode(self, key, model):            # one bus message -> what the platform gets
            return [(topic, payload_bytes)]
        async def open(self): ...                # connect; set self.up(True/False) as the link comes and goes
        async def deliver(self, items): ...      # send, in order; raise EgressUnavailable when the platform is away
        async def close_transport(self): ...

The pipeline, the same for every egress:

1. Every message the gateway publishes (``source: local``, the default) or
   every message on the bus (``source: bus``: the union of all gateways) of a
   robot the platform may ``read``, of the kinds in ``streams``, is encoded.
2. Encoded rows are gathered in memory for ``buffer.flush_interval`` and
   appended to the platform's :class:`~fleetmesh.gateway.buffer.DiskBuffer`
   (SQLite, bounded, counted overflow).
3. A sender delivers the oldest rows, in order, in batches; a row is deleted
   only once delivered. While the platform is away rows accumulate on disk and
   are replayed in order when it returns (at-least-once: a batch cut by a lost
   connection is sent again).

Commands from the platform (an MQTT topic, an HTTP endpoint) go through
:meth:`EgressContext.command`: the platform is the issuer and its permissions
apply exactly as on the bus; a local robot is dispatched through its
connector's :meth:`~fleetmesh.gateway.connector.ConnectorContext.dispatch`, a
robot of another gateway through the bus (whose gateway checks again).

Exceptions: :class:`EgressError` is the root; :class:`EgressUnavailable`
when the platform cannot be reached now (the rows stay buffered).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import sqlite3
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

from pydantic import BaseModel, ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.backoff import Backoff
from fleetmesh.gateway.buffer import DiskBuffer, Row
from fleetmesh.gateway.bus import Message, QueryError, encoding_for
from fleetmesh.gateway.configmodels import BufferConfig, EgressConfig, PlatformConfig, Stream
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.gateway.routing import credentials
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    OccupancyGrid,
    Presence,
    RobotState,
    Telemetry,
)

if TYPE_CHECKING:
    from fleetmesh.gateway.connector import ConnectorContext
    from fleetmesh.gateway.runtime import Gateway

__all__ = [
    "BufferConfig",
    "Egress",
    "EgressConfig",
    "EgressContext",
    "EgressError",
    "EgressUnavailable",
    "Stream",
    "open_egress",
    "start_egress",
]

log = logging.getLogger(__name__)

_MODELS: dict[str, type[BaseModel]] = {"state": RobotState, "presence": Presence, "telemetry": Telemetry,
                                       "map": OccupancyGrid}


class EgressError(Exception):
    """Root of the egress errors."""


class EgressUnavailable(EgressError):
    """The platform cannot be reached now; what was being delivered stays buffered."""


class EgressContext:
    """What the runtime gives an egress: its platform, the gateway, the buffer and the command path."""

    def __init__(self, gateway: Gateway, platform: PlatformConfig, config: EgressConfig):
        self.gateway = gateway
        self.platform = platform
        self.config = config
        self.bus = gateway.bus
        self.log = logging.getLogger(f"fleetmesh.egress.{platform.id}")
        self.ratelog = RateLimitedLog(self.log, gateway.config.gateway.log_interval)
        self.commands: Counter[str] = Counter()
        self.buffer = DiskBuffer(self._buffer_path(), max_rows=config.buffer.max_rows,
                                 max_bytes=config.buffer.max_bytes, overflow=config.buffer.overflow,
                                 log=self.log, log_interval=gateway.config.gateway.log_interval)

    def _buffer_path(self) -> Path:
        cfg = self.gateway.config
        base = cfg.path.parent if cfg.path.name and not str(cfg.path).startswith("<") else Path.cwd()
        raw = self.config.buffer.path or f"fleetmesh-buffer/{cfg.gateway.id}-{self.platform.id}.sqlite"
        path = Path(raw).expanduser()
        return path if path.is_absolute() else base / path

    def may_read(self, fleet: str, robot_id: str) -> bool:
        """Whether the platform may read this robot."""
        return self.gateway.authorizer.may_read(self.platform.id, fleet, robot_id)

    async def command(self, payload: bytes | Command) -> CommandReply:
        """Carry out a command from the platform (issuer: the platform) and return its reply."""
        pid = self.platform.id
        if isinstance(payload, Command):
            command = payload
        else:
            try:
                command = Command.model_validate_json(payload)
            except ValidationError as exc:
                err = exc.errors()[0]
                self.commands["rejected"] += 1
                return CommandReply(id="?", status=CommandStatus.REJECTED,
                                    message=f"malformed command: {'.'.join(map(str, err['loc']))}: {err['msg']}")
        command.issuer = pid
        why = self.gateway.authorizer.permitted(command, pid) if self.gateway.authorizer.platforms else None
        if why is not None:
            self.log.warning("refused command %s from %s to %s/%s: %s", command.id, pid, command.fleet,
                             command.robot_id, why)
            result = CommandReply(id=command.id, robot_id=command.robot_id, fleet=command.fleet,
                                  status=CommandStatus.REJECTED, message=f"not permitted: {why}")
        else:
            result = await self._route(command)
        self.commands[result.status.value] += 1
        return result

    async def _route(self, command: Command) -> CommandReply:
        data = command.model_dump_json(exclude_none=True).encode()
        attachment = credentials(self.platform)
        for context in self.gateway.contexts.values():
            handle = context.robots.get((command.fleet, command.robot_id))
            if handle is not None:
                return await context.dispatch(handle, data, attachment)
        timeout = self.gateway.config.gateway.command_timeout + 1.0
        try:
            replies = await self.bus.get(keys.cmd(command.fleet, command.robot_id), data, timeout=timeout,
                                         encoding=encoding_for(Command), attachment=attachment)
        except QueryError as exc:
            return CommandReply(id=command.id, robot_id=command.robot_id, fleet=command.fleet,
                                status=CommandStatus.FAILED, message=str(exc))
        if not replies:
            return CommandReply(id=command.id, robot_id=command.robot_id, fleet=command.fleet,
                                status=CommandStatus.UNREACHABLE,
                                message=f"no gateway serves {command.fleet}/{command.robot_id}")
        return replies[0].model(CommandReply)


EgressConfigT = TypeVar("EgressConfigT", bound="EgressConfig")
"""The config model of an egress plugin (its ``Config``)."""


class Egress(Generic[EgressConfigT]):
    """Base class of egress plugins; see the module docstring. ``class MyEgress(Egress[MyConfig])``
    types ``self.config`` as the plugin's own config model."""

    type_name: ClassVar[str] = ""
    Config: ClassVar[type[EgressConfig]] = EgressConfig

    def __init__(self, platform: PlatformConfig, config: EgressConfigT, context: EgressContext):
        self.platform = platform
        self.config: EgressConfigT = config
        self.context = context
        self.buffer = context.buffer
        self.log = context.log
        self.connected = False
        self._pending: list[tuple[str, bytes]] = []
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._unhook: list[Callable[[], None]] = []
        self._streams = set(config.streams)
        self.encode_errors = 0

    # ------------------------------------------------------------------ for subclasses

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        """What the platform gets for one bus message: ``(topic, payload)`` rows ([] for nothing)."""
        raise NotImplementedError

    async def open(self) -> None:
        """Start the transport (connections run in background tasks via :meth:`spawn`)."""

    async def deliver(self, items: list[tuple[str, bytes]]) -> None:
        """Send rows in order; return only when all were accepted; raise EgressUnavailable otherwise."""
        raise NotImplementedError

    async def close_transport(self) -> None:
        """Stop the transport."""

    def up(self, connected: bool, reason: str = "") -> None:
        """Report the link to the platform up or down (the sender waits while it is down)."""
        if connected != self.connected:
            (self.log.info if connected else self.log.warning)(
                "platform %s %s%s", self.platform.id, "reachable" if connected else "unreachable",
                f": {reason}" if reason else "")
        self.connected = connected
        if connected:
            self._wake.set()

    def spawn(self, coro: Any, name: str) -> asyncio.Task[None]:
        """Run a background task, cancelled by :meth:`close`."""
        task = asyncio.create_task(coro, name=f"egress {self.platform.id}: {name}")
        task.add_done_callback(self._task_ended)
        self._tasks.append(task)
        return task

    def _task_ended(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            self.log.error("%s stopped: %r", task.get_name(), task.exception())

    # ------------------------------------------------------------------ pipeline

    async def start(self) -> None:
        """Open the buffer, hook the source, start the transport and the sender."""
        try:
            self.buffer.open()
        except (sqlite3.Error, OSError) as exc:  # the file is named: neither error says which it was
            raise OSError(f"buffer {self.buffer.path}: {exc}") from exc
        gw = self.context.gateway
        if self.config.source == "local":
            for ctx in gw.contexts.values():
                self.attach(ctx)
        else:
            sub = gw.bus.subscribe(f"{keys.ROBOT}/**", self._on_bus)
            self._unhook.append(lambda: gw.bus.undeclare(sub))
        await self.open()
        self.spawn(self._flusher(), "flush")
        self.spawn(self._sender(), "send")
        if len(self.buffer):
            self._wake.set()

    def attach(self, context: ConnectorContext) -> None:
        """Hear what a connector publishes (a ``source: local`` egress; one started later too), until closed."""
        if self.config.source == "local":
            context.on_publish.append(self._on_publish)
            self._unhook.append(functools.partial(context.on_publish.remove, self._on_publish))

    def _on_publish(self, key: str, model: BaseModel, data: bytes) -> None:
        parsed = keys.parse_robot_key(key)
        if parsed is None or parsed.kind not in self._streams or not self.context.may_read(parsed.fleet,
                                                                                           parsed.robot_id):
            return
        try:
            rows = self.encode(key, model)
        except Exception as exc:
            self.encode_errors += 1
            self.context.ratelog.warning("encode", "cannot encode %s for %s: %s", key, self.platform.id, exc)
            return
        self._pending.extend(rows)

    def _on_bus(self, msg: Message) -> None:
        parsed = keys.parse_robot_key(msg.key)
        if parsed is None or msg.deleted or parsed.kind not in self._streams:
            return
        if not self.context.may_read(parsed.fleet, parsed.robot_id):
            return
        try:
            model = msg.model(_MODELS[parsed.kind])
        except (ValueError, KeyError) as exc:
            self.encode_errors += 1
            self.context.ratelog.warning("decode", "unreadable %s: %s", msg.key, exc)
            return
        self._on_publish(msg.key, model, msg.payload)

    def flush(self) -> None:
        """Move what was gathered in memory to the disk buffer now (what cannot be written is counted lost)."""
        if self._pending:
            pending, self._pending = self._pending, []
            self.buffer.append(pending)
            self._wake.set()

    async def _flusher(self) -> None:
        interval = self.config.buffer.flush_interval
        while True:
            await asyncio.sleep(interval)
            try:
                self.flush()
            except Exception as exc:  # a bug, not a disk error (the buffer counts those): keep flushing
                self.context.ratelog.error("flush", "cannot write the buffer of %s: %r", self.platform.id, exc)

    async def _sender(self) -> None:
        backoff = Backoff(self.config.backoff)
        while True:
            await self._wake.wait()
            if not self.connected:
                self._wake.clear()
                continue
            try:
                rows: list[Row] = self.buffer.peek(self.config.buffer.batch)
                if not rows:
                    self._wake.clear()
                    continue
                await self.deliver([(topic, bytes(payload)) for _, topic, payload in rows])
                self.buffer.ack(rows)
            except EgressUnavailable as exc:
                self.context.ratelog.warning("deliver", "cannot deliver to %s (%d buffered): %s",
                                             self.platform.id, len(self.buffer), exc)
            except Exception as exc:  # a read error of the buffer or a bug in deliver(): retry, never die
                self.context.ratelog.error("send", "sending to %s failed (%d buffered): %r", self.platform.id,
                                           len(self.buffer), exc)
            else:
                backoff.reset()
                continue
            await backoff.wait()

    # ------------------------------------------------------------------ lifecycle

    def stats(self) -> dict[str, Any]:
        """JSON-ready counters (served in the gateway's stats under ``egress``)."""
        return {"type": self.type_name, "connected": self.connected, "buffer": self.buffer.as_dict(),
                "encode_errors": self.encode_errors, "commands": dict(self.context.commands)}

    async def close(self) -> None:
        """Stop intake, write what is pending, stop the sender and the transport, close the buffer."""
        for unhook in self._unhook:
            with contextlib.suppress(Exception):
                unhook()
        self._unhook.clear()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        try:
            self.flush()
        except Exception as exc:
            self.log.error("cannot write the buffer of %s: %r", self.platform.id, exc)
        try:
            await self.close_transport()
        finally:
            self.buffer.close()


async def open_egress(gateway: Gateway, platform: PlatformConfig) -> Egress[Any] | None:
    """Start the egress of one platform (None when it has none); on failure it is closed again and
    :class:`~fleetmesh.gateway.runtime.StartError` names the platform. At start and on a reload."""
    cfg = platform.egress
    if cfg is None:
        return None
    cls = gateway.registry.egresses[cfg.type]
    egress = cls(platform, cfg, EgressContext(gateway, platform, cfg))
    started = time.monotonic()
    try:
        await egress.start()
    except BaseException as exc:
        await egress.close()
        if isinstance(exc, Exception):
            from fleetmesh.gateway.runtime import StartError  # runtime imports this module

            raise StartError(f"platform {platform.id}: egress {cfg.type}: {exc}") from exc
        raise
    log.info("egress %s for platform %s up in %.2f s", cfg.type, platform.id, time.monotonic() - started)
    return egress


async def start_egress(gateway: Gateway) -> list[Egress[Any]]:
    """Start the egress of every platform that has one; returns them (closed on stop)."""
    out: list[Egress[Any]] = []
    for platform in gateway.config.platforms:
        try:
            egress = await open_egress(gateway, platform)
        except BaseException:
            for e in out:
                await e.close()
            raise
        if egress is not None:
            out.append(egress)
    return out
