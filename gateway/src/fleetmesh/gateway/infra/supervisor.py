"""Supervision: run a task forever, restarting it with backoff when it crashes."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable

from fleetmesh.gateway.backoff import Backoff, BackoffConfig
from fleetmesh.gateway.errors import contained, failure

__all__ = ["supervise"]

log = logging.getLogger(__name__)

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
