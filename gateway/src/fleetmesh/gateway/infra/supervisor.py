"""Supervision: run a task forever, restarting it with backoff when it crashes; plugin coroutines contained."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, Iterator
from typing import TypeVar

from fleetmesh.gateway.backoff import Backoff, BackoffConfig

__all__ = ["PluginExit", "contained", "failure", "plugin_code", "supervise"]

log = logging.getLogger(__name__)

T = TypeVar("T")

EXITS = (KeyboardInterrupt, SystemExit, GeneratorExit)
"""What a plugin may raise that is no Exception (asyncio re-raises the first two out of the loop: the
gateway's end; the last ends a task unseen)."""


class PluginExit(Exception):
    """A plugin's coroutine raised one of :data:`EXITS`: a failure of that coroutine like any other."""


@contextlib.contextmanager
def plugin_code() -> Iterator[None]:
    """Around a call into a plugin (its constructor, its config's validators): its SystemExit,
    KeyboardInterrupt or GeneratorExit turned into :class:`PluginExit`, so that what handles its failures
    handles that too."""
    try:
        yield
    except EXITS as exc:
        raise PluginExit(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__) from exc


async def contained(awaitable: Awaitable[T]) -> T:
    """Await a plugin's coroutine (a run, a background task, a bus handler) under :func:`plugin_code`."""
    with plugin_code():
        return await awaitable


def failure(exc: BaseException) -> str:
    """``Type: message`` of a failure, as logs, counters and replies say it (a PluginExit: what it contains)."""
    return str(exc) if isinstance(exc, PluginExit) else f"{type(exc).__name__}: {exc}"


STABLE_AFTER = 30.0
"""Seconds a run must last before the backoff resets."""


async def supervise(
    name: str,
    run: Callable[[], Awaitable[None]],
    backoff: BackoffConfig,
    on_crash: Callable[[BaseException, float], None] | None = None,
) -> None:
    """Call ``run()`` until it returns; when it raises, log, call ``on_crash(exc, delay)`` and retry after a delay.

    Cancellation propagates (that is how the gateway stops its tasks). Whatever else ``run()`` raises is its
    crash, :data:`EXITS` too (see :func:`contained`).
    """
    pacing = Backoff(backoff)
    while True:
        started = time.monotonic()
        try:
            await contained(run())
            log.info("%s finished", name)
            return
        except Exception as exc:
            task = asyncio.current_task()
            if task is not None and task.cancelling():  # the stop came while it failed: no restart then
                raise asyncio.CancelledError from exc
            if time.monotonic() - started > STABLE_AFTER:
                pacing.reset()
            delay = pacing.next_delay()
            log.error(
                "%s crashed (%s); restarting in %.1f s",
                name,
                failure(exc),
                delay,
                exc_info=log.isEnabledFor(logging.DEBUG),
            )
            if on_crash is not None:
                on_crash(exc, delay)
            await asyncio.sleep(delay)
