"""Bus.get and Bus.alive wait for their replies without holding a thread (the default executor stays free)."""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any

import pytest
import zenoh

from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus, QueryError
from fleetmesh.gateway.testing import free_port, wait_until

QUERIES = 40  # more than any default executor has threads (at most 32)


@pytest.fixture
async def buses():
    port = free_port()
    async with (
        Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as server,
        Bus(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as client,
    ):
        yield server, client


async def test_pending_queries_leave_the_default_executor_free(buses: tuple[Bus, Bus]) -> None:
    server, client = buses
    held: list[zenoh.Query] = []  # a query lives (unanswered) while its Query object does
    assert server.session is not None
    queryable = server.session.declare_queryable("t/silent", held.append)
    server.token("t/live/a")
    await wait_until(lambda: client.alive("t/live/**"), message="the token")
    gets = [asyncio.ensure_future(client.get("t/silent", timeout=30)) for _ in range(QUERIES)]
    await wait_until(lambda: len(held) == QUERIES, message="every query arrived")
    loop = asyncio.get_running_loop()
    name = await loop.run_in_executor(None, lambda: threading.current_thread().name)
    assert name and not any(t.done() for t in gets)  # the executor ran while every query waited
    held.clear()  # dropping the queries ends them: no replies
    queryable.undeclare()
    assert await asyncio.gather(*gets) == [[]] * QUERIES


async def test_a_cancelled_query_is_no_error_when_zenoh_ends_it(buses: tuple[Bus, Bus]) -> None:
    server, client = buses
    held: list[zenoh.Query] = []
    assert server.session is not None
    queryable = server.session.declare_queryable("t/slow", held.append)
    gets: list[asyncio.Future[Any]] = []

    async def asked() -> list[zenoh.Query]:
        # until the queryable's declaration reaches the client, a get finds no one and ends empty: ask again
        if not gets or gets[-1].done():
            gets.append(asyncio.ensure_future(client.get("t/slow", timeout=30)))
        await asyncio.sleep(0.05)
        return held

    await wait_until(asked, message="the query")
    get = gets[-1]
    get.cancel()
    held.clear()
    queryable.undeclare()
    await asyncio.sleep(0.2)  # Zenoh ends the query now; settling a cancelled wait must not raise
    assert get.cancelled()
    assert await client.get("t/slow", timeout=0.5) == []


async def test_replies_errors_and_liveliness(buses: tuple[Bus, Bus]) -> None:
    server, client = buses
    server.queryable("t/ok", lambda q: q.reply("t/ok", b'{"a": 1}'))
    server.queryable("t/err", lambda q: q.reply_err(b"refused"))
    server.token("t/live/b")
    await wait_until(lambda: client.alive("t/live/**"), message="the token")
    [msg] = await client.get("t/ok")
    assert (msg.key, msg.json()) == ("t/ok", {"a": 1})
    with pytest.raises(QueryError, match="refused"):
        await client.get("t/err")
    assert await client.alive("t/live/**") == ["t/live/b"]
    assert await client.get("t/nobody", timeout=0.5) == []


async def test_a_handler_that_fails_on_every_query_logs_once_per_interval(
    buses: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture
) -> None:
    """A queryable whose handler raises (hostile input it did not expect) logged a full traceback for every
    query: a flood of such queries flooded the log. Each still gets its error reply; the failure is logged
    rate-limited, per queryable."""
    server, client = buses
    caplog.set_level(logging.DEBUG)

    def fail(query: zenoh.Query) -> None:
        raise RuntimeError(f"cannot handle {query.payload.to_string() if query.payload else ''}")

    server.queryable("t/fails", fail)
    await wait_until(lambda: _answered(client, "t/fails"), message="the queryable")
    for i in range(20):
        with pytest.raises(QueryError, match=f"cannot handle {i}"):
            await client.get("t/fails", str(i), timeout=5)
    failed = [r for r in caplog.records if "queryable t/fails failed" in r.getMessage()]
    assert len(failed) == 1 and failed[0].levelno == logging.ERROR, [r.getMessage() for r in failed][:3]
    assert sum(r.exc_info is not None for r in caplog.records) <= 1  # one traceback, at debug


async def _answered(client: Bus, key: str) -> bool:
    try:
        return bool(await client.get(key, "probe", timeout=1))
    except QueryError:
        return True
