"""The shared poller on real RobotHandles of a running gateway, on a clock of the test's own: fetches per
slot, skipped slots after a slow fetch, backoff while down, the probe and its waiting targets,
timeouts and cancellation, and a poller per session (SessionReach) that unanswered polls end. Nothing here measures time: the clock only moves when the poller sleeps."""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Literal

import pytest

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.sdk import (
    BackoffConfig,
    Connector,
    ConnectorConfig,
    ConnectorContext,
    ConnectorError,
    Poller,
    PollTarget,
    Reachability,
    RobotHandle,
    SessionEnded,
    SessionReach,
    reply,
)
from fleetmesh.gateway.testing import consumer_bus, registry_with, running_gateway, wait_until
from fleetmesh.schemas import Command, CommandReply, CommandStatus, PresenceStatus, RobotState

NO_JITTER = BackoffConfig(initial=1.0, maximum=4.0, factor=2.0, jitter=0.0)


class IdleConfig(ConnectorConfig):
    type: Literal["idle"] = "idle"


class IdleConnector(Connector[IdleConfig]):
    """Serves nothing itself: the test polls its robots."""

    type_name = "idle"
    protocol = "test"
    Config = IdleConfig

    async def run(self, context: ConnectorContext) -> None:
        await asyncio.Event().wait()

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        return reply(command, CommandStatus.SUCCEEDED)


class Clock:
    """Time that moves only when the poller sleeps; each sleep still yields to the loop."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def time(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += max(0.0, seconds)
        await asyncio.sleep(0)


class Down(ConnectorError):
    category = "gone"


@pytest.fixture
async def gateway() -> AsyncIterator[Gateway]:
    """A running gateway with one connector (``offline_after: 3``) that polls nothing itself."""
    config = "connectors: [{type: idle, fleet: p, offline_after: 3}]"
    async with running_gateway(config, plugins=registry_with(IdleConnector)) as gw:
        yield gw


@pytest.fixture
def context(gateway: Gateway) -> ConnectorContext:
    """The idle connector's context, to make real robot handles."""
    return gateway.contexts["idle"]


async def poll_until(poller: Poller, done: Callable[[], bool]) -> None:
    """Run ``poller`` until ``done()``; then cancel it (and see that it stopped)."""
    task = asyncio.create_task(poller.run())
    try:
        await wait_until(done, interval=0.001, message="enough fetches")
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


def recorder(
    clock: Clock, outcomes: Callable[[int], Awaitable[None] | None] | None = None
) -> tuple[list[float], Callable[[], Awaitable[None]]]:
    """A fetch that notes the clock at each call and then does what ``outcomes(n)`` says."""
    calls: list[float] = []

    async def fetch() -> None:
        calls.append(clock.now)
        if outcomes is not None:
            result = outcomes(len(calls))
            if result is not None:
                await result

    return calls, fetch


async def test_a_target_is_fetched_once_per_interval_on_its_slots(context: ConnectorContext) -> None:
    clock = Clock()
    poller = Poller(clock=clock.time, sleep=clock.sleep)
    calls, fetch = recorder(clock)
    target = poller.poll(Reachability(context.robot("r1")), fetch, 2.0, offset=0.5)
    await poll_until(poller, lambda: len(calls) >= 6)
    assert calls[:6] == [0.5, 2.5, 4.5, 6.5, 8.5, 10.5]
    assert target.attempts >= 6 and target.failures == 0 and target.late == 0


async def test_a_slow_fetch_skips_the_slots_it_missed_instead_of_bursting(context: ConnectorContext) -> None:
    clock = Clock()
    poller = Poller(clock=clock.time, sleep=clock.sleep)

    def slow(n: int) -> None:
        if n == 2:
            clock.now += 2.5  # the second fetch takes two and a half intervals
        if n == 4:
            clock.now += 2.0  # the fourth exactly two: the slot it ends on is still on time

    calls, fetch = recorder(clock, slow)
    target = poller.poll(Reachability(context.robot("r1")), fetch, 1.0)
    await poll_until(poller, lambda: len(calls) >= 6)
    # slots 2 and 3 passed while the second fetch ran: the next fetch is slot 4, then on time again
    assert calls[:6] == [0.0, 1.0, 4.0, 5.0, 7.0, 8.0]
    assert target.late == 3 and poller.late == 3


async def test_failures_take_the_robot_offline_then_it_is_probed_with_backoff(context: ConnectorContext) -> None:
    robot = context.robot("r1")
    clock = Clock()
    poller = Poller(clock=clock.time, sleep=clock.sleep)
    up_after = 6

    def outcome(n: int) -> None:
        if n <= up_after:
            raise Down(f"no robot (attempt {n})")

    calls, fetch = recorder(clock, outcome)
    target = poller.poll(Reachability(robot, NO_JITTER), fetch, 10.0, label="r1 at test")
    await poll_until(poller, lambda: len(calls) >= up_after + 3)
    # before the third failure the slots come first (10 s > delays 1 and 2); down from the third on, the
    # backoff paces the probe (4 s: its maximum); once it answers the schedule is the period again
    gaps = [b - a for a, b in itertools.pairwise(calls)]
    assert gaps[:2] == [10.0, 10.0]
    assert gaps[2:up_after] == [4.0, 4.0, 4.0, 4.0]
    assert gaps[up_after : up_after + 2] == [10.0, 10.0]
    assert target.failures == up_after
    counters = robot.counters
    assert counters.failures["gone"] == up_after and counters.reconnects == 1
    assert "r1 at test: no robot (attempt 6)" in (counters.last_error or "")
    assert not robot.down and robot.failures == 0


async def test_back_to_back_polling_backs_off_after_each_failure(context: ConnectorContext) -> None:
    clock = Clock()
    poller = Poller(clock=clock.time, sleep=clock.sleep)

    def outcome(n: int) -> None:
        if n in (3, 4):
            raise Down("glitch")

    calls, fetch = recorder(clock, outcome)
    poller.poll(Reachability(context.robot("r1"), NO_JITTER), fetch, 0.0)
    await poll_until(poller, lambda: len(calls) >= 7)
    assert calls[:7] == [0.0, 0.0, 0.0, 1.0, 3.0, 3.0, 3.0]  # after a success the delays start again
    assert [s for s in clock.sleeps if s > 0][:2] == [1.0, 2.0]  # back to back, no wait but the backoff's


async def test_back_to_back_fetches_that_never_wait_do_not_starve_each_other(context: ConnectorContext) -> None:
    """Two targets polled back to back whose fetches never suspend: both keep polling (the poller yields
    to the loop now and then by itself), and so does the rest of the loop."""
    poller = Poller()
    counts = [0, 0]

    def fetcher(i: int) -> Any:
        async def fetch() -> None:
            counts[i] += 1

        return fetch

    for i in (0, 1):
        poller.poll(Reachability(context.robot(f"r{i}")), fetcher(i), 0.0)
    await poll_until(poller, lambda: min(counts) >= 200)
    assert min(counts) >= 200


async def test_while_down_only_the_probe_tries_and_the_others_wait_for_it(context: ConnectorContext) -> None:
    robot = context.robot("r1")
    poller = Poller()  # real time: the targets interleave on the loop
    reach = Reachability(robot, BackoffConfig(initial=0.01, maximum=0.02))
    alive = asyncio.Event()
    probe_calls: list[bool] = []
    other_calls: list[bool] = []

    async def probe() -> None:
        probe_calls.append(alive.is_set())
        if not alive.is_set():
            raise Down("no robot")

    async def other() -> None:
        other_calls.append(alive.is_set())
        if not alive.is_set():
            raise Down("no robot")

    poller.poll(reach, probe, 0.01)
    poller.poll(reach, other, 0.01)
    task = asyncio.create_task(poller.run())
    try:
        await wait_until(lambda: robot.down and len(probe_calls) >= 10, message="down, probed")
        waited = len(other_calls)
        assert waited <= 3, "the other target stopped once the robot was down"
        assert len(probe_calls) >= 10 and len(other_calls) == waited
        alive.set()
        await wait_until(lambda: len(other_calls) > waited + 2, message="the other target goes on")
        assert other_calls[waited:] and all(other_calls[waited:])
        assert robot.counters.reconnects == 1 and not robot.down
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


async def test_offline_and_back_online_through_the_robots_presence(gateway: Gateway, context: ConnectorContext) -> None:
    robot = context.robot("r1")
    alive = asyncio.Event()

    async def fetch() -> None:
        if not alive.is_set():
            raise Down("unplugged")
        robot.publish_state(RobotState(robot_id="r1", fleet="p"))

    poller = Poller()
    poller.poll(Reachability(robot, BackoffConfig(initial=0.01, maximum=0.05)), fetch, 0.01)
    task = asyncio.create_task(poller.run())
    try:
        async with consumer_bus(gateway) as bus:
            client = FleetClient(bus)

            async def presence() -> tuple[PresenceStatus, str] | None:
                p = (await client.presence()).get(keys.presence("p", "r1"))
                return (p.status, p.reason) if p is not None else None

            offline = await wait_until(presence, message="a presence")
            assert offline == (PresenceStatus.OFFLINE, "3 attempts failed: unplugged")
            alive.set()
            await wait_until(lambda: _is(presence(), PresenceStatus.ONLINE), message="online again")
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    assert robot.counters.reconnects == 1


async def _is(presence: Awaitable[tuple[PresenceStatus, str] | None], status: PresenceStatus) -> bool:
    seen = await presence
    return seen is not None and seen[0] == status


async def test_a_fetch_past_its_timeout_is_a_timeout_failure(context: ConnectorContext) -> None:
    robot = context.robot("r1")
    hung = asyncio.Event()

    async def fetch() -> None:
        await hung.wait()  # never answers

    target = PollTarget(Reachability(robot), fetch, 1.0, timeout=0.01, label="hung")
    assert await target.poll_once() is False
    assert robot.counters.failures["timeout"] == 1
    assert "hung: no answer within 0.01 s" in (robot.counters.last_error or "")


async def test_a_surprise_in_a_fetch_is_that_robots_failure(context: ConnectorContext) -> None:
    robot, other = context.robot("r1"), context.robot("r2")
    clock = Clock()
    poller = Poller(clock=clock.time, sleep=clock.sleep)

    async def broken() -> None:
        raise KeyError("bug")

    calls, fetch = recorder(clock)
    poller.poll(Reachability(robot), broken, 1.0)
    poller.poll(Reachability(other), fetch, 1.0)
    await poll_until(poller, lambda: robot.down and len(calls) >= 5)
    assert robot.counters.failures["internal"] >= 3
    assert "unexpected KeyError" in (robot.counters.last_error or "")
    assert other.counters.failures == {} and not other.down


async def test_cancelling_stops_a_target_whose_fetch_swallows_the_cancel(context: ConnectorContext) -> None:
    """A fetch that eats the CancelledError (wait_for inside a library, before 3.12), polling back to back:
    without the poller's own check it would go on to the next fetch, which never returns."""
    never = asyncio.Event()
    inside = asyncio.Event()
    polls = 0

    async def swallowing() -> None:
        nonlocal polls
        polls += 1
        inside.set()
        with contextlib.suppress(asyncio.CancelledError):
            await never.wait()

    poller = Poller()
    poller.poll(Reachability(context.robot("r1")), swallowing, 0.0)
    task = asyncio.create_task(poller.run())
    await inside.wait()
    task.cancel()
    async with asyncio.timeout(10):  # a guard against a hang, not a measurement
        with pytest.raises(asyncio.CancelledError):
            await task
    assert polls == 1


def test_a_target_refuses_a_negative_interval() -> None:
    async def fetch() -> None:
        return None

    with pytest.raises(ValueError, match="interval"):
        PollTarget(None, fetch, -1.0)  # type: ignore[arg-type]


class Unresponsive(ConnectorError):
    """A connector's own error for a session whose polls went unanswered."""

    category = "unresponsive"


class Closed(ConnectorError):
    category = "closed"


class Timeline(Clock):
    """A clock of the test's own for several targets at once: each sleep waits for its wake time, and
    time jumps to the earliest wake once every task has run to its next sleep (nothing else here waits
    on anything real), so targets interleave as they would on their slots."""

    def __init__(self) -> None:
        super().__init__()
        self._wakes: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        wake = asyncio.get_running_loop().create_future()
        heapq.heappush(self._wakes, (self.now + max(0.0, seconds), next(self._seq), wake))
        await wake

    async def drive(self) -> None:
        while True:
            for _ in range(20):  # every woken task runs on to its next sleep
                await asyncio.sleep(0)
            if self._wakes:
                at, _, wake = heapq.heappop(self._wakes)
                self.now = max(self.now, at)
                if not wake.done():
                    wake.set_result(None)


async def run_to_end(poller: Poller, clock: Timeline) -> None:
    """Run ``poller`` on ``clock`` until it ends by itself (a session's end)."""
    driver = asyncio.create_task(clock.drive())
    try:
        async with asyncio.timeout(10):  # a guard against a hang, not a measurement
            await poller.run()
    finally:
        driver.cancel()


async def test_a_session_ends_after_end_after_unanswered_polls_in_a_row(context: ConnectorContext) -> None:
    """No backoff between a session's polls (reconnecting is its owner's): on their slots, until
    ``end_after`` went unanswered; then the run ends with the owner's error, nothing counted as a reconnect."""
    robot = context.robot("r1")
    clock = Timeline()
    poller = Poller(clock=clock.time, sleep=clock.sleep)

    def outcome(n: int) -> None:
        raise Down(f"no reply (poll {n})")

    calls, fetch = recorder(clock, outcome)
    reach = SessionReach(robot, 3, lost=Unresponsive)
    target = poller.poll(reach, fetch, 0.25)  # the default backoff (0.5 s and up) would space them wider
    with pytest.raises(Unresponsive, match=r"^3 polls in a row went unanswered$"):
        await run_to_end(poller, clock)
    assert calls == [0.0, 0.25, 0.5]
    assert target.failures == 3 and reach.unanswered == 3
    assert robot.counters.failures["gone"] == 3 and robot.counters.reconnects == 0
    assert "no reply (poll 3)" in (robot.counters.last_error or "")


async def test_a_sessions_targets_all_poll_and_an_answer_starts_the_count_again(context: ConnectorContext) -> None:
    """Every target of a session polls, also while the robot counts as down (a fresh connection is the
    probe); the failures in a row are counted over the targets, and any answer forgets them."""
    robot = context.robot("r1")
    for _ in range(3):  # the previous connections failed: down before this session starts
        robot.failure("the last connection broke", "closed")
    assert robot.down
    clock = Timeline()
    poller = Poller(clock=clock.time, sleep=clock.sleep)

    def status(n: int) -> None:
        raise Down(f"no reply to status {n}")

    def battery(n: int) -> None:
        if n > 2:
            raise Down(f"no reply to battery {n}")

    status_calls, status_fetch = recorder(clock, status)
    battery_calls, battery_fetch = recorder(clock, battery)
    reach = SessionReach(robot, 3)
    poller.poll(reach, status_fetch, 1.0)
    poller.poll(reach, battery_fetch, 1.0, offset=0.5)
    with pytest.raises(SessionEnded, match=r"^3 polls in a row went unanswered$"):
        await run_to_end(poller, clock)
    # status fails at 0, 1, 2 and 3; battery answers at 0.5 and 1.5, then fails at 2.5: 2, 2.5, 3 in a row
    assert status_calls == [0.0, 1.0, 2.0, 3.0]
    assert battery_calls == [0.5, 1.5, 2.5]
    assert robot.counters.reconnects == 0


async def test_a_fetch_raising_an_end_error_ends_the_session_at_once_uncounted(context: ConnectorContext) -> None:
    """An error in ``ends`` (the connection broke) is not a failed poll: the run ends with that very error
    (no ExceptionGroup), and the session's other targets stop with it."""
    robot = context.robot("r1")
    clock = Timeline()
    poller = Poller(clock=clock.time, sleep=clock.sleep)
    broke = Closed("the robot closed the connection")
    hung = asyncio.Event()

    def outcome(n: int) -> None:
        if n == 3:
            raise broke

    calls, fetch = recorder(clock, outcome)
    reach = SessionReach(robot, 1, ends=(Closed,))
    target = poller.poll(reach, fetch, 1.0)
    other = poller.poll(reach, hung.wait, 1.0)  # waits for a reply that never comes
    with pytest.raises(Closed) as raised:
        await run_to_end(poller, clock)
    assert raised.value is broke
    assert calls == [0.0, 1.0, 2.0]
    assert target.failures == 0 and other.failures == 0
    assert robot.counters.failures == {}


def test_a_session_ends_after_at_least_one_poll(context: ConnectorContext) -> None:
    with pytest.raises(ValueError, match="end_after"):
        SessionReach(context.robot("r1"), 0)
