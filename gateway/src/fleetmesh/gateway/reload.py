"""Config reload without a restart: on SIGHUP, re-read the config and restart only the connectors that changed.

The new file is validated fully first (the same :func:`~fleetmesh.gateway.config.load_config`
as at start); when it does not validate, the gateway keeps running the old
config and logs every error. Otherwise, connector by connector (by name):

* unchanged blocks keep running untouched: their robots stay online, their
  streams go on without a gap;
* a changed block's connector is stopped (its robots published offline with
  the reason ``reconfigured``) and started again from the new block;
* a removed block's connector is stopped; a new block's is started.

Other sections (``gateway``, ``bus``, ``metrics``, ``platforms``, ``services``)
are not applied by a reload: a change there is logged as needing a restart.
Counters carry on (Prometheus sees no reset).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleetmesh.gateway.config import ConfigError, LoadedConfig, load_config
from fleetmesh.gateway.connector import ConnectorContext
from fleetmesh.gateway.egress import Egress

if TYPE_CHECKING:
    from fleetmesh.gateway.runtime import Gateway

__all__ = ["ReloadResult", "install_sighup", "reload"]

log = logging.getLogger(__name__)

STOP_TIMEOUT = 10.0
"""Seconds a stopping connector gets."""

_NOT_RELOADED = ("gateway", "bus", "metrics")


@dataclass
class ReloadResult:
    """What a reload did."""

    ok: bool
    error: str = ""
    started: list[str] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    needs_restart: list[str] = field(default_factory=list)


def _dump(model: Any) -> Any:
    return model.model_dump(mode="json") if model is not None else None


def _blocks(config: LoadedConfig) -> dict[str, Any]:
    return {cfg.name or cfg.type: cfg for cfg in config.connectors}


async def reload(gateway: Gateway, path: str | Path | None = None) -> ReloadResult:
    """Re-read ``path`` (default: the file the gateway was started from) and apply its connectors."""
    path = Path(path or gateway.config.path)
    try:
        new = load_config(path, registry=gateway.registry)
    except ConfigError as exc:
        log.error("reload of %s refused, the running config stays: %s", path, exc)
        return ReloadResult(False, str(exc))
    old = gateway.config
    result = ReloadResult(True)
    result.needs_restart = [s for s in _NOT_RELOADED if _dump(getattr(old, s)) != _dump(getattr(new, s))]
    for section in ("platforms", "services"):
        if [_dump(b) for b in getattr(old, section)] != [_dump(b) for b in getattr(new, section)]:
            result.needs_restart.append(section)
    before, after = _blocks(old), _blocks(new)
    for name, cfg in before.items():
        if name not in after:
            await _stop(gateway, name, "removed from the config")
            result.stopped.append(name)
        elif _dump(cfg) != _dump(after[name]):
            await _stop(gateway, name, "reconfigured")
            result.restarted.append(name)
        else:
            result.unchanged.append(name)
    old.connectors = new.connectors
    for name, cfg in after.items():
        if name in result.restarted or name not in before:
            _start(gateway, cfg)
            if name not in before:
                result.started.append(name)
    if result.needs_restart:
        log.warning("reload of %s: %s changed; restart the gateway to apply", path, ", ".join(result.needs_restart))
    log.info("reloaded %s: started %s, restarted %s, stopped %s, unchanged %s", path,
             *(", ".join(x) or "none" for x in (result.started, result.restarted, result.stopped, result.unchanged)))
    return result


async def _stop(gateway: Gateway, name: str, reason: str) -> None:
    context = gateway.contexts.pop(name)
    tasks = [t for t in gateway._tasks if t.get_name() == f"connector {name}"]
    for task in tasks:
        task.cancel()
        gateway._tasks.remove(task)
    if tasks:
        _, stuck = await asyncio.wait(tasks, timeout=STOP_TIMEOUT)
        for task in stuck:
            log.error("%s did not stop within %.0f s; leaving it", task.get_name(), STOP_TIMEOUT)
    gateway.connectors.remove(context.connector)
    try:
        await context.connector.close()
    except Exception:
        log.exception("closing connector %s failed", name)
    context.all_offline(f"connector {name} {reason}")
    context.close()
    gateway.health.runs.pop(name, None)


def _start(gateway: Gateway, cfg: Any) -> None:
    # the same steps as Gateway.start for one block
    connector = gateway.registry.connectors[cfg.type](cfg)
    context = ConnectorContext(connector, gateway.bus, gateway.stats, gateway.config.gateway, gateway.cache,
                               gateway.authorizer)
    for egress in gateway.extensions:  # a local egress hears every connector's robots
        if isinstance(egress, Egress) and egress.config.source == "local":
            context.on_publish.append(egress._on_publish)
    gateway.connectors.append(connector)
    gateway.contexts[context.name] = context
    gateway._spawn(f"connector {context.name}", lambda: gateway.health.run(context.name, connector.run(context)),
                   on_crash=lambda exc, delay: gateway._connector_crashed(context, exc, delay))


def install_sighup(gateway: Gateway) -> None:
    """Reload on SIGHUP (one reload at a time; a signal during one reloads again after it)."""
    loop = asyncio.get_running_loop()
    state: dict[str, Any] = {"task": None, "again": False}

    async def run() -> None:
        while True:
            state["again"] = False
            try:
                await reload(gateway)
            except Exception:
                log.exception("reload failed")
            if not state["again"]:
                break
        state["task"] = None

    def on_signal() -> None:
        if state["task"] is not None:
            state["again"] = True
            return
        state["task"] = loop.create_task(run(), name="config reload")

    with contextlib.suppress(NotImplementedError, RuntimeError, AttributeError):
        loop.add_signal_handler(signal.SIGHUP, on_signal)
