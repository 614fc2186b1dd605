"""The connector's Zenoh session towards the robots, used from asyncio.

It is not the fleet bus: ROS 2 robots live on their own Zenoh network (an
rmw_zenoh router, or zenoh-bridge-ros2dds), joined per the ``zenoh:`` block.
Zenoh calls back on its own threads; every sample is copied out and handed
to the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import zenoh

from fleetmesh.connectors.ros2.errors import ServiceError
from fleetmesh.gateway.sdk import BusConfig, zenoh_config

__all__ = ["Reply", "RosLink", "Sample"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Sample:
    """A received sample, copied out of Zenoh's objects."""

    key: str
    payload: bytes
    attachment: bytes | None


@dataclass(frozen=True, slots=True)
class Reply:
    """A service reply: payload and attachment."""

    payload: bytes
    attachment: bytes | None


SampleHandler = Callable[[Sample], None]

_BATCH = 256
"""Samples of one subscription handed over per turn of the event loop: between two batches everything
else on the loop runs (a flooding publisher once held the loop until its whole backlog was handled)."""
_QUEUE = 10_000
"""Samples of one subscription waiting for the loop, at most; past it new ones are dropped and counted."""
_ERROR_TEXT = 300
"""Bytes of a server's error reply kept (it becomes the command's reply: any size, any bytes)."""


def _sample(s: zenoh.Sample) -> Sample:
    att = s.attachment
    return Sample(str(s.key_expr), s.payload.to_bytes(), att.to_bytes() if att is not None else None)


class RosLink:
    """One Zenoh session towards the ROS 2 side."""

    def __init__(self, config: BusConfig):
        self.config = config
        self.session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._declared: list[Any] = []
        self._publishers: dict[str, Any] = {}

    async def open(self) -> RosLink:
        """Open the session."""
        self._loop = asyncio.get_running_loop()
        self.session = await self._loop.run_in_executor(None, zenoh.open, zenoh_config(self.config))
        return self

    async def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        session, self.session = self.session, None
        if session is None:
            return
        for entity in reversed([*self._declared, *self._publishers.values()]):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self._declared.clear()
        self._publishers.clear()
        assert self._loop is not None
        await self._loop.run_in_executor(None, session.close)

    @property
    def _session(self) -> zenoh.Session:
        if self.session is None:
            raise ServiceError("the Zenoh session towards the robots is not open")
        return self.session

    def _to_loop(
        self,
        handler: Callable[[Any], None],
        convert: Callable[[Any], Any],
        on_overflow: Callable[[int], None] | None = None,
    ) -> Callable[[Any], None]:
        """A Zenoh callback handing ``convert(obj)`` to ``handler`` on the loop.

        Samples queue up and a scheduled drain hands over what arrived meanwhile, at most ``_BATCH`` per
        turn of the loop: at 1,000 samples a second the loop wakes for batches, not for each sample, and
        a flood leaves the loop to the rest between batches. At most ``_QUEUE`` wait: a sample past that
        is dropped, and ``on_overflow(n)`` told on the loop how many were."""
        loop = self._loop
        assert loop is not None
        pending: deque[Any] = deque()
        scheduled = [False]
        dropped = [0]

        def drain() -> None:
            for _ in range(_BATCH):
                if not pending:
                    break
                try:
                    handler(pending.popleft())
                except Exception:  # one bad handler call must not drop the rest of the batch
                    log.exception("handler of a Zenoh sample failed")
            if dropped[0] and on_overflow is not None:
                n = dropped[0]
                dropped[0] -= n
                on_overflow(n)
            if pending:
                loop.call_soon(drain)
                return
            scheduled[0] = False
            if pending:  # one came in between: the callback saw a drain scheduled
                scheduled[0] = True
                loop.call_soon(drain)

        def callback(obj: Any) -> None:
            if len(pending) >= _QUEUE:
                dropped[0] += 1
                return
            pending.append(convert(obj))
            if not scheduled[0]:
                scheduled[0] = True
                try:
                    loop.call_soon_threadsafe(drain)
                except RuntimeError:  # the loop closed while Zenoh still delivered
                    pending.clear()

        return callback

    # ------------------------------------------------------------------ topics

    def subscribe(
        self,
        keyexpr: str,
        handler: SampleHandler,
        *,
        transient_local: bool = False,
        on_overflow: Callable[[int], None] | None = None,
    ) -> Any:
        """Call ``handler(Sample)`` on the loop for every sample on ``keyexpr`` (``on_overflow(n)``: ``n``
        samples were dropped, more than the loop could take).

        ``transient_local``: an advanced subscriber that also queries the publishers' caches, now and
        when a publisher appears (how rmw_zenoh and the bridge serve late joiners)."""
        sub: Any
        callback = self._to_loop(handler, _sample, on_overflow)
        if transient_local:
            sub = zenoh.ext.declare_advanced_subscriber(
                self._session,
                keyexpr,
                callback,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=timedelta(seconds=1)),  # type: ignore[call-arg, arg-type]
                subscriber_detection=True,
            )
        else:
            sub = self._session.declare_subscriber(keyexpr, callback)
        self._declared.append(sub)
        return sub

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish at ``key`` through a declared publisher (reliable, blocking on congestion)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self._session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
        pub.put(payload, attachment=attachment)

    # ------------------------------------------------------------------ services

    async def call(self, key: str, payload: bytes, attachment: bytes | None, timeout: float) -> Reply:
        """Send a query (a service request) and return the first OK reply; ServiceError otherwise.

        Callback-based: a long wait (an action's get_result) holds no thread."""
        loop = self._loop
        assert loop is not None
        done: asyncio.Future[Reply] = loop.create_future()
        errors: list[str] = []
        started = time.monotonic()

        def settle(result: Reply | None, error: str | None = None) -> None:
            if done.done():
                return
            if result is not None:
                done.set_result(result)
            elif error is not None:
                errors.append(error)
            else:
                done.set_exception(self._no_reply(key, errors, time.monotonic() - started, timeout))

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                att = reply.ok.attachment
                result = Reply(reply.ok.payload.to_bytes(), att.to_bytes() if att is not None else None)
                loop.call_soon_threadsafe(settle, result)
            elif reply.err is not None:
                text = reply.err.payload.to_bytes()[:_ERROR_TEXT].decode(errors="replace")
                loop.call_soon_threadsafe(settle, None, text)

        def on_done() -> None:
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(settle, None)

        kwargs: dict[str, Any] = {"payload": payload, "timeout": timeout, "target": zenoh.QueryTarget.ALL_COMPLETE}
        if attachment is not None:
            kwargs["attachment"] = attachment
        self._session.get(key, zenoh.handlers.Callback(on_reply, on_done), **kwargs)
        return await done

    @staticmethod
    def _no_reply(key: str, errors: list[str], elapsed: float, timeout: float) -> ServiceError:
        if errors:
            return ServiceError("; ".join(errors))
        if elapsed < 0.9 * timeout:  # the query ended early: nothing serves that key
            return ServiceError(f"no server answers {key}")
        return ServiceError(f"no reply from {key} within {timeout:g} s", no_reply=True)

    # ------------------------------------------------------------------ liveliness

    def watch_liveliness(self, keyexpr: str, handler: Callable[[tuple[str, bool]], None]) -> Any:
        """Call ``handler((key, alive))`` on the loop as tokens appear (with those already there) and vanish.

        No event is dropped, whatever the flood (a dropped one was a robot's departure missed for good):
        those waiting for the loop are folded per token into its latest state, so they are at most as many
        as the tokens Zenoh itself holds, and handed over ``_BATCH`` per turn of the loop."""
        loop = self._loop
        assert loop is not None
        pending: OrderedDict[str, bool] = OrderedDict()
        lock = threading.Lock()
        scheduled = [False]

        def drain() -> None:
            with lock:
                batch = [pending.popitem(last=False) for _ in range(min(_BATCH, len(pending)))]
                more = scheduled[0] = bool(pending)  # else the next token's callback schedules a drain
            for event in batch:
                try:
                    handler(event)
                except Exception:  # one bad handler call must not drop the rest of the batch
                    log.exception("handler of a liveliness token failed")
            if more:
                loop.call_soon(drain)

        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with lock:
                pending.pop(key, None)  # its latest state, in the order of the latest changes
                pending[key] = sample.kind == zenoh.SampleKind.PUT
                if scheduled[0]:
                    return
                scheduled[0] = True
            with contextlib.suppress(RuntimeError):  # the loop closed while Zenoh still delivered
                loop.call_soon_threadsafe(drain)

        sub = self._session.liveliness().declare_subscriber(keyexpr, callback, history=True)
        self._declared.append(sub)
        return sub
