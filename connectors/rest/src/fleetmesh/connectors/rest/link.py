"""A robot as the connector drives it: bus handle, HTTP client, health and pacing.

The blocking ``requests`` calls run on one bounded :class:`HttpPool` per
connector, never on the event loop and never on the loop's default executor
(the bus uses that one).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

from fleetmesh.connectors.rest.client import Exchange, RobotClient
from fleetmesh.connectors.rest.config import RobotTarget
from fleetmesh.connectors.rest.errors import RequestError, RequestTimeout
from fleetmesh.gateway.sdk import BackoffConfig, Reachability, RobotHandle

__all__ = ["HttpPool", "PollStats", "RobotLink"]

T = TypeVar("T")


class HttpPool:
    """A bounded thread pool for blocking HTTP, with an overall deadline per call."""

    def __init__(self, workers: int, name: str = "rest"):
        self.workers = workers
        self._executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"fleetmesh-{name}")

    async def run(self, fn: Callable[..., T], *args: Any, timeout: float) -> T:
        """``fn(*args)`` on the pool; :class:`RequestTimeout` past ``timeout``. A call given up (timed out or
        cancelled) has its HTTP exchange cut, so its thread is free again at once."""
        exchange = Exchange()
        future = asyncio.get_running_loop().run_in_executor(self._executor, exchange.run, fn, *args)
        # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancellation that lands as the
        # call completes (CPython gh-86296), and a poller that survives cancellation hangs the gateway's stop
        try:
            async with asyncio.timeout(timeout):
                return await future
        except TimeoutError:
            exchange.cut()
            raise RequestTimeout(f"no complete answer within {timeout:.1f} s") from None
        except BaseException:
            exchange.cut()
            raise

    def close(self) -> None:
        """Stop the threads (without waiting for calls in flight)."""
        self._executor.shutdown(wait=False, cancel_futures=True)


@dataclass
class PollStats:
    """Poll outcomes of one connector, for the benchmark and the logs (skipped slots: ``Poller.late``)."""

    attempts: int = 0
    ok: int = 0
    failed: int = 0

    def as_dict(self) -> dict[str, int]:
        """JSON-ready view."""
        return {"attempts": self.attempts, "ok": self.ok, "failed": self.failed}


class RobotLink:
    """One robot's handle, client and health (:attr:`reach`: down after ``offline_after`` failures, probed
    with backoff by the poller)."""

    def __init__(
        self,
        handle: RobotHandle,
        target: RobotTarget,
        client: RobotClient | None,
        pool: HttpPool,
        backoff: BackoffConfig,
        offline_after: int,
        timeout: float,
        stats: PollStats,
    ):
        self.handle = handle
        self.target = target
        self.client = client
        self.pool = pool
        self.reach = Reachability(handle, backoff)
        self.offline_after = offline_after
        self.timeout = timeout
        self.stats = stats
        self.last_push: float | None = None
        handle.vars.update(target.vars)

    @property
    def down(self) -> bool:
        """``offline_after`` polls in a row failed: the first endpoint probes with backoff, the others wait."""
        return self.handle.down

    @property
    def vars(self) -> dict[str, Any]:
        """Template variables of this robot."""
        return self.handle.vars

    async def call(self, method: str, path: str, body: Any = None) -> Any:
        """Fetch JSON from the robot (raises :class:`RequestError` subclasses)."""
        assert self.client is not None
        return await self.pool.run(self.client.fetch_json, method, path, body, timeout=self.timeout)

    async def request(self, method: str, path: str, body: Any = None) -> Any:
        """One raw exchange (any status); raises only when there is no answer."""
        assert self.client is not None
        return await self.pool.run(self.client.request, method, path, body, timeout=self.timeout)

    def failed(self, exc: RequestError) -> None:
        """The robot gave no usable answer: counted, logged (rate-limited), offline after ``offline_after``."""
        self.reach.failed(str(exc), exc.category)

    def close(self) -> None:
        """Close the HTTP session."""
        if self.client is not None:
            self.client.close()
