"""Work on each key's newest value off the event loop: one running and one waiting per key, at most.

Robots' maps are whole snapshots and slow to decode (100 M cells take over a second). Decoded on the
event loop they stall every robot and command of the gateway; queued for a worker, a robot that
publishes faster than its maps decode holds every queued map in memory and puts the other robots'
maps behind its own. :class:`NewestPerKey` runs each key's values in a worker, one at a time, and
keeps only the newest value that arrives meanwhile: the values in between are skipped (and said so),
never queued.
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable, Hashable
from concurrent.futures import Executor
from typing import Generic, TypeVar

__all__ = ["NewestPerKey"]

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")
R = TypeVar("R")


class NewestPerKey(Generic[K, V, R]):
    """Run ``work(key, value)`` in a worker for each key's newest value; results come back on the loop.

    Args:
        work: run in ``executor`` (the loop's default one when None), one value of a key at a time.
        done: called on the loop with the key, the value and what ``work`` returned, in the order the
            values were submitted (of those not skipped).
        failed: called on the loop with the key, the value and the exception ``work`` raised (None:
            the loop's exception handler reports it).
        superseded: called on the loop with the key and a waiting value a newer one replaced.
        executor: where ``work`` runs.
    """

    def __init__(
        self,
        work: Callable[[K, V], R],
        done: Callable[[K, V, R], object],
        *,
        failed: Callable[[K, V, Exception], object] | None = None,
        superseded: Callable[[K, V], object] | None = None,
        executor: Executor | None = None,
    ) -> None:
        self._work = work
        self._done = done
        self._failed = failed
        self._superseded = superseded
        self._executor = executor
        self._running: set[K] = set()
        self._waiting: dict[K, V] = {}
        self._closed = False

    def submit(self, key: K, value: V) -> None:
        """Work on ``value`` now if ``key`` has nothing running, else after it (replacing a waiting one).

        Call it on the event loop."""
        if self._closed:
            return
        if key not in self._running:
            self._start(key, value)
            return
        if key in self._waiting and self._superseded is not None:
            self._superseded(key, self._waiting[key])
        self._waiting[key] = value

    @property
    def pending(self) -> int:
        """Keys with a value running or waiting."""
        return len(self._running)

    def _start(self, key: K, value: V) -> None:
        self._running.add(key)
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(self._executor, self._work, key, value)
        future.add_done_callback(functools.partial(self._finished, key, value))

    def _finished(self, key: K, value: V, future: asyncio.Future[R]) -> None:
        self._running.discard(key)
        if self._closed or future.cancelled():
            return
        exc = future.exception()
        if exc is None:
            self._done(key, value, future.result())
        elif self._failed is not None and isinstance(exc, Exception):
            self._failed(key, value, exc)
        else:
            future.get_loop().call_exception_handler(
                {"message": f"work on {key!r} failed", "exception": exc, "future": future}
            )
        if key in self._waiting:
            self._start(key, self._waiting.pop(key))

    def close(self) -> None:
        """Drop the waiting values; what is running finishes unread."""
        self._closed = True
        self._waiting.clear()
