"""The gateway runtime: one bus, every configured connector and service, supervised.

:class:`Gateway` opens the bus, declares its liveliness token, the last-value
cache and the stats queryable, then runs each connector and service as an
asyncio task under :func:`~fleetmesh.gateway.infra.supervisor.supervise`: a crash is
logged, the connector's robots are published offline, and it is restarted
with exponential backoff and jitter.

A start that fails part-way (the bus port taken, a connector that cannot be
built, an egress whose buffer file is corrupt or whose port is busy) stops
everything already started, robots' and the gateway's liveliness tokens
included, then raises :class:`StartError` with one line naming what failed.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

import zenoh

from fleetmesh.gateway import keys
from fleetmesh.gateway.config import LoadedConfig
from fleetmesh.gateway.configmodels import ConnectorConfig, PlatformConfig, ServiceConfig
from fleetmesh.gateway.contracts.commands import CommandPath
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext
from fleetmesh.gateway.contracts.plugins import Registry, registry
from fleetmesh.gateway.contracts.service import Service, ServiceContext
from fleetmesh.gateway.contracts.tap import PublishTap
from fleetmesh.gateway.engine.health import Health, service_key
from fleetmesh.gateway.errors import contained, failure, plugin_code
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.counters import Counters, GatewayStats
from fleetmesh.gateway.infra.lvc import LastValueCache
from fleetmesh.gateway.infra.routing import Authorizer
from fleetmesh.gateway.infra.site import SiteFrames
from fleetmesh.gateway.infra.supervisor import supervise

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.egress import Egress
    from fleetmesh.gateway.engine.ops import OpsEndpoint

__all__ = ["Gateway", "StartError", "close_within"]

log = logging.getLogger(__name__)

STOP_TIMEOUT = 10.0
"""Seconds the gateway waits for its tasks to stop."""


class StartError(Exception):
    """The gateway could not start; what it had started is stopped. The message is one line: what failed, why."""


def one_line(exc: BaseException) -> str:
    """An error as one line: its message with the whitespace folded, else its type's name."""
    return " ".join(str(exc).split()) or type(exc).__name__


async def close_within(what: str, close: Callable[[], Awaitable[None]]) -> None:
    """Await a plugin's ``close()`` for at most STOP_TIMEOUT; a failure or an overrun is logged, never raised:
    one close that never returned held the whole stop, one that raised skipped every close after it."""
    try:
        async with asyncio.timeout(STOP_TIMEOUT):
            await contained(close())
    except TimeoutError:
        log.error("closing %s did not finish within %.0f s; leaving it", what, STOP_TIMEOUT)
    except Exception as exc:
        log.error("closing %s failed: %s", what, failure(exc), exc_info=exc)


def warn_unset_secrets(platforms: list[PlatformConfig]) -> None:
    """Name each platform whose ``token_env`` is not set (at start and on a reload): all its commands are refused."""
    for platform in platforms:
        if platform.token_env and platform.secret() is None:
            log.warning(
                "platform %s: %s is not set; every command of this platform is refused", platform.id, platform.token_env
            )


class Gateway:
    """A running gateway: ``async with Gateway(config) as gw: await gw.wait()``."""

    def __init__(self, config: LoadedConfig, plugins: Registry | None = None, bus: Bus | None = None):
        self.config = config
        self.registry = plugins or registry()
        self.bus = bus or Bus(config.bus)
        self.id = config.gateway.id
        self.stats = GatewayStats(self.id)
        self.cache = LastValueCache(self.bus)
        self.authorizer = Authorizer(config.platforms)
        self.sites = SiteFrames(self.bus, config.gateway.sites, config.gateway.log_interval)
        self.connectors: list[Connector[Any]] = []
        self.contexts: dict[str, ConnectorContext] = {}
        self.commands = CommandPath(
            self.bus,
            self.authorizer,
            self.contexts,
            lambda: self.config.gateway.command_timeout,
            config.gateway.log_interval,
            max_per_robot=config.gateway.max_commands_per_robot,
            max_per_platform=config.gateway.max_commands_per_platform,
        )
        """The one command path: the bus's command queryables and every egress send through it."""
        self.tap = PublishTap(self.bus, config.gateway.log_interval)
        """What connectors publish (and the bus carries), fanned out to the egresses."""
        self.services: list[Service[Any]] = []
        self.extensions: list[Egress[Any]] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._stopped = asyncio.Event()
        self.reloading = asyncio.Lock()
        """Held by a config reload: one at a time, and :meth:`stop` waits for the one running."""
        self.health = Health(self)
        self.ops: OpsEndpoint | None = None
        """The /metrics, /healthz, /readyz endpoint when the config has a ``metrics:`` section."""

    async def start(self) -> None:
        """Open the bus and start every connector, service and egress; on failure, stop them and raise
        :class:`StartError`."""
        self._step = "bus"
        try:
            await self._start()
        except BaseException as exc:
            await self.stop()
            if isinstance(exc, StartError):
                raise StartError(self._redacted(one_line(exc))) from exc.__cause__
            if isinstance(exc, Exception):
                raise StartError(self._redacted(f"{self._step}: {one_line(exc)}")) from exc
            raise

    def _redacted(self, text: str) -> str:
        """``text`` with every value the config took from the environment shown as written (``${NAME}``): Zenoh
        says ``invalid type: string "<the value>"`` of a secret put at the wrong key."""
        source = self.config.source
        return source.redact((), text) if source is not None else text

    async def _start(self) -> None:
        warn_unset_secrets(self.config.platforms)
        await self.bus.open()
        self.cache.start()
        self.bus.queryable(keys.stats(self.id), self._answer_stats)
        self.bus.queryable(keys.health(self.id), self.health.answer, exact=True)
        if self.config.metrics is not None:
            from fleetmesh.gateway.engine.ops import OpsEndpoint

            self._step = "metrics endpoint"
            self.ops = OpsEndpoint(self, self.config.metrics)
            await self.ops.start()
        self._step = "bus"
        self.bus.token(keys.gateway(self.id))
        self._step = "site frames"
        await self.sites.start()
        for cfg in self.config.connectors:
            self._step = f"connector {cfg.name}"
            self.start_connector(cfg)
        for scfg in self.config.services:
            self._step = f"service {scfg.name}"
            self.start_service(scfg)
        from fleetmesh.gateway.engine.egresses import start_egress

        self._step = "egress"
        self.extensions = await start_egress(self)
        self.health.start()
        log.info(
            "gateway %s up: %d connectors, %d services, bus %s (zid %s)",
            self.id,
            len(self.connectors),
            len(self.services),
            self.config.bus.mode,
            self.bus.zid,
        )

    def start_connector(self, cfg: ConnectorConfig, connector: Connector[Any] | None = None) -> ConnectorContext:
        """Build (unless a reload built it already) and run the connector of one block; the egresses hear it
        through the tap, its robots' commands come through the command path."""
        with plugin_code():
            connector = connector or self.registry.connectors[cfg.type](cfg)
        context = ConnectorContext(
            connector,
            self.bus,
            self.stats,
            self.config.gateway,
            self.cache,
            commands=self.commands,
            site=self.sites,
            tap=self.tap,
        )
        self.connectors.append(connector)
        self.contexts[context.name] = context
        self._spawn(
            f"connector {context.name}",
            lambda: self.health.run(context.name, connector.run(context)),
            on_crash=lambda exc, delay: self._connector_crashed(context, exc, delay),
        )
        return context

    async def stop_connector(self, name: str, reason: str) -> None:
        """Stop one running connector: its task, its connection, its robots published offline with ``reason``."""
        context = self.contexts.pop(name)
        await self._cancel(f"connector {name}")
        self.connectors.remove(context.connector)
        await close_within(f"connector {name}", context.connector.close)
        context.all_offline(f"connector {name} {reason}")
        context.close()
        self.health.runs.pop(name, None)

    def start_service(self, cfg: ServiceConfig, service: Service[Any] | None = None) -> Service[Any]:
        """Build (unless a reload built it already) and run the service of one block."""
        with plugin_code():
            service = service or self.registry.services[cfg.type](cfg)
        counters = self.stats.connector(service_key(service.name))
        context = ServiceContext(service, self.bus, self.config.gateway, counters)
        self.services.append(service)
        self._spawn(
            f"service {service.name}",
            lambda: self.health.run_service(service.name, service.run(context)),
            on_crash=lambda exc, _delay: self._crashed(counters, exc),
        )
        return service

    async def stop_service(self, name: str) -> None:
        """Stop one running service and close it."""
        service = next(s for s in self.services if s.name == name)
        await self._cancel(f"service {name}")
        self.services.remove(service)
        await close_within(f"service {name}", service.close)
        self.health.runs.pop(service_key(name), None)

    async def _cancel(self, name: str) -> None:
        tasks = [t for t in self._tasks if t.get_name() == name]
        for task in tasks:
            task.cancel()
            self._tasks.remove(task)
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=STOP_TIMEOUT)
            for task in stuck:
                log.error("%s did not stop within %.0f s; leaving it", task.get_name(), STOP_TIMEOUT)

    def _spawn(self, name: str, run: Any, on_crash: Any = None) -> None:
        task = asyncio.create_task(supervise(name, run, self.config.gateway.restart, on_crash), name=name)
        self._tasks.append(task)

    @staticmethod
    def _crashed(counters: Counters, exc: BaseException) -> None:
        counters.restarts += 1
        counters.error(f"crashed: {failure(exc)}")

    def _connector_crashed(self, context: ConnectorContext, exc: BaseException, delay: float) -> None:
        self._crashed(context.counters, exc)
        context.all_offline(f"connector {context.name} crashed: {one_line(exc)}; restarting in {delay:.1f} s")

    def stats_dict(self) -> dict[str, Any]:
        """Every counter of this gateway, the egresses' (per platform) included."""
        data = self.stats.as_dict()
        data["egress"] = {e.platform.id: e.stats() for e in self.extensions if hasattr(e, "stats")}
        data["bus"] = {"rejected_wildcard_queries": dict(self.bus.rejected_wildcards)}
        data["commands"] = {"in_flight": dict(self.commands.in_flight.platforms), "busy": dict(self.commands.busy)}
        return data

    def _answer_stats(self, query: zenoh.Query) -> None:
        query.reply(keys.stats(self.id), json.dumps(self.stats_dict()), encoding=zenoh.Encoding.APPLICATION_JSON)

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` was called (a reload from then on does nothing)."""
        return self._stopped.is_set()

    async def wait(self) -> None:
        """Until :meth:`stop` is called."""
        await self._stopped.wait()

    async def stop(self) -> None:
        """Stop every task, close connectors and services, close the bus."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        async with self.reloading:  # a reload half done would go on starting blocks on the stopped gateway
            pass
        await self.health.stop()
        for task in self._tasks:
            task.cancel()
        if self._tasks:
            _, stuck = await asyncio.wait(self._tasks, timeout=STOP_TIMEOUT)
            for task in stuck:  # a task that swallowed its cancellation must not hang the shutdown
                log.error("%s did not stop within %.0f s; leaving it", task.get_name(), STOP_TIMEOUT)
        self.bus.leaving()  # the tokens and publishers go with the session's close, at once
        for connector, context in zip(self.connectors, self.contexts.values(), strict=True):
            await close_within(f"connector {connector.name}", connector.close)
            context.all_offline("gateway stopping")
            context.close()
        # After the connectors: their last offline states reach the egress buffers too.
        for ext in self.extensions:
            await close_within(f"the egress of platform {ext.platform.id}", ext.close)
        for service in self.services:
            await close_within(f"service {service.name}", service.close)
        self.tap.close()
        if self.ops is not None:
            await self.ops.close()
        self.sites.close()
        await self.bus.close()

    async def __aenter__(self) -> Gateway:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()
