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
   The runtime's tap (:mod:`fleetmesh.gateway.contracts.tap`) asks kind and permission
   first: what the platform does not take is never decoded for it.
2. Encoded rows are gathered in memory for ``buffer.flush_interval`` and
   appended to the platform's :class:`~fleetmesh.gateway.infra.buffer.DiskBuffer`
   (SQLite, bounded, counted overflow).
3. A sender delivers the oldest rows, in order, in batches; a row is deleted
   only once delivered. While the platform is away rows accumulate on disk and
   are replayed in order when it returns (at-least-once: a batch cut by a lost
   connection is sent again).

Commands from the platform (an MQTT topic, an HTTP endpoint) go through
:meth:`EgressContext.command`, into the gateway's one command path
(:mod:`fleetmesh.gateway.contracts.commands`): the platform is the issuer and its
permissions apply exactly as on the bus; the command is parsed and authorised
once and goes, as it is, to the local robot's connector or over the bus to the
gateway that serves it (which checks again). An egress that overrides
:meth:`Egress.on_command` also sees every command sent to a robot its platform
may read, whoever sent it.

Exceptions: :class:`EgressError` is the root; :class:`EgressUnavailable`
when the platform cannot be reached now (the rows stay buffered).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, Generic, TypeVar

from pydantic import BaseModel

from fleetmesh.gateway.backoff import Backoff
from fleetmesh.gateway.configmodels import BufferConfig, EgressConfig, PlatformConfig, Stream
from fleetmesh.gateway.contracts.commands import CommandObserver, CommandPath
from fleetmesh.gateway.contracts.tap import PublishTap
from fleetmesh.gateway.errors import contained, plugin_code
from fleetmesh.gateway.infra.buffer import DiskBuffer, Row
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.routing import Authorizer
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import Command, CommandReply

__all__ = [
    "BufferConfig",
    "Egress",
    "EgressConfig",
    "EgressContext",
    "EgressError",
    "EgressUnavailable",
    "Stream",
]

log = logging.getLogger(__name__)


class EgressError(Exception):
    """Root of the egress errors."""


class EgressUnavailable(EgressError):
    """The platform cannot be reached now; what was being delivered stays buffered."""


class EgressContext:
    """What the runtime gives an egress, and no more: its platform and config, the bus, its buffer and logs,
    the platform's read and command permissions, the command path and the publish tap.

    It holds no reference to the gateway: an egress reaches robots only as its platform may.
    """

    def __init__(
        self,
        platform: PlatformConfig,
        config: EgressConfig,
        *,
        bus: Bus,
        commands: CommandPath,
        tap: PublishTap,
        authorizer: Authorizer,
        gateway_id: str,
        log_interval: float,
        buffer_path: Path,
    ):
        self.platform = platform
        self.config = config
        self.bus = bus
        """The gateway's bus (an egress that reads it whole, like the dashboard)."""
        self.gateway_id = gateway_id
        self.log_interval = log_interval
        self.log = logging.getLogger(f"fleetmesh.egress.{platform.id}")
        self.ratelog = RateLimitedLog(self.log, log_interval)
        self.commands: Counter[str] = Counter()
        """The platform's commands by outcome (``rejected``, ``succeeded``, ...)."""
        self.buffer = DiskBuffer(
            buffer_path,
            max_rows=config.buffer.max_rows,
            max_bytes=config.buffer.max_bytes,
            overflow=config.buffer.overflow,
            log=self.log,
            log_interval=log_interval,
        )
        self._path = commands
        self._tap = tap
        self._authorizer = authorizer

    def may_read(self, fleet: str, robot_id: str) -> bool:
        """Whether the platform may read this robot."""
        return self._authorizer.may_read(self.platform.id, fleet, robot_id)

    def permitted(self, command: Command) -> str | None:
        """Whether the platform may send this command: None when it may, else why not (nothing is sent)."""
        return self._authorizer.permitted(command, self.platform.id)

    async def command(self, payload: bytes | Command) -> CommandReply:
        """Carry out a command from the platform (issuer: the platform) and return its reply. A Command
        goes through as it is; bytes are parsed once. Counted in :attr:`commands` by outcome."""
        result = await self._path.from_platform(self.platform, payload, self.ratelog)
        self.commands[result.status.value] += 1
        return result

    def actions_of(self, fleet: str, robot_id: str) -> list[str] | None:
        """The actions the robot's connector takes, when this gateway serves it and can tell."""
        handle = self._path.robot(fleet, robot_id)
        return handle.context.connector.actions_of(handle) if handle is not None else None

    def listen(
        self, hear: Callable[[str, BaseModel], None], unreadable: Callable[[], None] | None = None
    ) -> Callable[[], None]:
        """Have ``hear(key, model)`` called for every message of the egress's ``source`` and ``streams`` of a
        robot the platform may read (filtered before anything is decoded); ``unreadable()`` for one of those
        that does not decode (logged by the tap). Returns what stops it."""
        return self._tap.listen(self.config.source, self.config.streams, self.may_read, hear, unreadable)

    def observe(self, observer: CommandObserver) -> Callable[[], None]:
        """Have ``observer(command, reply)`` called for commands sent to robots the platform may read
        (``reply`` None when the command sets off); returns what stops it."""
        return self._path.observe(self.may_read, observer)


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
                "platform %s %s%s",
                self.platform.id,
                "reachable" if connected else "unreachable",
                f": {reason}" if reason else "",
            )
        self.connected = connected
        if connected:
            self._wake.set()

    def spawn(self, coro: Any, name: str) -> asyncio.Task[None]:
        """Run a background task, cancelled by :meth:`close`."""
        task = asyncio.create_task(contained(coro), name=f"egress {self.platform.id}: {name}")
        task.add_done_callback(self._task_ended)
        self._tasks.append(task)
        return task

    def _task_ended(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            self.log.error("%s stopped: %r", task.get_name(), task.exception())

    # ------------------------------------------------------------------ pipeline

    def on_command(self, command: Command, reply: CommandReply | None) -> None:
        """A command to a robot the platform may read, from anyone: ``reply`` None when it sets off, then its
        outcome. Override to use it (only an overriding egress is told)."""

    async def start(self) -> None:
        """Open the buffer, hook the source, start the transport and the sender."""
        try:
            self.buffer.open()
        except (sqlite3.Error, OSError) as exc:  # the file is named: neither error says which it was
            raise OSError(f"buffer {self.buffer.path}: {exc}") from exc
        self._unhook.append(self.context.listen(self._on_publish, self._unreadable))
        if type(self).on_command is not Egress.on_command:
            self._unhook.append(self.context.observe(self.on_command))
        await self.open()
        self.spawn(self._flusher(), "flush")
        self.spawn(self._sender(), "send")
        if len(self.buffer):
            self._wake.set()

    def _unreadable(self) -> None:
        self.encode_errors += 1

    def _on_publish(self, key: str, model: BaseModel) -> None:
        """One message the platform takes (the tap checked its kind and the platform's read permission)."""
        try:
            with plugin_code():  # its sys.exit() went to the connector that published, a crash of that one
                rows = self.encode(key, model)
        except Exception as exc:
            self.encode_errors += 1
            self.context.ratelog.warning("encode", "cannot encode %s for %s: %s", key, self.platform.id, exc)
            return
        self._pending.extend(rows)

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
                self.context.ratelog.warning(
                    "deliver", "cannot deliver to %s (%d buffered): %s", self.platform.id, len(self.buffer), exc
                )
            except Exception as exc:  # a read error of the buffer or a bug in deliver(): retry, never die
                self.context.ratelog.error(
                    "send", "sending to %s failed (%d buffered): %r", self.platform.id, len(self.buffer), exc
                )
            else:
                backoff.reset()
                continue
            await backoff.wait()

    # ------------------------------------------------------------------ lifecycle

    def stats(self) -> dict[str, Any]:
        """JSON-ready counters (served in the gateway's stats under ``egress``)."""
        return {
            "type": self.type_name,
            "connected": self.connected,
            "buffer": self.buffer.as_dict(),
            "encode_errors": self.encode_errors,
            "commands": dict(self.context.commands),
        }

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
