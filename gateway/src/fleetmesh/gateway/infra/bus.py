"""A thin asyncio layer over one Zenoh session.

Zenoh calls back on its own threads; every callback here is handed to the
event loop with ``loop.call_soon_threadsafe`` so that user code only ever runs
on the loop. Blocking Zenoh calls (open, get, close) run in the default
executor. Puts use congestion control BLOCK: the bus carries robot state, and
losing it silently under load is worse than a brief stall.

With ``bus.history: N`` (N > 0), :meth:`Bus.publish` goes through one Zenoh
advanced publisher per key (declared on first use, then cached): it keeps the
key's last N samples, numbers them (sample miss detection) and announces
itself (publisher detection), so an advanced subscriber
(:meth:`Bus.subscribe_advanced`) that missed samples over a short outage, or
joined late, gets them back from that cache. With ``history: 0`` it is a plain
Zenoh publisher per key, also declared once and reused.

A queryable that acts (a robot's ``cmd``, a service's request) is declared
``exact=True``: a query whose key expression has a wildcard (``*``, ``**``,
``$*``) merely intersects its key and would slip past an access-control rule
written for that key, so it is refused with an error reply
``{"status": "rejected", "error": ...}``, counted and logged (rate-limited).

Exceptions: :class:`BusError` is the root; :class:`QueryError` when a get is
answered with an error.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from dataclasses import dataclass
from datetime import timedelta
from typing import TYPE_CHECKING, Any, TypeAlias, TypeVar

import zenoh
import zenoh.ext
from pydantic import BaseModel

from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.errors import contained
from fleetmesh.gateway.lang.encoded import Encoded, to_json
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import MESSAGES

__all__ = ["Bus", "BusError", "Message", "QueryError", "decode", "encoding_for", "is_concrete", "zenoh_config"]

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    Declared: TypeAlias = (
        zenoh.Subscriber[None] | zenoh.ext.AdvancedSubscriber[None] | zenoh.Queryable[None] | zenoh.LivelinessToken
    )
    """What the bus declares for its caller, until :meth:`Bus.undeclare`."""

M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")

_ENCODING_OF: dict[type[BaseModel], zenoh.Encoding] = {
    cls: zenoh.Encoding.APPLICATION_JSON.with_schema(f"fleetmesh.{name}") for name, cls in MESSAGES.items()
}


_JSON = zenoh.Encoding.APPLICATION_JSON
_BLOCK = zenoh.CongestionControl.BLOCK


class BusError(Exception):
    """Root of the bus's errors."""


class QueryError(BusError):
    """A get was answered with an error reply."""


def is_concrete(keyexpr: str | zenoh.KeyExpr) -> bool:
    """Whether a key expression names one key: no ``*``, ``**`` or ``$*`` (every wildcard has a ``*``)."""
    return "*" not in str(keyexpr)


def encoding_for(model: type[BaseModel]) -> zenoh.Encoding:
    """``application/json;fleetmesh.<schema>`` for a schema model, plain JSON otherwise."""
    return _ENCODING_OF.get(model, _JSON)


def zenoh_config(config: BusConfig) -> zenoh.Config:
    """Translate a BusConfig into a Zenoh config (raw ``zenoh:`` keys merged last)."""
    conf: dict[str, Any] = {
        "mode": config.mode,
        "scouting": {
            "multicast": {"enabled": config.multicast_scouting},
            "gossip": {"enabled": config.gossip_scouting},
        },
        "listen": {"endpoints": list(config.listen)},
        "connect": {"endpoints": list(config.connect)},
    }
    _merge(conf, config.zenoh)
    return zenoh.Config.from_json5(json.dumps(conf))


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> None:
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


@dataclass(frozen=True, slots=True)
class Message:
    """A received sample, copied out of Zenoh's objects."""

    key: str
    payload: bytes
    encoding: str
    deleted: bool = False

    def json(self) -> Any:
        """The payload parsed as JSON."""
        return json.loads(self.payload)

    def model(self, cls: type[M]) -> M:
        """The payload validated as ``cls``."""
        return cls.model_validate_json(self.payload)


def _message(sample: zenoh.Sample) -> Message:
    return Message(
        str(sample.key_expr),
        sample.payload.to_bytes(),
        str(sample.encoding),
        sample.kind == zenoh.SampleKind.DELETE,
    )


def _reply(reply: zenoh.Reply) -> Message | str:
    """A query's reply copied out of Zenoh's objects: the Message, or the text of an error reply."""
    if reply.ok is not None:
        return _message(reply.ok)
    return reply.err.payload.to_string() if reply.err is not None else "an empty reply"


def decode(payload: bytes | Message, cls: type[M]) -> M:
    """Validate a payload (or a Message) as ``cls``."""
    raw = payload.payload if isinstance(payload, Message) else payload
    return cls.model_validate_json(raw)


Handler = Callable[[Message], Awaitable[None] | None]


class Bus:
    """One Zenoh session used from asyncio: ``async with Bus(config) as bus: ...``."""

    def __init__(self, config: BusConfig | None = None):
        self.config = config or BusConfig()
        self.session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._declared: dict[int, Declared] = {}  # by id(): undeclaring one of thousands is O(1)
        self._leaving = False
        self._tasks: set[asyncio.Task[Any]] = set()
        self._publishers: dict[str, Any] = {}
        self._history = self.config.history
        self.rejected_wildcards: Counter[str] = Counter()
        """Wildcard queries refused by ``exact`` queryables, by the queryable's key expression."""
        self._ratelog = RateLimitedLog(log, 10.0)

    # ------------------------------------------------------------------ lifecycle

    async def open(self) -> Bus:
        """Open the session (idempotent)."""
        if self.session is None:
            self._loop = asyncio.get_running_loop()
            try:  # a bad endpoint fails in zenoh_config already
                conf = zenoh_config(self.config)
                self.session = await self._loop.run_in_executor(None, zenoh.open, conf)
            except Exception as exc:
                raise BusError(f"cannot open the Zenoh session: {exc}") from exc
        return self

    def leaving(self) -> None:
        """The session is about to close: :meth:`undeclare` from now on leaves each entity to the close.

        Zenoh's undeclare of one entity takes longer the more the session holds (measured: 16,000
        publishers and tokens undeclared one by one, 15.8 s; the session's close, 0.2 s): a gateway of
        10,000 robots took minutes to stop, past systemd's stop timeout. Dropping the last reference
        to a Zenoh object undeclares it too, so what is undeclared now is kept until the close."""
        self._leaving = True

    async def close(self) -> None:
        """Close the session, and with it everything declared on it (see :meth:`leaving`)."""
        if self.session is None:
            return
        self._leaving = True
        for task in list(self._tasks):
            task.cancel()
        session, self.session = self.session, None
        assert self._loop is not None
        await self._loop.run_in_executor(None, session.close)
        # only now: dropping these objects earlier would undeclare each on its own (see leaving())
        self._publishers.clear()
        self._declared.clear()

    async def __aenter__(self) -> Bus:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self._session.info.zid())

    @property
    def _session(self) -> zenoh.Session:
        if self.session is None:
            raise BusError("the bus is not open")
        return self.session

    # ------------------------------------------------------------------ threading

    def _dispatch(self, handler: Callable[[Any], Awaitable[None] | None], msg: Any) -> None:
        """Runs on the loop: call the handler, scheduling it when it is a coroutine."""
        try:
            result = handler(msg)
        except BaseException as exc:  # a plugin's SystemExit raised here ends the loop: its fault stays its own
            log.error("bus handler failed", exc_info=exc)
            return
        if asyncio.iscoroutine(result):
            task = asyncio.ensure_future(contained(result))
            self._tasks.add(task)
            task.add_done_callback(functools.partial(self._task_done, result))

    def _task_done(self, coro: Coroutine[Any, Any, Any], task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            # cancelled by close() before it ran: the handler's coroutine never started ("never awaited")
            coro.close()
        elif task.exception() is not None:
            log.error("bus handler failed", exc_info=task.exception())

    def _to_loop(
        self, handler: Callable[[T], Awaitable[None] | None], convert: Callable[[Any], T]
    ) -> Callable[[Any], None]:
        loop = self._loop
        assert loop is not None

        def callback(obj: Any) -> None:
            try:  # noqa: SIM105 (hot path: a bare try costs nothing, contextlib.suppress does)
                loop.call_soon_threadsafe(self._dispatch, handler, convert(obj))
            except RuntimeError:  # the loop closed while Zenoh still delivered
                pass

        return callback

    # ------------------------------------------------------------------ pub/sub

    def put(self, key: str, payload: bytes | str, *, encoding: zenoh.Encoding | None = None) -> None:
        """Publish raw bytes at ``key``."""
        self._session.put(key, payload, encoding=encoding or _JSON, congestion_control=_BLOCK)

    def publish(self, key: str, message: BaseModel | Encoded[Any]) -> bytes:
        """Publish a schema message (a model, or its JSON already) with its schema-named encoding;
        returns the bytes sent.

        Through the key's publisher, declared on first use; with ``history`` on, an advanced publisher
        (recoverable by advanced subscribers).
        """
        data = message.data if isinstance(message, Encoded) else to_json(message)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publisher(key, encoding_for(message.kind if isinstance(message, Encoded) else type(message)))
        pub.put(data)
        return data

    def _publisher(self, key: str, encoding: zenoh.Encoding) -> Any:
        """The key's publisher, declared once and reused (no key expression resolved per put)."""
        if self._history:
            return self._advanced_publisher(key, encoding)
        pub = self._session.declare_publisher(key, encoding=encoding, congestion_control=_BLOCK)
        self._publishers[key] = pub
        return pub

    def _advanced_publisher(self, key: str, encoding: zenoh.Encoding) -> Any:
        pub = zenoh.ext.declare_advanced_publisher(
            self._session,
            key,
            encoding=encoding,
            congestion_control=_BLOCK,
            cache=zenoh.ext.CacheConfig(self._history),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(),  # type: ignore[call-arg]
            publisher_detection=True,
        )
        self._publishers[key] = pub
        return pub

    def forget_publisher(self, key: str) -> None:
        """Undeclare the publisher of ``key`` (a robot removed for good); an advanced one's cache goes too."""
        if self._leaving:
            return  # it goes with the close (see leaving())
        pub = self._publishers.pop(key, None)
        if pub is not None:
            with contextlib.suppress(Exception):
                pub.undeclare()

    def subscribe_advanced(
        self, keyexpr: str, handler: Handler, *, history: bool = True, recovery_period: float | None = 1.0
    ) -> Declared:
        """Like :meth:`subscribe`, but recovering from the publishers' caches: what was missed over a short
        outage (sequence gaps, and every ``recovery_period`` seconds a query for the latest) and, with
        ``history``, what was cached before this subscriber (or a late publisher) appeared."""
        sub = zenoh.ext.declare_advanced_subscriber(
            self._session,
            keyexpr,
            self._to_loop(handler, _message),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True) if history else None,
            # the stubs say float; zenoh 1.10 wants a timedelta
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=timedelta(seconds=recovery_period))  # type: ignore[call-arg, arg-type]
            if recovery_period
            else zenoh.ext.RecoveryConfig(),  # type: ignore[call-arg]
            subscriber_detection=True,
        )
        self._declared[id(sub)] = sub
        return sub

    def subscribe(self, keyexpr: str, handler: Handler) -> Declared:
        """Call ``handler(Message)`` on the loop for every sample on ``keyexpr``; returns the subscriber."""
        sub = self._session.declare_subscriber(keyexpr, self._to_loop(handler, _message))
        self._declared[id(sub)] = sub
        return sub

    async def stream(self, keyexpr: str, maxsize: int = 10_000) -> AsyncIterator[Message]:
        """Iterate over samples on ``keyexpr`` (a bounded queue; the oldest are dropped when full)."""
        queue: asyncio.Queue[Message] = asyncio.Queue(maxsize)

        def push(msg: Message) -> None:
            if queue.full():
                queue.get_nowait()
            queue.put_nowait(msg)

        sub = self.subscribe(keyexpr, push)
        try:
            while True:
                yield await queue.get()
        finally:
            self.undeclare(sub)

    def undeclare(self, entity: Declared) -> None:
        """Undeclare a subscriber, queryable or token made by this bus."""
        if self._leaving:
            # kept referenced until the close: dropping Zenoh's object undeclares it, one by one
            self._declared.setdefault(id(entity), entity)
            return
        self._declared.pop(id(entity), None)
        with contextlib.suppress(Exception):
            entity.undeclare()

    # ------------------------------------------------------------------ queries

    def queryable(
        self,
        keyexpr: str,
        handler: Callable[[zenoh.Query], Awaitable[None] | None],
        *,
        complete: bool = False,
        exact: bool = False,
    ) -> Declared:
        """Answer gets on ``keyexpr`` with ``handler(query)`` on the loop.

        The handler replies with ``query.reply(key, payload, encoding=...)``;
        the query is finalized (``query.drop()``) when the handler returns.
        With ``exact``, only queries on a concrete key reach the handler; one with a wildcard is
        answered ``rejected`` (see the module doc).
        """

        async def run(query: zenoh.Query) -> None:
            try:
                if exact and not is_concrete(query.key_expr):
                    self._reject_wildcard(keyexpr, query)
                    return
                result = handler(query)
                if asyncio.iscoroutine(result):
                    await result
            except Exception as exc:  # whatever the query held: answered, and logged rate-limited (a flood of it)
                if self._ratelog.error(f"failed:{keyexpr}", "queryable %s failed: %r", keyexpr, exc):
                    log.debug("queryable %s traceback", keyexpr, exc_info=True)
                with contextlib.suppress(Exception):
                    query.reply_err(json.dumps({"error": str(exc)}))
            finally:
                query.drop()

        q = self._session.declare_queryable(keyexpr, self._to_loop(run, lambda q: q), complete=complete)
        self._declared[id(q)] = q
        return q

    def _reject_wildcard(self, keyexpr: str, query: zenoh.Query) -> None:
        asked = str(query.key_expr)
        self.rejected_wildcards[keyexpr] += 1
        self._ratelog.warning(
            f"wildcard:{keyexpr}",
            "rejected a query on %.200s: %s answers exact keys only (%d refused so far)",
            asked,
            keyexpr,
            self.rejected_wildcards[keyexpr],
        )
        query.reply_err(
            json.dumps(
                {
                    "status": "rejected",
                    "error": f"{asked[:200]} has a wildcard: {keyexpr} answers queries on an exact key only",
                }
            )
        )

    async def get(
        self,
        selector: str,
        payload: bytes | str | None = None,
        *,
        timeout: float = 5.0,
        encoding: zenoh.Encoding | None = None,
        attachment: str | None = None,
    ) -> list[Message]:
        """Query ``selector``; returns every OK reply. Raises QueryError when every reply is an error."""
        kwargs: dict[str, Any] = {"timeout": timeout}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = encoding or zenoh.Encoding.APPLICATION_JSON
        if attachment is not None:
            kwargs["attachment"] = attachment
        session = self._session
        replies = await self._replies(lambda handler: session.get(selector, handler, **kwargs), _reply)
        oks = [r for r in replies if isinstance(r, Message)]
        errs = [r for r in replies if isinstance(r, str)]
        if errs and not oks:
            raise QueryError("; ".join(errs))
        return oks

    def _replies(
        self, query: Callable[[zenoh.handlers.Callback[zenoh.Reply]], None], convert: Callable[[zenoh.Reply], T]
    ) -> asyncio.Future[list[T]]:
        """The replies of a query, converted on Zenoh's thread and handed to the loop when Zenoh ends
        the query (all answered, or its timeout): no thread waits for them."""
        loop = self._loop
        assert loop is not None
        done: asyncio.Future[list[T]] = loop.create_future()
        replies: list[T] = []

        def settle() -> None:  # on the loop
            if not done.done():  # the caller may have been cancelled meanwhile
                done.set_result(replies)

        def ended() -> None:  # on Zenoh's thread, once, after the last reply
            with contextlib.suppress(RuntimeError):  # the loop closed while the query ran
                loop.call_soon_threadsafe(settle)

        query(zenoh.handlers.Callback(lambda reply: replies.append(convert(reply)), ended))
        return done

    # ------------------------------------------------------------------ liveliness

    def token(self, key: str) -> Declared:
        """Declare a liveliness token at ``key``; undeclare it with :meth:`undeclare`."""
        token = self._session.liveliness().declare_token(key)
        self._declared[id(token)] = token
        return token

    def watch_liveliness(
        self, keyexpr: str, handler: Callable[[str, bool], Awaitable[None] | None], *, history: bool = True
    ) -> Declared:
        """Call ``handler(key, alive)`` on the loop as tokens matching ``keyexpr`` appear and vanish."""

        def convert(sample: zenoh.Sample) -> tuple[str, bool]:
            return str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT

        sub = self._session.liveliness().declare_subscriber(
            keyexpr, self._to_loop(lambda kv: handler(*kv), convert), history=history
        )
        self._declared[id(sub)] = sub
        return sub

    async def alive(self, keyexpr: str, *, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens currently matching ``keyexpr``."""
        liveliness = self._session.liveliness()
        keys = await self._replies(
            lambda handler: liveliness.get(keyexpr, handler, timeout=timeout),
            lambda reply: str(reply.ok.key_expr) if reply.ok is not None else None,
        )
        return [k for k in keys if k is not None]
