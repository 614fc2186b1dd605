"""Starting the platforms' egresses: the runtime's side of the egress contract.

The runtime builds each egress its narrow :class:`~fleetmesh.gateway.contracts.egress.EgressContext`
(the egress never sees the :class:`~fleetmesh.gateway.engine.runtime.Gateway`), starts it, and on a
reload starts the egress of a changed platform again.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleetmesh.gateway.configmodels import EgressConfig, PlatformConfig
from fleetmesh.gateway.contracts.egress import Egress, EgressContext
from fleetmesh.gateway.errors import plugin_code

if TYPE_CHECKING:
    from fleetmesh.gateway.engine.runtime import Gateway

__all__ = ["buffer_path", "egress_context", "open_egress", "start_egress"]

log = logging.getLogger(__name__)


def buffer_path(gateway: Gateway, platform: PlatformConfig, config: EgressConfig) -> Path:
    """Where a platform's disk buffer lives: its ``buffer.path`` (relative to the config file's folder),
    by default ``fleetmesh-buffer/<gateway>-<platform>.sqlite``."""
    cfg = gateway.config
    base = cfg.path.parent if cfg.path.name and not str(cfg.path).startswith("<") else Path.cwd()
    raw = config.buffer.path or f"fleetmesh-buffer/{cfg.gateway.id}-{platform.id}.sqlite"
    path = Path(raw).expanduser()
    return path if path.is_absolute() else base / path


def egress_context(gateway: Gateway, platform: PlatformConfig, config: EgressConfig) -> EgressContext:
    """The narrow context the runtime gives one platform's egress."""
    return EgressContext(
        platform,
        config,
        bus=gateway.bus,
        commands=gateway.commands,
        tap=gateway.tap,
        authorizer=gateway.authorizer,
        gateway_id=gateway.id,
        log_interval=gateway.config.gateway.log_interval,
        buffer_path=buffer_path(gateway, platform, config),
    )


async def open_egress(gateway: Gateway, platform: PlatformConfig) -> Egress[Any] | None:
    """Start the egress of one platform (None when it has none); on failure it is closed again and
    :class:`~fleetmesh.gateway.engine.runtime.StartError` names the platform. At start and on a reload."""
    cfg = platform.egress
    if cfg is None:
        return None
    cls = gateway.registry.egresses[cfg.type]
    egress: Egress[Any] | None = None
    started = time.monotonic()
    try:
        with plugin_code():  # its SystemExit is its failure to start, too
            egress = cls(platform, cfg, egress_context(gateway, platform, cfg))  # may load a certificate
            await egress.start()
    except BaseException as exc:
        if egress is not None:
            await egress.close()
        if isinstance(exc, Exception):
            from fleetmesh.gateway.engine.runtime import StartError  # runtime imports this module

            raise StartError(f"platform {platform.id}: egress {cfg.type}: {exc}") from exc
        raise
    log.info("egress %s for platform %s up in %.2f s", cfg.type, platform.id, time.monotonic() - started)
    return egress


async def start_egress(gateway: Gateway) -> list[Egress[Any]]:
    """Start the egress of every platform that has one; returns them (closed on stop)."""
    out: list[Egress[Any]] = []
    for platform in gateway.config.platforms:
        try:
            egress = await open_egress(gateway, platform)
        except BaseException:
            for e in out:
                await e.close()
            raise
        if egress is not None:
            out.append(egress)
    return out
