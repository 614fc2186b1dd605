"""NewestPerKey: per key one value worked on, the newest waiting, results on the loop in order."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import pytest

from fleetmesh.gateway.sdk import NewestPerKey
from fleetmesh.gateway.testing import wait_until


class Recorder:
    def __init__(self) -> None:
        self.gates: dict[tuple[str, int], threading.Event] = {}
        self.started: list[tuple[str, int]] = []
        self.done: list[tuple[str, int, int]] = []
        self.failed: list[tuple[str, int, str]] = []
        self.superseded: list[tuple[str, int]] = []

    def gate(self, key: str, value: int) -> threading.Event:
        return self.gates.setdefault((key, value), threading.Event())

    def work(self, key: str, value: int) -> int:
        self.started.append((key, value))
        assert self.gate(key, value).wait(30)
        if value < 0:
            raise ValueError(f"bad {value}")
        return value * 10

    def newest(self, **kw: Any) -> NewestPerKey[str, int, int]:
        return NewestPerKey(
            self.work,
            lambda k, v, r: self.done.append((k, v, r)),
            superseded=lambda k, v: self.superseded.append((k, v)),
            **kw,
        )


@pytest.mark.timeout(30)
async def test_one_running_per_key_only_the_newest_waits_and_keys_do_not_wait_for_each_other() -> None:
    rec = Recorder()
    newest = rec.newest(failed=lambda k, v, e: rec.failed.append((k, v, str(e))))
    for v in (1, 2, 3, 4):
        newest.submit("a", v)
    newest.submit("b", 1)
    rec.gate("b", 1).set()  # b is not behind a's slow value
    await wait_until(lambda: ("b", 1, 10) in rec.done, message="b's value")
    assert rec.started.count(("a", 1)) == 1 and ("a", 2) not in rec.started
    assert rec.superseded == [("a", 2), ("a", 3)]  # replaced while waiting, never worked on
    assert newest.pending == 1
    rec.gate("a", 1).set()
    rec.gate("a", 4).set()
    await wait_until(lambda: ("a", 4, 40) in rec.done, message="a's newest value")
    assert [d for d in rec.done if d[0] == "a"] == [("a", 1, 10), ("a", 4, 40)]
    assert newest.pending == 0
    # a failure is reported and the key goes on with its next value
    newest.submit("a", -1)
    newest.submit("a", 5)
    rec.gate("a", -1).set()
    rec.gate("a", 5).set()
    await wait_until(lambda: ("a", 5, 50) in rec.done, message="the value after a failure")
    assert rec.failed == [("a", -1, "bad -1")]


@pytest.mark.timeout(30)
async def test_close_drops_the_waiting_and_reads_nothing_more() -> None:
    rec = Recorder()
    newest = rec.newest()
    newest.submit("a", 1)
    newest.submit("a", 2)
    newest.close()
    newest.submit("a", 3)
    rec.gate("a", 1).set()
    rec.gate("a", 2).set()
    await wait_until(lambda: newest.pending == 0, message="the running value to end")
    await asyncio.sleep(0.1)
    assert rec.done == [] and rec.started == [("a", 1)]


@pytest.mark.timeout(30)
async def test_a_failure_without_a_handler_reaches_the_loops_exception_handler() -> None:
    rec = Recorder()
    seen: list[dict[str, Any]] = []
    loop = asyncio.get_running_loop()
    loop.set_exception_handler(lambda _loop, ctx: seen.append(ctx))
    try:
        newest = rec.newest()
        newest.submit("a", -2)
        rec.gate("a", -2).set()
        await wait_until(lambda: seen, message="the exception handler")
        assert isinstance(seen[0]["exception"], ValueError) and "'a'" in seen[0]["message"]
    finally:
        loop.set_exception_handler(None)
