"""Health and readiness of a running gateway: what ``/healthz``, ``/readyz`` and ``fleetmesh status`` report.

* **healthy**: the process runs and its event loop is responsive: the worst
  lag of a ticker (how late its sleeps wake up) over the last ``lag_window``
  seconds is under ``max_loop_lag``.
* **ready**: it started and is not stopping, the bus session is up (in client
  mode, or with ``connect`` endpoints, connected to a router or peer), every
  configured connector and service is running (not crashed and waiting to
  restart, not ended), and no egress is stalled (holding messages without delivering any
  for ``egress_stall_after`` seconds).

Each report is a JSON-ready dict whose ``problems`` list says, in words, what is
not healthy or not ready. The same reports answer the bus query
``fleetmesh/gateway/<id>/health`` (on that exact key only).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Awaitable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import zenoh

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import MetricsConfig
from fleetmesh.gateway.contracts.egress import Egress
from fleetmesh.gateway.errors import contained, failure
from fleetmesh.gateway.infra.logformat import bind

if TYPE_CHECKING:
    from fleetmesh.gateway.engine.runtime import Gateway

__all__ = ["TICK", "Health", "LoopMonitor", "service_key"]

log = logging.getLogger(__name__)

TICK = 0.25
"""Seconds between the loop monitor's wake-ups."""

T = TypeVar("T")


def service_key(name: str) -> str:
    """A service's name among the runs and the stats' counters (``service:<name>``, apart from connectors')."""
    return f"service:{name}"


class LoopMonitor:
    """Measures how late the event loop runs a sleeping task: its lag, now and at worst within a window.

    With ``report_after``, a watchdog thread also logs, once per stall, a loop that has not ticked for that many
    seconds, with the line it is stuck in (a plugin's ``time.sleep`` or blocking read holds every connector, and
    only its stack can say whose it is).
    """

    def __init__(self, window: float, interval: float = TICK, report_after: float | None = None):
        self.window = window
        self.interval = interval
        self.report_after = report_after
        self.lag = 0.0
        self.last_tick = time.monotonic()
        self._samples: deque[tuple[float, float]] = deque()
        self._task: asyncio.Task[None] | None = None
        self.on_tick: list[Any] = []
        self._watchdog: threading.Thread | None = None
        self._halt = threading.Event()

    def start(self) -> None:
        """Start ticking (on the running loop), and the watchdog when asked for."""
        if self._task is None:
            self.last_tick = time.monotonic()
            self._task = asyncio.create_task(self._run(), name="loop monitor")
        if self.report_after is not None and self._watchdog is None:
            self._halt.clear()
            self._watchdog = threading.Thread(
                target=self._watch, args=(threading.get_ident(),), name="loop watchdog", daemon=True
            )
            self._watchdog.start()

    def _watch(self, loop_thread: int) -> None:
        assert self.report_after is not None
        reported = None  # the last tick of the stall already reported
        while not self._halt.wait(self.interval):
            tick = self.last_tick
            stalled = time.monotonic() - tick
            if stalled < self.report_after or reported == tick or not self.running:
                continue
            reported = tick
            frame = sys._current_frames().get(loop_thread)
            where = f"{frame.f_code.co_filename}:{frame.f_lineno} ({frame.f_code.co_name})" if frame else "?"
            log.warning(
                "event loop blocked for %.1f s, in %s: a blocking call holds every connector, command and reply",
                stalled,
                where,
                extra={"category": "loop_blocked"},
            )

    async def stop(self) -> None:
        """Stop ticking."""
        self._halt.set()
        if self._watchdog is not None:
            self._watchdog.join(self.interval * 4)
            self._watchdog = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    @property
    def running(self) -> bool:
        """Whether the ticker task is alive."""
        return self._task is not None and not self._task.done()

    def worst(self) -> float:
        """The largest lag within the window, the lag of a tick that is overdue now included."""
        now = time.monotonic()
        overdue = max(0.0, now - self.last_tick - self.interval) if self.running else 0.0
        recent = [lag for t, lag in self._samples if now - t <= self.window]
        return max([overdue, *recent])

    def record(self, now: float, lag: float) -> None:
        """Remember one measured lag (the ticker does; tests may too)."""
        self.lag = lag
        self.last_tick = now
        self._samples.append((now, lag))
        while self._samples and now - self._samples[0][0] > self.window:
            self._samples.popleft()

    async def _run(self) -> None:
        while True:
            planned = time.monotonic() + self.interval
            await asyncio.sleep(self.interval)
            now = time.monotonic()
            self.record(now, max(0.0, now - planned))
            for hook in self.on_tick:
                try:
                    hook(now)
                except Exception:
                    log.exception("loop monitor hook failed")


@dataclass
class _Run:
    """What a supervised connector is doing."""

    state: str = "starting"
    detail: str = ""
    since: float = 0.0


class Health:
    """The health and readiness of one gateway; see the module docstring."""

    def __init__(self, gateway: Gateway):
        self.gateway = gateway
        self.config = gateway.config.metrics or MetricsConfig()
        self.monitor = LoopMonitor(self.config.lag_window, report_after=self.config.max_loop_lag)
        self.monitor.on_tick.append(self._watch_egress)
        self.runs: dict[str, _Run] = {}
        self.started = False
        self.stopping = False
        self._progress: dict[str, tuple[int, float]] = {}
        """Per platform: the egress's delivered count, and when it last moved (or its buffer was empty)."""

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """The gateway finished starting: start the loop monitor."""
        self.started = True
        self.monitor.start()

    async def stop(self) -> None:
        """The gateway is stopping: not ready from now on."""
        self.stopping = True
        await self.monitor.stop()

    async def run(self, name: str, awaitable: Awaitable[T]) -> T:
        """Await one run of connector ``name``, tracking it: running, then crashed or finished.

        Its log lines carry the connector (:func:`~fleetmesh.gateway.infra.logformat.bind`).
        """
        bind(connector=name)
        return await self._tracked(name, awaitable)

    async def run_service(self, name: str, awaitable: Awaitable[T]) -> T:
        """Await one run of service ``name``, tracking it as :meth:`run` does a connector's."""
        return await self._tracked(service_key(name), awaitable)

    async def _tracked(self, key: str, awaitable: Awaitable[T]) -> T:
        run = self.runs[key] = _Run("running", "", time.monotonic())
        try:
            result = await contained(awaitable)  # a plugin's SystemExit is its crash too
        except asyncio.CancelledError:
            run.state, run.since = "stopped", time.monotonic()
            raise
        except Exception as exc:
            run.state, run.detail, run.since = "crashed", failure(exc)[:300], time.monotonic()
            raise
        run.state, run.since = "finished", time.monotonic()
        return result

    # ------------------------------------------------------------------ reports

    def healthz(self) -> dict[str, Any]:
        """Liveness: the event loop's lag (worst within the window) against ``max_loop_lag``."""
        problems = []
        worst = self.monitor.worst()
        if worst > self.config.max_loop_lag:
            problems.append(
                f"event loop lagged {worst:.2f} s within the last {self.config.lag_window:g} s "
                f"(limit {self.config.max_loop_lag:g} s)"
            )
        if self.started and not self.stopping and not self.monitor.running:
            problems.append("the loop monitor is not running")
        return {
            "gateway": self.gateway.id,
            "healthy": not problems,
            "problems": problems,
            "loop_lag_seconds": round(self.monitor.lag, 6),
            "loop_lag_worst_seconds": round(worst, 6),
            "uptime_seconds": round(time.time() - self.gateway.stats.started, 3),
        }

    def readyz(self) -> dict[str, Any]:
        """Readiness: started, bus up, every connector running, no egress stalled."""
        problems: list[str] = []
        if self.stopping:
            problems.append("gateway stopping")
        elif not self.started:
            problems.append("gateway starting")
        bus = self._bus(problems)
        connectors = self._connectors(problems)
        services = self._services(problems)
        egress = self._egress(problems)
        return {
            "gateway": self.gateway.id,
            "ready": not problems,
            "problems": problems,
            "bus": bus,
            "connectors": connectors,
            "services": services,
            "egress": egress,
        }

    def report(self) -> dict[str, Any]:
        """Both, as the bus query answers them."""
        return {"gateway": self.gateway.id, "health": self.healthz(), "readiness": self.readyz()}

    def answer(self, query: zenoh.Query) -> None:
        """Answer ``fleetmesh/gateway/<id>/health`` (declared ``exact``: a wildcard query never reaches this)."""
        key = keys.health(self.gateway.id)
        query.reply(key, json.dumps(self.report()), encoding=zenoh.Encoding.APPLICATION_JSON)

    # ------------------------------------------------------------------ checks

    def _bus(self, problems: list[str]) -> dict[str, Any]:
        bus = self.gateway.bus
        cfg = bus.config
        session = bus.session
        if session is None or session.is_closed():
            problems.append("bus session closed")
            return {"open": False, "mode": cfg.mode}
        routers, peers = len(session.info.routers_zid()), len(session.info.peers_zid())
        if cfg.mode == "client" and not routers:
            problems.append(f"bus: not connected to a router ({', '.join(cfg.connect) or 'scouting'})")
        elif cfg.mode == "peer" and cfg.connect and not (routers or peers):
            problems.append(f"bus: none of {', '.join(cfg.connect)} connected")
        return {"open": True, "mode": cfg.mode, "routers": routers, "peers": peers}

    def _connectors(self, problems: list[str]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        now = time.monotonic()
        names = [c.name or c.type for c in self.gateway.config.connectors]
        for name in names:
            context = self.gateway.contexts.get(name)
            if context is None:
                problems.append(f"connector {name}: not created")
                out[name] = {"state": "not created"}
                continue
            run = self.runs.get(name, _Run(since=now))
            robots = list(context.robots.values())
            out[name] = {
                "state": run.state,
                "for_seconds": round(now - run.since, 3),
                "restarts": context.counters.restarts,
                "robots": len(robots),
                "online": sum(1 for r in robots if r.online),
            }
            self._judge(f"connector {name}", run, out[name], problems)
        return out

    def _services(self, problems: list[str]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        now = time.monotonic()
        for service in self.gateway.services:
            run = self.runs.get(service_key(service.name), _Run(since=now))
            counters = self.gateway.stats.connector(service_key(service.name))
            out[service.name] = {
                "state": run.state,
                "for_seconds": round(now - run.since, 3),
                "restarts": counters.restarts,
            }
            self._judge(f"service {service.name}", run, out[service.name], problems)
        return out

    def _judge(self, what: str, run: _Run, report: dict[str, Any], problems: list[str]) -> None:
        """Add a run's error to its report, and a problem unless it is running."""
        if run.detail:
            report["error"] = run.detail
        if run.state != "running" and not self.stopping:
            said = {"crashed": f"crashed ({run.detail}), restarting", "starting": "not started yet"}
            problems.append(f"{what}: {said.get(run.state, run.state)}")

    def _egress(self, problems: list[str]) -> dict[str, Any]:
        now = time.monotonic()
        self._watch_egress(now)
        out: dict[str, Any] = {}
        for egress in self.gateway.extensions:
            if not isinstance(egress, Egress):
                continue
            pid = egress.platform.id
            rows = egress.buffer.rows
            idle = now - self._progress[pid][1]
            stalled = rows > 0 and idle > self.config.egress_stall_after
            out[pid] = {
                "type": egress.type_name,
                "connected": egress.connected,
                "buffered": rows,
                "seconds_without_delivery": round(idle, 3) if rows else 0.0,
                "stalled": stalled,
            }
            if stalled:
                problems.append(
                    f"egress {pid}: {rows} messages held, none delivered for {idle:.0f} s"
                    f"{'' if egress.connected else ' (platform unreachable)'}"
                )
        return out

    def _watch_egress(self, now: float) -> None:
        for egress in self.gateway.extensions:
            if not isinstance(egress, Egress):
                continue
            pid = egress.platform.id
            delivered = egress.buffer.stats.delivered
            last = self._progress.get(pid)
            if last is None or last[0] != delivered or egress.buffer.rows == 0:
                self._progress[pid] = (delivered, now)
