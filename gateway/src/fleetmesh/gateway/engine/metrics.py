"""Prometheus metrics of a running gateway: a collector over its existing counters, read at scrape time.

Nothing is counted twice: :class:`GatewayCollector` turns the gateway's
:class:`~fleetmesh.gateway.infra.counters.Counters` (per connector, per service and,
opt-in, per robot), the egresses' buffers and the health checks into metric
families when Prometheus scrapes. Names follow the Prometheus conventions
(``fleetmesh_`` prefix, ``_total`` counters, base units: seconds, bytes);
labels are few by default: ``connector``, ``service``, ``platform``, and a
category or status from a short fixed vocabulary. ``metrics.per_robot: true``
adds ``fleetmesh_robot_*`` series labelled ``connector`` and ``robot``
(``<fleet>/<id>``). docs/metrics.md lists every family.
"""

from __future__ import annotations

import asyncio
import gzip
import importlib.metadata as md
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector
from prometheus_client.exposition import choose_encoder, gzip_accepted
from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    InfoMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector

from fleetmesh.gateway.contracts.egress import Egress
from fleetmesh.gateway.infra.counters import Counters

if TYPE_CHECKING:
    from fleetmesh.gateway.engine.runtime import Gateway

__all__ = ["Exposition", "GatewayCollector", "gateway_registry"]

Series = Sequence[tuple[tuple[str, ...], Counters]]
"""Label values, and the counters they name."""


def _version() -> str:
    try:
        return md.version("fleetmesh-gateway")
    except md.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def _counter(
    name: str, doc: str, labels: Sequence[str], series: Series, value: Callable[[Counters], float]
) -> CounterMetricFamily:
    family = CounterMetricFamily(name, doc, labels=list(labels))
    for values, counters in series:
        family.add_metric(list(values), value(counters))
    return family


def _by_key(
    name: str, doc: str, labels: Sequence[str], key: str, series: Series, table: Callable[[Counters], dict[str, int]]
) -> CounterMetricFamily:
    family = CounterMetricFamily(name, doc, labels=[*labels, key])
    for values, counters in series:
        for k, n in sorted(table(counters).items()):
            family.add_metric([*values, k], n)
    return family


def _histogram(name: str, doc: str, labels: Sequence[str], series: Series) -> HistogramMetricFamily:
    family = HistogramMetricFamily(name, doc, labels=list(labels))
    for values, counters in series:
        h = counters.command_seconds
        cumulative, buckets = 0, []
        for bound, n in zip([*h.bounds, math.inf], h.counts, strict=True):
            cumulative += n
            buckets.append(("+Inf" if bound == math.inf else repr(bound), cumulative))
        family.add_metric(list(values), buckets, h.sum)
    return family


def counter_families(prefix: str, labels: Sequence[str], series: Series, restarts: bool = True) -> Iterator[Metric]:
    """The families of a group of Counters (connectors, services or robots), named ``<prefix>_...``."""
    yield _counter(f"{prefix}_messages_received", "Vendor messages that arrived.", labels, series, lambda c: c.received)
    yield _counter(
        f"{prefix}_messages_published", "Schema messages published on the bus.", labels, series, lambda c: c.normalized
    )
    yield _counter(
        f"{prefix}_messages_unchanged",
        "Schema messages not published: unchanged (on_change).",
        labels,
        series,
        lambda c: c.unchanged,
    )
    yield _by_key(
        f"{prefix}_messages_rejected",
        "Messages refused, by category.",
        labels,
        "category",
        series,
        lambda c: c.rejected,
    )
    yield _by_key(
        f"{prefix}_failures",
        "Failed attempts to reach a robot, by category.",
        labels,
        "category",
        series,
        lambda c: c.failures,
    )
    yield _by_key(f"{prefix}_commands", "Command replies, by status.", labels, "status", series, lambda c: c.commands)
    yield _histogram(
        f"{prefix}_command_duration_seconds", "Seconds from a command's arrival to its reply.", labels, series
    )
    yield _counter(
        f"{prefix}_reconnects", "Connections re-established or retried.", labels, series, lambda c: c.reconnects
    )
    if restarts:
        yield _counter(f"{prefix}_restarts", "Restarts after a crash.", labels, series, lambda c: c.restarts)
    last = GaugeMetricFamily(
        f"{prefix}_last_error_timestamp_seconds", "When the latest error happened (Unix time).", labels=list(labels)
    )
    for values, counters in series:
        if counters.last_error_at is not None:
            last.add_metric(list(values), counters.last_error_at)
    yield last


class GatewayCollector(Collector):
    """Every metric of one gateway, computed from its counters when scraped."""

    def __init__(self, gateway: Gateway, per_robot: bool = False):
        self.gateway = gateway
        self.per_robot = per_robot

    def collect(self) -> Iterable[Metric]:
        """The metric families (called by the registry at every scrape, on the gateway's event loop)."""
        gw = self.gateway
        info = InfoMetricFamily("fleetmesh_gateway", "The gateway.")
        info.add_metric([], {"gateway": gw.id, "version": _version()})
        yield info
        yield GaugeMetricFamily(
            "fleetmesh_gateway_start_time_seconds", "When the gateway started (Unix time).", value=gw.stats.started
        )
        yield from self._health()
        yield from self._connectors()
        services = [
            ((name.removeprefix("service:"),), c)
            for name, c in gw.stats.connectors.items()
            if name.startswith("service:")
        ]
        yield from counter_families("fleetmesh_service", ["service"], services)
        yield from self._commands()
        yield from self._egress()

    def _commands(self) -> Iterator[Metric]:
        path = self.gateway.commands
        in_flight = GaugeMetricFamily(
            "fleetmesh_commands_in_flight", "Commands being carried out, by issuing platform.", labels=["platform"]
        )
        for platform, n in sorted(path.in_flight.platforms.items()):
            in_flight.add_metric([platform], n)
        busy = CounterMetricFamily(
            "fleetmesh_commands_busy",
            "Commands answered busy: past max_commands_per_robot or max_commands_per_platform.",
            labels=["platform"],
        )
        for platform, n in sorted(path.busy.items()):
            busy.add_metric([platform], n)
        yield from (in_flight, busy)

    def _health(self) -> Iterator[Metric]:
        health = self.gateway.health
        yield GaugeMetricFamily(
            "fleetmesh_event_loop_lag_seconds",
            "How late the event loop ran a timer, last measured.",
            value=health.monitor.lag,
        )
        yield GaugeMetricFamily(
            "fleetmesh_event_loop_lag_worst_seconds",
            "The worst event-loop lag within the health window.",
            value=health.monitor.worst(),
        )
        yield GaugeMetricFamily(
            "fleetmesh_gateway_ready", "1 when /readyz answers 200.", value=1.0 if health.readyz()["ready"] else 0.0
        )

    def _connectors(self) -> Iterator[Metric]:
        contexts = list(self.gateway.contexts.values())
        info = InfoMetricFamily("fleetmesh_connector", "A configured connector.", labels=["connector"])
        robots = GaugeMetricFamily("fleetmesh_connector_robots", "Robots the connector serves.", labels=["connector"])
        online = GaugeMetricFamily("fleetmesh_connector_robots_online", "Of those, online now.", labels=["connector"])
        for ctx in contexts:
            info.add_metric(
                [ctx.name], {"type": ctx.connector.type_name, "protocol": ctx.protocol, "fleet": ctx.config.fleet}
            )
            robots.add_metric([ctx.name], len(ctx.robots))
            online.add_metric([ctx.name], sum(1 for r in ctx.robots.values() if r.online))
        yield from (info, robots, online)
        yield from counter_families("fleetmesh_connector", ["connector"], [((c.name,), c.counters) for c in contexts])
        if not self.per_robot:
            return
        handles = [(c.name, h) for c in contexts for h in c.robots.values()]
        up = GaugeMetricFamily(
            "fleetmesh_robot_online", "1 while the robot is reachable.", labels=["connector", "robot"]
        )
        for name, h in handles:
            up.add_metric([name, f"{h.fleet}/{h.robot_id}"], 1.0 if h.online else 0.0)
        yield up
        yield from counter_families(
            "fleetmesh_robot",
            ["connector", "robot"],
            [((name, f"{h.fleet}/{h.robot_id}"), h.counters) for name, h in handles],
            restarts=False,
        )

    def _egress(self) -> Iterator[Metric]:
        egresses = [e for e in self.gateway.extensions if isinstance(e, Egress)]
        label = ["platform"]

        def gauge(name: str, doc: str, value: Callable[[Egress], float]) -> GaugeMetricFamily:
            family = GaugeMetricFamily(name, doc, labels=label)
            for e in egresses:
                family.add_metric([e.platform.id], value(e))
            return family

        def counter(name: str, doc: str, value: Callable[[Egress], float]) -> CounterMetricFamily:
            family = CounterMetricFamily(name, doc, labels=label)
            for e in egresses:
                family.add_metric([e.platform.id], value(e))
            return family

        info = InfoMetricFamily("fleetmesh_egress", "A platform's egress.", labels=label)
        overflow = CounterMetricFamily(
            "fleetmesh_egress_buffer_overflow",
            "Messages lost to a full buffer: the oldest dropped, or the newest refused.",
            labels=[*label, "action"],
        )
        commands = CounterMetricFamily(
            "fleetmesh_egress_commands", "Commands from the platform, by reply status.", labels=[*label, "status"]
        )
        for e in egresses:
            info.add_metric([e.platform.id], {"type": e.type_name})
            overflow.add_metric([e.platform.id, "dropped"], e.buffer.stats.dropped)
            overflow.add_metric([e.platform.id, "refused"], e.buffer.stats.refused)
            for status, n in sorted(e.context.commands.items()):
                commands.add_metric([e.platform.id, status], n)
        yield info
        yield gauge("fleetmesh_egress_connected", "1 while the platform is reachable.", lambda e: float(e.connected))
        yield gauge("fleetmesh_egress_buffer_rows", "Messages held for the platform.", lambda e: e.buffer.rows)
        yield gauge("fleetmesh_egress_buffer_bytes", "Payload bytes held for the platform.", lambda e: e.buffer.bytes)
        yield gauge("fleetmesh_egress_buffer_max_rows", "The buffer's bound in messages.", lambda e: e.buffer.max_rows)
        yield gauge("fleetmesh_egress_buffer_max_bytes", "The buffer's bound in bytes.", lambda e: e.buffer.max_bytes)
        yield counter(
            "fleetmesh_egress_messages_buffered", "Messages written to the buffer.", lambda e: e.buffer.stats.appended
        )
        yield counter(
            "fleetmesh_egress_messages_delivered",
            "Messages the platform acknowledged.",
            lambda e: e.buffer.stats.delivered,
        )
        yield overflow
        yield counter(
            "fleetmesh_egress_encode_errors",
            "Messages that could not be encoded for the platform.",
            lambda e: e.encode_errors,
        )
        yield commands


def gateway_registry(gateway: Gateway, per_robot: bool = False) -> CollectorRegistry:
    """A registry with the gateway's collector and the process's (memory, CPU, file descriptors, GC)."""
    registry = CollectorRegistry()
    registry.register(GatewayCollector(gateway, per_robot))
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    return registry


class _Collected:
    """The families of one collection, standing in for a registry: the encoder renders them off the loop."""

    def __init__(self, families: list[Metric]) -> None:
        self._families = families

    def collect(self) -> Iterator[Metric]:
        return iter(self._families)


def _rendered(encoder: Callable[[_Collected], bytes], families: _Collected, gzipped: bool) -> bytes:
    body = encoder(families)
    return gzip.compress(body, compresslevel=1) if gzipped else body  # level 1: 10x smaller, 3x faster than 6


class Exposition:
    """Scrape bodies of one registry, the text format or OpenMetrics (when ``accept`` asks for it).

    The registry is collected on the event loop (the collectors read the gateway's live state) and
    the families rendered in a worker thread: with ``per_robot`` on 10,000 robots a scrape is
    200,000 samples, 20 MB, about 1 s to collect and 1-2 s more to render, and it was all on the
    loop. Scrapes that arrive while one is collected and rendered share its body: eight
    scrapers at once stalled the loop eight times as long, past their scrape timeouts.
    A scraper that accepts gzip (Prometheus does) gets the body gzipped, in the same thread:
    about a tenth of the bytes (a plain 6 MB body took a scraper on a 100 kB/s link a minute,
    past Prometheus's 10 s scrape timeout, and was held in memory meanwhile).
    """

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        # a thread of its own: in the loop's default executor a render waited behind map decodes and bus calls
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="metrics")
        self._running: dict[tuple[str, bool], asyncio.Future[bytes]] = {}
        self.renders = 0
        """Bodies rendered (fewer than scrapes when scrapes came together)."""

    async def body(self, accept: str | None, accept_encoding: str | None = None) -> tuple[bytes, str, bool]:
        """The scrape body, its content type, and whether it is gzipped (when ``accept_encoding`` takes gzip)."""
        encoder, content_type = choose_encoder(accept or "")
        gzipped = gzip_accepted(accept_encoding or "")
        key = (content_type, gzipped)
        running = self._running.get(key)
        if running is None:
            families = _Collected(list(self.registry.collect()))
            self.renders += 1
            loop = asyncio.get_running_loop()
            running = loop.run_in_executor(self._thread, _rendered, encoder, families, gzipped)
            self._running[key] = running
            running.add_done_callback(lambda _: self._running.pop(key, None))
        # shielded: a scraper that hangs up does not cancel the body the others wait for
        return await asyncio.shield(running), content_type, gzipped

    def close(self) -> None:
        """Stop the render thread (a render under way finishes unread)."""
        self._thread.shutdown(wait=False, cancel_futures=True)
