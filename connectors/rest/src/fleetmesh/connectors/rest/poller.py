"""Periodic polling of one endpoint of one robot, into the robot's state and telemetry."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from fleetmesh.connectors.rest.config import EndpointConfig
from fleetmesh.connectors.rest.errors import BadResponse, RequestError
from fleetmesh.connectors.rest.link import RobotLink
from fleetmesh.gateway.sdk import StateNormalizer, TelemetryNormalizer

__all__ = ["CompiledEndpoint", "EndpointPoller"]


class CompiledEndpoint:
    """An endpoint's config with its normalizers compiled once, shared by every robot."""

    def __init__(self, config: EndpointConfig):
        self.config = config
        self.state = StateNormalizer(config.state) if config.state is not None else None
        self.telemetry = TelemetryNormalizer(config.telemetry) if config.telemetry else None


class EndpointPoller:
    """Polls one endpoint of one robot every ``period``; while the robot is down only the first endpoint
    probes it, paced by the robot's backoff, and the others wait until it answers again."""

    def __init__(self, link: RobotLink, endpoint: CompiledEndpoint, index: int,
                 observer: Callable[[Any], None] | None = None):
        self.link = link
        self.observer = observer
        """Also given every answer (the map watcher reads the current map id from the status)."""
        self.endpoint = endpoint
        self.index = index
        cfg = endpoint.config
        self.period = cfg.period
        self.method = cfg.method
        self.path = str(cfg.path.render(link.vars))
        self.body: Any = cfg.body.render(link.vars) if cfg.body is not None else None

    async def poll_once(self) -> bool:
        """One poll: True when a document was mapped and published."""
        link = self.link
        stats = link.stats
        stats.attempts += 1
        try:
            doc = await link.call(self.method, self.path, self.body)
        except BadResponse as exc:
            link.reachable()
            link.handle.reject(exc.category, str(exc))
            stats.failed += 1
            return False
        except RequestError as exc:
            link.failed(exc)
            stats.failed += 1
            return False
        except Exception as exc:  # a surprise stays this robot's failure: the other robots go on
            link.failed(RequestError(f"{self.method} {self.path}: unexpected {type(exc).__name__}: {exc}"[:300]))
            stats.failed += 1
            return False
        link.reachable()
        ep = self.endpoint
        try:
            ok = link.handle.ingest(doc, state=ep.state, telemetry=ep.telemetry, replace=ep.config.replace)
            if self.observer is not None:
                self.observer(doc)
        except Exception as exc:
            link.handle.reject("internal", f"cannot map the answer: {type(exc).__name__}: {exc}"[:300])
            ok = False
        if ok:
            stats.ok += 1
        else:
            stats.failed += 1
        return ok

    async def run(self, offset: float = 0.0) -> None:
        """Poll until cancelled, starting after ``offset`` seconds (spreads robots over the period)."""
        link = self.link
        if offset > 0:
            await asyncio.sleep(offset)
        due = time.monotonic()
        while True:
            if link.down and self.index != 0:
                await link.recovered.wait()
                due = time.monotonic()
            await self.poll_once()
            if link.down and self.index == 0:
                await asyncio.sleep(link.backoff.next_delay())
                due = time.monotonic()
                continue
            due += self.period
            now = time.monotonic()
            if due < now:
                missed = int((now - due) / self.period) + 1
                link.stats.late += missed
                due += missed * self.period
            await asyncio.sleep(due - now)
