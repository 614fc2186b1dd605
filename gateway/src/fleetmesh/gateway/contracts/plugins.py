"""The plugin host: loads every ``fleetmesh`` entry point into one pluggy manager.

A plugin that fails to import is recorded with its distribution's name and
the error, and the others load regardless.
"""

from __future__ import annotations

import importlib.metadata as md
import logging
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import pluggy

from fleetmesh.gateway.contracts import hookspecs
from fleetmesh.gateway.contracts.hookspecs import PROJECT, hookimpl

if TYPE_CHECKING:
    from fleetmesh.gateway.contracts.connector import Connector
    from fleetmesh.gateway.contracts.egress import Egress
    from fleetmesh.gateway.contracts.service import Service

__all__ = [
    "PluginInfo",
    "Registry",
    "add_cli_commands",
    "get_plugin_manager",
    "hookimpl",
    "plugin_manager",
    "registry",
]

log = logging.getLogger(__name__)


@dataclass
class PluginInfo:
    """One entry point: where it comes from and what it provides or why it failed."""

    name: str
    module: str
    distribution: str
    version: str
    provides: list[str] = field(default_factory=list)
    error: str | None = None


class PluginManager(pluggy.PluginManager):
    """pluggy's manager, remembering each entry point's load outcome."""

    def __init__(self) -> None:
        super().__init__(PROJECT)
        self.infos: list[PluginInfo] = []


def _load_entry_points(pm: PluginManager) -> None:
    for ep in sorted(md.entry_points(group=PROJECT), key=lambda e: e.name):
        dist = ep.dist
        info = PluginInfo(
            name=ep.name,
            module=ep.value,
            distribution=dist.metadata["Name"] if dist else "?",
            version=dist.version if dist else "?",
        )
        pm.infos.append(info)
        try:
            plugin = ep.load()
            pm.register(plugin, name=ep.name)
        except (Exception, SystemExit) as exc:  # a broken plugin must not stop the others (sys.exit() on import)
            info.error = f"{type(exc).__name__}: {exc}"
            log.error("plugin %r from %s %s failed to load: %s", ep.name, info.distribution, info.version, info.error)


def get_plugin_manager(load_entry_points: bool = True) -> PluginManager:
    """A fresh plugin manager with the hookspecs added and, by default, every entry point loaded."""
    pm = PluginManager()
    pm.add_hookspecs(hookspecs)
    if load_entry_points:
        _load_entry_points(pm)
    return pm


class Registry:
    """Connector and service classes by ``type_name``, gathered from a plugin manager."""

    def __init__(self, pm: PluginManager) -> None:
        self.pm = pm
        self.connectors: dict[str, type[Connector[Any]]] = {}
        self.services: dict[str, type[Service[Any]]] = {}
        self.egresses: dict[str, type[Egress[Any]]] = {}
        by_plugin = {info.name: info for info in pm.infos}
        for name, plugin in pm.list_name_plugin():
            info = by_plugin.get(name)
            for hook, table, kind in (
                ("fleetmesh_connectors", self.connectors, "connector"),
                ("fleetmesh_services", self.services, "service"),
                ("fleetmesh_egresses", self.egresses, "egress"),
            ):
                impl = getattr(plugin, hook, None)
                if impl is None:
                    continue
                try:
                    classes = impl()
                except Exception as exc:
                    if info:
                        info.error = f"{hook}: {type(exc).__name__}: {exc}"
                    log.error("plugin %r: %s failed: %s", name, hook, exc)
                    continue
                for cls in classes or []:
                    if cls.type_name in table:
                        log.warning("%s type %r provided twice; keeping the first", kind, cls.type_name)
                        continue
                    table[cls.type_name] = cls
                    if info:
                        info.provides.append(f"{kind}:{cls.type_name}")
            if info and getattr(plugin, "fleetmesh_cli_commands", None):
                info.provides.append("cli")


def add_cli_commands(pm: PluginManager, subparsers: Any) -> None:
    """Let every plugin add its commands to ``subparsers``; a plugin whose hook raises is recorded and logged,
    and the others' commands (and the gateway's own) are there regardless."""
    infos = {info.name: info for info in pm.infos}
    for impl in pm.hook.fleetmesh_cli_commands.get_hookimpls():
        try:
            impl.function(subparsers=subparsers)
        except Exception as exc:
            info = infos.get(impl.plugin_name)
            if info is not None:
                info.error = f"fleetmesh_cli_commands: {type(exc).__name__}: {exc}"
            log.error("plugin %r: fleetmesh_cli_commands failed: %s", impl.plugin_name, exc)


@lru_cache(maxsize=1)
def plugin_manager() -> PluginManager:
    """The process-wide plugin manager, every entry point loaded (once). Its hooks are not called:
    a command that only adds its arguments (``fleetmesh_cli_commands``) imports no plugin's classes."""
    return get_plugin_manager()


@lru_cache(maxsize=1)
def registry() -> Registry:
    """The process-wide registry of installed plugins (loaded once, on :func:`plugin_manager`)."""
    return Registry(plugin_manager())
