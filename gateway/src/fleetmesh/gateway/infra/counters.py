"""Counters per connector and per robot, served at ``fleetmesh/gateway/<id>/stats``."""

from __future__ import annotations

import bisect
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

__all__ = ["COMMAND_BUCKETS", "Counters", "GatewayStats", "Histogram"]

COMMAND_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
"""Upper bounds (seconds) of the command-latency buckets: from a local sim's reply to a robot's slow job."""


@dataclass
class Histogram:
    """Counts of observations per bucket (not cumulative), their sum and count; the last bucket is +Inf."""

    bounds: tuple[float, ...] = COMMAND_BUCKETS
    counts: list[int] = field(default_factory=lambda: [0] * (len(COMMAND_BUCKETS) + 1))
    sum: float = 0.0
    count: int = 0

    def __post_init__(self) -> None:
        if len(self.counts) != len(self.bounds) + 1:
            self.counts = [0] * (len(self.bounds) + 1)

    def observe(self, value: float) -> None:
        """Count one observation."""
        self.counts[bisect.bisect_left(self.bounds, value)] += 1
        self.sum += value
        self.count += 1


@dataclass
class Counters:
    """What happened to the messages and commands of one connector or robot."""

    received: int = 0
    normalized: int = 0
    unchanged: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    failures: Counter[str] = field(default_factory=Counter)
    commands: Counter[str] = field(default_factory=Counter)
    command_seconds: Histogram = field(default_factory=Histogram)
    reconnects: int = 0
    restarts: int = 0
    last_error: str | None = None
    last_error_at: float | None = None
    parent: Counters | None = field(default=None, repr=False)

    def receive(self, n: int = 1) -> None:
        """``n`` vendor messages arrived."""
        self.received += n
        if self.parent:
            self.parent.receive(n)

    def normalize(self, n: int = 1) -> None:
        """``n`` messages became schema messages on the bus."""
        self.normalized += n
        if self.parent:
            self.parent.normalize(n)

    def unchange(self, n: int = 1) -> None:
        """``n`` schema messages were not published: they said what the last one said (``on_change``)."""
        self.unchanged += n
        if self.parent:
            self.parent.unchange(n)

    def reject(self, reason: str, n: int = 1) -> None:
        """``n`` messages were refused; ``reason`` is a short category (``bad_json``, ``mapping``, ...)."""
        self.rejected[reason] += n
        if self.parent:
            self.parent.reject(reason, n)

    def fail(self, category: str) -> None:
        """An attempt to reach a robot failed (``connection``, ``timeout``, ``broker``, ``stale``, ...)."""
        self.failures[category] += 1
        if self.parent:
            self.parent.fail(category)

    def command(self, status: str, seconds: float | None = None) -> None:
        """A command ended with ``status``, ``seconds`` after it arrived."""
        self.commands[status] += 1
        if seconds is not None:
            self.command_seconds.observe(seconds)
        if self.parent:
            self.parent.command(status, seconds)

    def reconnect(self) -> None:
        """A connection was re-established or retried."""
        self.reconnects += 1
        if self.parent:
            self.parent.reconnect()

    def error(self, message: str) -> None:
        """Remember the latest error."""
        self.last_error = message[:500]
        self.last_error_at = time.time()
        if self.parent:
            self.parent.error(message)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready view."""
        return {
            "received": self.received,
            "normalized": self.normalized,
            "unchanged": self.unchanged,
            "rejected": dict(self.rejected),
            "failures": dict(self.failures),
            "commands": dict(self.commands),
            "reconnects": self.reconnects,
            "restarts": self.restarts,
            "last_error": self.last_error,
            "last_error_at": self.last_error_at,
        }


@dataclass
class GatewayStats:
    """Every counter of one gateway."""

    gateway_id: str
    started: float = field(default_factory=time.time)
    connectors: dict[str, Counters] = field(default_factory=dict)
    robots: dict[str, Counters] = field(default_factory=dict)

    def connector(self, name: str) -> Counters:
        """The counters of connector ``name`` (created on first use)."""
        return self.connectors.setdefault(name, Counters())

    def robot(self, connector: str, fleet: str, robot_id: str) -> Counters:
        """The counters of one robot, rolling up into its connector's."""
        key = f"{fleet}/{robot_id}"
        if key not in self.robots:
            self.robots[key] = Counters(parent=self.connector(connector))
        return self.robots[key]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready view of every counter."""
        return {
            "gateway": self.gateway_id,
            "uptime": round(time.time() - self.started, 3),
            "connectors": {k: v.as_dict() for k, v in self.connectors.items()},
            "robots": {k: v.as_dict() for k, v in self.robots.items()},
        }
