"""Unit tests of the gateway's small pieces: Backoff, RateLimitedLog, supervise, LastValueCache, Selector."""

from __future__ import annotations

import asyncio
import logging
import random
import string
from collections.abc import Iterator

import pytest
import zenoh
from hypothesis import assume, given
from hypothesis import strategies as st
from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.backoff import Backoff, BackoffConfig
from fleetmesh.gateway.configmodels import BusConfig, PlatformConfig
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.lvc import LastValueCache
from fleetmesh.gateway.infra.routing import Selector
from fleetmesh.gateway.infra.supervisor import supervise
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.gateway.testing import free_port, wait_until

# --------------------------------------------------------------------------- Backoff


def test_backoff_grows_by_its_factor_up_to_the_maximum_and_resets() -> None:
    backoff = Backoff(BackoffConfig(initial=0.5, maximum=4.0, factor=2.0, jitter=0.0))
    assert [backoff.next_delay() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert backoff.failures == 6
    backoff.reset()
    assert (backoff.failures, backoff.next_delay()) == (0, 0.5)


def test_backoff_jitter_stays_within_its_spread_and_is_not_constant() -> None:
    backoff = Backoff(BackoffConfig(initial=1.0, maximum=1.0, jitter=0.2), rng=random.Random(7))
    delays = [backoff.next_delay() for _ in range(200)]
    assert all(0.8 <= d <= 1.2 for d in delays)
    assert len(set(delays)) > 100  # jittered, so that many clients do not retry in step
    assert min(delays) < 0.85 and max(delays) > 1.15


async def test_backoff_wait_sleeps_its_delay() -> None:
    backoff = Backoff(BackoffConfig(initial=0.01, maximum=0.01, jitter=0.0))
    assert await backoff.wait() == 0.01 and backoff.failures == 1


def test_backoff_config_refuses_a_maximum_below_the_initial_delay() -> None:
    with pytest.raises(ValidationError, match="maximum must be at least initial"):
        BackoffConfig(initial=5.0, maximum=1.0)
    with pytest.raises(ValidationError):
        BackoffConfig(factor=0.5)


# --------------------------------------------------------------------------- RateLimitedLog


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def records() -> Iterator[tuple[logging.Logger, Records]]:
    logger = logging.getLogger("test.ratelimit")
    handler = Records()
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    yield logger, handler
    logger.removeHandler(handler)


async def test_a_key_logs_once_per_interval_then_says_how_many_were_suppressed(records) -> None:
    logger, handler = records
    log = RateLimitedLog(logger, interval=0.2)
    assert log.warning("r1:bad_json", "bad %s", "one", extra={"robot": "f/r1"}) is True
    assert [log.warning("r1:bad_json", "bad %s", n) for n in range(5)] == [False] * 5
    assert log.error("r2:bad_json", "other key") is True  # keys are limited apart
    await asyncio.sleep(0.25)
    assert log.warning("r1:bad_json", "bad %s", "again") is True
    first, other, again = handler.records
    assert (first.getMessage(), first.robot, first.suppressed) == ("bad one", "f/r1", 0)  # type: ignore[attr-defined]
    assert other.levelno == logging.ERROR
    assert again.getMessage() == "bad again (5 similar suppressed)" and again.suppressed == 5  # type: ignore[attr-defined]


def test_the_rate_limiter_forgets_keys_past_its_bound(records) -> None:
    logger, handler = records
    log = RateLimitedLog(logger, interval=3600, max_keys=3)
    assert all(log.warning(f"k{i}", "m") for i in range(3))
    assert not log.warning("k0", "m")  # still within the interval
    assert log.warning("k3", "m")  # one key too many: the table starts over, memory stays bounded
    assert log.warning("k0", "m") and len(handler.records) == 5


# --------------------------------------------------------------------------- supervise


async def test_supervise_restarts_a_crashing_run_with_backoff_until_it_returns() -> None:
    runs: list[int] = []
    crashes: list[tuple[str, float]] = []

    async def run() -> None:
        runs.append(len(runs))
        if len(runs) < 3:
            raise RuntimeError(f"crash {len(runs)}")

    await supervise(
        "t",
        run,
        BackoffConfig(initial=0.01, maximum=0.02, jitter=0.0),
        on_crash=lambda exc, delay: crashes.append((str(exc), delay)),
    )
    assert runs == [0, 1, 2]
    assert crashes == [("crash 1", 0.01), ("crash 2", 0.02)]


async def test_supervise_lets_cancellation_through() -> None:
    started = asyncio.Event()

    async def run() -> None:
        started.set()
        await asyncio.Event().wait()

    task = asyncio.create_task(supervise("t", run, BackoffConfig(initial=0.01)))
    await started.wait()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


# --------------------------------------------------------------------------- LastValueCache


async def test_the_last_value_cache_answers_what_a_selector_intersects() -> None:
    port = free_port()
    async with (
        Bus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])) as server,
        Bus(BusConfig(listen=[], connect=[f"tcp/127.0.0.1:{port}"])) as client,
    ):
        cache = LastValueCache(server)
        cache.start()
        json = zenoh.Encoding.APPLICATION_JSON
        cache.update(keys.state("a", "r1"), b'{"v": 1}', json)
        cache.update(keys.state("a", "r1"), b'{"v": 2}', json)  # the latest wins
        cache.update(keys.state("b", "r2"), b'{"v": 3}', json)
        cache.update(keys.presence("a", "r1"), b'{"p": 1}', json)
        assert len(cache) == 3 and cache.get(keys.state("a", "r1")) == b'{"v": 2}'
        replies = await wait_until(lambda: client.get(keys.ALL_STATES), message="the cache answers")
        assert sorted((m.key, m.payload) for m in replies) == [
            (keys.state("a", "r1"), b'{"v": 2}'),
            (keys.state("b", "r2"), b'{"v": 3}'),
        ]
        [one] = await client.get(f"{keys.ROBOT}/b/*/state")
        assert one.key == keys.state("b", "r2")
        cache.forget(keys.robot("a", "r1"))
        assert len(cache) == 1 and cache.get(keys.presence("a", "r1")) is None
        assert [m.key for m in await client.get(keys.ALL_STATES)] == [keys.state("b", "r2")]


# --------------------------------------------------------------------------- Selector


@pytest.mark.parametrize(
    ("patterns", "robot", "selected"),
    [
        (["**"], ("a", "r1"), True),
        (["a/*"], ("a", "r1"), True),
        (["a/*"], ("b", "r1"), False),
        (["*/r1"], ("b", "r1"), True),
        (["*/r1"], ("b", "r10"), False),
        (["a/r-$*"], ("a", "r-7"), True),  # a chunk prefix is written with $*
        ([], ("a", "r1"), False),
        (["a/x", "b/*"], ("b", "y"), True),
        ([f"{keys.ROBOT}/a/*"], ("a", "r1"), True),  # written as a whole key expression
    ],
)
def test_selector_matches_robot_patterns(patterns: list[str], robot: tuple[str, str], selected: bool) -> None:
    selector = Selector(patterns)
    assert selector.matches(*robot) is selected
    assert selector.matches(*robot) is selected  # the memoized answer is the same
    assert selector.matches_key(keys.state(*robot)) is selected


def test_selector_ignores_keys_that_name_no_robot() -> None:
    selector = Selector(["**"])
    assert not selector.matches_key("fleetmesh/gateway/gw/stats")
    assert not selector.matches_key("elsewhere/a/b")


def test_a_bad_robot_pattern_is_a_config_error() -> None:
    with pytest.raises(ValidationError, match="bad robot selector"):
        PlatformConfig(id="p", read=["a/**/**"])


def test_a_url_shows_neither_its_password_nor_its_query_values() -> None:
    from fleetmesh.gateway.sdk import scrubbed, shown_url

    url = "https://fm:pw-5e1@robot.example:8443/api/status?api_key=k-9f2&v=2&flag#top"
    assert shown_url(url) == "https://robot.example:8443/api/status?api_key=***&v=***&flag#top"
    assert shown_url("http://robot/api/status") == "http://robot/api/status"
    said = "HTTPSConnectionPool: Max retries exceeded with url: /api/status?api_key=k-9f2&v=2&flag (pw-5e1)"
    assert "k-9f2" not in scrubbed(said, url) and "pw-5e1" not in scrubbed(said, url)
    assert "k%2F9" not in scrubbed("?key=k%2F9 and key=k/9", "http://h/?key=k%2F9") and "k/9" not in scrubbed(
        "?key=k%2F9 and key=k/9", "http://h/?key=k%2F9"
    )


@given(
    key=st.text(alphabet=string.ascii_letters + "_", min_size=1, max_size=8),
    value=st.text(alphabet=string.ascii_letters + string.digits + "-._~%", min_size=6, max_size=20),
    password=st.text(alphabet=string.ascii_letters + string.digits, min_size=6, max_size=12),
)
def test_no_query_value_or_password_survives_in_what_a_url_shows(key: str, value: str, password: str) -> None:
    from fleetmesh.gateway.sdk import scrubbed, shown_url

    assume(password not in f"GET http://u:h:1/p?{key}=*** failed: ***" and value not in f"GET http://u:h:1/p?{key}")
    url = f"http://u:{password}@h:1/p?{key}={value}"
    shown = shown_url(url)
    assert password not in shown and f"={value}" not in shown and shown.startswith("http://h:1/p?")
    assert value not in scrubbed(f"GET {url} failed: {value}", url)
