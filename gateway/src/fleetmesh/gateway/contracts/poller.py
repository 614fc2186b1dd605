"""The poller connectors share: fetches on drift-corrected schedules, reachability through the RobotHandle.

Modelled on Home Assistant's ``DataUpdateCoordinator``: a connector gives one
fetch callable per *target* (a robot's status endpoint, a device's register
map) and its interval; the poller runs each target in a task of its own and
owns what every connector used to write around its fetches:

- **Schedule.** Slot ``k`` of a target is ``start + k * interval``. A fetch
  that overruns skips the slots it missed (counted as ``late``) instead of
  bursting to catch up; interval 0 polls back to back.
- **Failures.** A fetch that raises a :class:`ConnectorError` (or anything
  unexpected, counted under ``internal``; or overruns the ``timeout``) is
  ``robot.failure(...)`` under the error's ``category``: after
  ``offline_after`` in a row the robot is down and offline. The next attempt
  comes after the :class:`Backoff` delay or at the next slot, whichever is
  later. While the robot is down only its first target (the probe) tries,
  paced by the backoff; its other targets wait until it answers again.
- **Success.** A fetch that returns reached the robot: ``robot.succeeded()``
  forgets its failures; ending a down spell, it counts a reconnect, resets
  the backoff and wakes the waiting targets. Publishing what was fetched is
  the fetch's job (``robot.ingest``).
- **Cancellation.** Cancelling :meth:`Poller.run` stops every target, even
  one whose fetch swallowed the cancellation (a library's ``wait_for``).
- **Sessions.** A connector that polls over a connection of its own (a line
  protocol: an unanswered poll means the connection is dead) runs one poller
  per session with a :class:`SessionReach`, cancelled with the session. Its
  targets poll on their slots while the session lives (no probe, no backoff:
  the owner paces its reconnects); ``end_after`` failed polls in a row, over
  all its targets, or a fetch raising one of its ``ends`` errors, end
  :meth:`Poller.run` with that error for the owner to tear the session down.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fleetmesh.gateway.backoff import Backoff, BackoffConfig
from fleetmesh.gateway.errors import ConnectorError

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.connector import RobotHandle

__all__ = ["Fetch", "PollTarget", "Poller", "Reachability", "SessionEnded", "SessionReach"]

Fetch = Callable[[], Awaitable[object]]
"""One poll of a target: returns when the robot answered (what it returns is ignored), raises when not."""

_EAGER = 16
"""Back-to-back polls of a target between two yields of the poller's own."""


class SessionEnded(ConnectorError):
    """What ends :meth:`Poller.run` of a :class:`SessionReach` by default: its polls went unanswered."""

    category = "unresponsive"


class Reachability:
    """One polled robot across its targets: failures through its RobotHandle, one backoff while down."""

    ends: tuple[type[BaseException], ...] = ()
    """Errors of a fetch that end :meth:`Poller.run` at once instead of counting as a failure."""

    def __init__(self, robot: RobotHandle, backoff: BackoffConfig | None = None):
        self.robot = robot
        self.backoff = Backoff(backoff)
        self._up = asyncio.Event()
        self._up.set()
        self._was_down = False

    @property
    def down(self) -> bool:
        """``offline_after`` attempts in a row failed (the robot's own flag)."""
        return self.robot.down

    def failed(self, reason: str, category: str) -> None:
        """An attempt did not reach the robot: counted, logged (rate-limited), offline after ``offline_after``."""
        self.robot.failure(reason, category)
        self._was_down = self._was_down or self.robot.down

    def reached(self) -> bool:
        """An attempt reached the robot; True when that ends a down spell (a reconnect, counted)."""
        # the fetch may have published already, and publishing clears the robot's own down flag
        recovered = self.robot.succeeded() or self._was_down
        self._was_down = False
        if self.backoff.failures:
            self.backoff.reset()
        if recovered:
            self.robot.counters.reconnect()
        self._up.set()  # also when something else (a push, a command) brought the robot back
        return recovered

    async def wait_up(self) -> None:
        """Return once the robot is not down (at once when it is not)."""
        while self.robot.down:
            self._up.clear()
            await self._up.wait()

    def retry_delay(self) -> float:
        """Seconds at least between a failed attempt and the next one (the backoff's next delay)."""
        return self.backoff.next_delay()

    def lost(self) -> BaseException | None:
        """After a failed attempt: the error that ends :meth:`Poller.run`, or None to go on polling."""
        return None


class SessionReach(Reachability):
    """One robot as one connection sees it: the reachability of a poller that runs per session.

    Every target polls on its slots while the session lives, also while the
    robot counts as down; a failed poll is the robot's failure as usual, but
    the retry waits for no backoff (reconnecting is the owner's, and so is
    counting it). ``end_after`` failures in a row over the targets end the run
    with ``lost(reason)``; an answer to any target starts the count again.
    """

    def __init__(
        self,
        robot: RobotHandle,
        end_after: int,
        *,
        ends: Sequence[type[BaseException]] = (),
        lost: Callable[[str], BaseException] = SessionEnded,
    ):
        if end_after < 1:
            raise ValueError("end_after must be >= 1")
        super().__init__(robot)
        self.end_after = end_after
        self.ends = tuple(ends)
        self.unanswered = 0
        """Failed polls in a row, over every target of the session."""
        self._lost = lost

    @property
    def down(self) -> bool:
        """Never: the session's targets all poll until it ends."""
        return False

    def failed(self, reason: str, category: str) -> None:
        """A poll got no answer: the robot's failure, one more in a row."""
        self.unanswered += 1
        self.robot.failure(reason, category)

    def reached(self) -> bool:
        """A poll was answered: the failures in a row are forgotten (a reconnect is the owner's to count)."""
        self.unanswered = 0
        self.robot.succeeded()
        return False

    def retry_delay(self) -> float:
        """No backoff within a session: the next poll comes on its slot."""
        return 0.0

    def lost(self) -> BaseException | None:
        """``lost(...)`` once ``end_after`` polls in a row failed."""
        if self.unanswered < self.end_after:
            return None
        return self._lost(f"{self.unanswered} polls in a row went unanswered")


class _Ended(Exception):
    """Carries the error that ends a poller (a session's end) out of its task group."""

    def __init__(self, error: BaseException):
        super().__init__(str(error))
        self.error = error


@dataclass
class PollTarget:
    """One fetch of one robot on one schedule, and what came of it."""

    reach: Reachability
    fetch: Fetch
    interval: float
    offset: float = 0.0
    """Seconds before the first fetch (spreads robots over their interval)."""
    timeout: float | None = None
    """A fetch running longer is cancelled and counts as a ``timeout`` failure."""
    name: str = ""
    """The task's name."""
    label: str = ""
    """What its failure reasons start with (``host:port unit 1``)."""
    probe: bool = True
    """The robot's first target: the only one that tries while the robot is down."""
    attempts: int = 0
    failures: int = 0
    late: int = 0
    """Slots skipped because a fetch (or the loop) ran past them."""

    def __post_init__(self) -> None:
        if self.interval < 0 or self.offset < 0 or (self.timeout is not None and self.timeout <= 0):
            raise ValueError("interval and offset must be >= 0, timeout > 0")

    async def poll_once(self) -> bool:
        """One fetch now, failures counted as for a scheduled one; True when it reached the robot."""
        self.attempts += 1
        deadline = None
        try:
            if self.timeout is None:
                await self.fetch()
            else:
                async with asyncio.timeout(self.timeout) as deadline:
                    await self.fetch()
        except self.reach.ends:
            raise
        except ConnectorError as exc:
            reason, category = str(exc), exc.category
        except TimeoutError as exc:
            expired = deadline is not None and deadline.expired()
            reason = f"no answer within {self.timeout:g} s" if expired else str(exc) or "timed out"
            category = "timeout"
        except Exception as exc:  # a surprise stays this robot's failure: the other targets go on
            reason, category = f"unexpected {type(exc).__name__}: {exc}"[:300], "internal"
        else:
            self.reach.reached()
            return True
        self.failures += 1
        self.reach.failed(f"{self.label}: {reason}" if self.label else reason, category)
        return False


class Poller:
    """Runs targets, one task each, until cancelled: see the module docstring for the rules.

    ``clock`` and ``sleep`` default to :func:`time.monotonic` and :func:`asyncio.sleep`; a test passes
    its own to count fetches per slot without timing anything.
    """

    def __init__(
        self,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[object]] = asyncio.sleep,
    ):
        self.targets: list[PollTarget] = []
        self._clock = clock
        self._sleep = sleep

    def add(self, target: PollTarget) -> PollTarget:
        """Run ``target`` with the others (before :meth:`run`); the first of a robot's targets is its probe."""
        target.probe = not any(t.reach is target.reach for t in self.targets)
        self.targets.append(target)
        return target

    def poll(
        self,
        reach: Reachability,
        fetch: Fetch,
        interval: float,
        *,
        offset: float = 0.0,
        timeout: float | None = None,
        name: str = "",
        label: str = "",
    ) -> PollTarget:
        """:meth:`add` the :class:`PollTarget` of these."""
        return self.add(PollTarget(reach, fetch, interval, offset, timeout, name, label))

    @property
    def late(self) -> int:
        """Slots skipped, over every target."""
        return sum(t.late for t in self.targets)

    async def run(self) -> None:
        """Poll every target until cancelled, or until a :class:`SessionReach` ends it: then raises why."""
        try:
            async with asyncio.TaskGroup() as group:
                for target in self.targets:
                    group.create_task(self._run(target), name=target.name or f"poll {target.reach.robot.prefix}")
        except BaseExceptionGroup as group:
            for exc in group.exceptions:
                if isinstance(exc, _Ended):
                    raise exc.error from exc.error.__cause__
            raise

    async def _run(self, target: PollTarget) -> None:
        try:
            await self.run_target(target)
        except Exception as exc:  # out of the task group as it is, not in an ExceptionGroup
            raise _Ended(exc) from None

    async def run_target(self, target: PollTarget) -> None:
        """Poll one target until cancelled (or until its :class:`SessionReach` ends: raises why)."""
        task = asyncio.current_task()
        reach, clock, sleep, interval = target.reach, self._clock, self._sleep, target.interval
        if target.offset > 0:
            await sleep(target.offset)
        due = clock()
        eager = 0
        while True:
            if reach.down and not target.probe:
                await reach.wait_up()
                due = clock()
            ok = await target.poll_once()
            if task is not None and task.cancelling():
                # a fetch can swallow a cancel that lands as its answer arrives (wait_for before 3.12):
                # without this a back-to-back poll would never stop
                raise asyncio.CancelledError
            if not ok and reach.down and not target.probe:
                continue  # the probe tries on its own; this one waits for it
            now = clock()
            due += interval
            if due < now and interval > 0:
                missed = math.ceil((now - due) / interval)  # a slot at exactly now is still on time
                target.late += missed
                due += missed * interval
            elif due < now:
                due = now
            if not ok:
                if (lost := reach.lost()) is not None:
                    raise lost
                retry = now + reach.retry_delay()
                if reach.down or retry > due:  # while down the schedule starts again from each probe
                    due = retry
            if due > now:
                await sleep(due - now)
                eager = 0
            else:
                # back to back: a fetch's I/O yields to the loop already; a yield of our own (a whole
                # loop turn) every _EAGER polls keeps one that never waits from starving the others
                eager += 1
                if eager >= _EAGER:
                    await sleep(0)
                    eager = 0
