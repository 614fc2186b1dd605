"""The plugin host: loads every ``fleetmesh`` entry point into one pluggy manager.

A plugin that fails to import is recorded with its distribution's name and
the error, and the others load regardless. A name claimed twice (an
entry-point name, a connector, service or egress type) stays the gateway's
own when it is one of :data:`OWN_DISTRIBUTION`'s, and is used by no claimant
otherwise; each refused claimant says why (the first found won: which one
depended on the order of names and of ``sys.path``, and an installed package
stood in for the built-in ``sim`` connector with one warning).
"""

from __future__ import annotations

import contextlib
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

OWN_DISTRIBUTION = "fleetmesh-gateway"
"""The gateway's own distribution: no other plugin may take a name or type of its plugin."""


@dataclass
class PluginInfo:
    """One entry point: where it comes from and what it provides or why it failed."""

    name: str
    module: str
    distribution: str
    version: str
    provides: list[str] = field(default_factory=list)
    error: str | None = None

    @property
    def origin(self) -> str:
        """``name (distribution version)``, as an error names it."""
        return f"{self.name} ({self.distribution} {self.version})"

    def fail(self, error: str) -> None:
        """Record one more reason this plugin (or part of it) is not used."""
        self.error = error if self.error is None else f"{self.error}; {error}"


class PluginManager(pluggy.PluginManager):
    """pluggy's manager, remembering each entry point's load outcome."""

    def __init__(self) -> None:
        super().__init__(PROJECT)
        self.infos: list[PluginInfo] = []


def _load_entry_points(pm: PluginManager) -> None:
    found = sorted(md.entry_points(group=PROJECT), key=lambda e: e.name)
    infos = []
    for ep in found:
        dist = ep.dist
        info = PluginInfo(
            name=ep.name,
            module=ep.value,
            distribution=dist.metadata["Name"] if dist else "?",
            version=dist.version if dist else "?",
        )
        pm.infos.append(info)
        infos.append(info)
    for ep, info in zip(found, infos, strict=True):
        twins = [other for other in infos if other.name == info.name and other is not info]
        if twins and not _own(info):
            info.fail(f"entry point name {info.name!r} is also used by {', '.join(t.origin for t in twins)}")
            log.error("plugin %s not loaded: %s", info.origin, info.error)
            continue
        try:
            plugin = ep.load()
            pm.register(plugin, name=ep.name)
        except (Exception, SystemExit) as exc:  # a broken plugin must not stop the others (sys.exit() on import)
            info.fail(" ".join(f"{type(exc).__name__}: {exc}".split()))
            log.error("plugin %r from %s %s failed to load: %s", ep.name, info.distribution, info.version, info.error)


def _own(info: PluginInfo) -> bool:
    return info.distribution == OWN_DISTRIBUTION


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
        providers: dict[tuple[str, str], dict[type[Any], str]] = {}  # (kind, type) -> class -> its plugin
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
                        info.fail(f"{hook}: {type(exc).__name__}: {exc}")
                    log.error("plugin %r: %s failed: %s", name, hook, exc)
                    continue
                for cls in classes or []:
                    providers.setdefault((kind, cls.type_name), {})[cls] = name
                    table[cls.type_name] = cls
                    if info:
                        info.provides.append(f"{kind}:{cls.type_name}")
            if info and getattr(plugin, "fleetmesh_cli_commands", None):
                info.provides.append("cli")
        for (kind, typ), classes in providers.items():
            if len(classes) > 1:
                self._settle(kind, typ, classes, by_plugin)

    def _settle(self, kind: str, typ: str, classes: dict[type[Any], str], infos: dict[str, PluginInfo]) -> None:
        """A type several plugins provide: the gateway's own class when one is, else none; each other says why."""
        tables: dict[str, dict[str, Any]] = {
            "connector": self.connectors,
            "service": self.services,
            "egress": self.egresses,
        }
        table = tables[kind]
        own = [cls for cls, plugin in classes.items() if plugin in infos and _own(infos[plugin])]
        if own:
            table[typ] = own[0]
        else:
            del table[typ]
        named = {plugin: infos[plugin].origin if plugin in infos else plugin for plugin in classes.values()}
        for cls, plugin in classes.items():
            if cls in own:
                continue
            others = " and ".join(sorted(n for p, n in named.items() if p != plugin))
            error = f"{kind} type {typ!r} is also provided by {others}: " + (
                "the gateway's own is used" if own else "neither is used; uninstall one"
            )
            log.error("plugin %s: %s", named[plugin], error)
            if plugin in infos:
                infos[plugin].fail(error)
                with contextlib.suppress(ValueError):
                    infos[plugin].provides.remove(f"{kind}:{typ}")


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
                info.fail(f"fleetmesh_cli_commands: {type(exc).__name__}: {exc}")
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
