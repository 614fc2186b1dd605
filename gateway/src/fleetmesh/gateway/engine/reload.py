"""Config reload without a restart: on SIGHUP or a changed file, apply only the sections that changed.

The new file is validated fully first (the same :func:`~fleetmesh.gateway.config.load_config`
as at start), and the connectors and services it is to start are built; when it
does not validate, or a plugin cannot build its block (a file it reads is gone),
the gateway keeps running the old config and logs why. Otherwise, block by
block (connectors and services by name, platforms by id):

* unchanged blocks keep running untouched: their robots stay online, their
  streams and their egresses' connections go on without a gap;
* platforms: the permissions and tokens of all of them are replaced at once
  (every command from then on is judged by the new rules); a changed
  platform's egress is closed (what it held is written to its disk buffer)
  and started again from the new block on the same buffer file, a removed
  platform's egress is closed, a new one's started, and one that did not start
  before (a busy port) is tried again;
* a changed connector is stopped (its robots published offline with the
  reason ``reconfigured``) and started again, a removed one stopped, a new
  one started; the same for services.

``gateway``, ``bus`` and ``metrics`` are not applied by a reload: a change
there is logged as needing a restart. Counters carry on (Prometheus sees no
reset). :func:`install_reload` reloads on SIGHUP and, opt-in, when the files
change (:class:`FileWatch`).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
import os
import signal
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from stat import S_ISREG
from typing import TYPE_CHECKING, Any

from fleetmesh.gateway.config import ConfigError, LoadedConfig, load_config
from fleetmesh.gateway.engine.egresses import open_egress
from fleetmesh.gateway.engine.runtime import close_within, one_line, warn_unset_secrets
from fleetmesh.gateway.errors import plugin_code
from fleetmesh.gateway.yamlsource import MAX_FILE_BYTES

if TYPE_CHECKING:
    from fleetmesh.gateway.engine.runtime import Gateway

__all__ = ["FileWatch", "ReloadResult", "Reloader", "install_reload", "reload", "watched_files"]

log = logging.getLogger(__name__)

_NOT_RELOADED = ("gateway", "bus", "metrics")

LOGGED_ISSUES = 10
"""Most problems of a refused file a reload logs (``fleetmesh validate`` lists them all)."""


@dataclass
class ReloadResult:
    """What a reload did; block names are ``<name>`` for connectors, ``service <name>`` and ``platform <id>``."""

    ok: bool
    error: str = ""
    started: list[str] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    needs_restart: list[str] = field(default_factory=list)


def _dump(model: Any) -> Any:
    # gateway.reload is read once at start: a change there alone needs no reload
    return model.model_dump(mode="json", exclude={"reload"}) if model is not None else None


@dataclass
class _Diff:
    """Blocks of one section compared by name: what to stop (changed or removed) and to start (changed or new)."""

    before: dict[str, Any]
    after: dict[str, Any]

    def changed(self, name: str) -> bool:
        return name in self.before and name in self.after and _dump(self.before[name]) != _dump(self.after[name])

    def to_stop(self) -> list[str]:
        return [n for n in self.before if n not in self.after or self.changed(n)]

    def to_start(self) -> list[str]:
        return [n for n in self.after if n not in self.before or self.changed(n)]

    def record(self, result: ReloadResult, label: Callable[[str], str]) -> None:
        for n in self.before:
            (
                result.stopped if n not in self.after else result.restarted if self.changed(n) else result.unchanged
            ).append(label(n))
        result.started.extend(label(n) for n in self.after if n not in self.before)


def _by_name(blocks: Iterable[Any], key: str = "name") -> dict[str, Any]:
    return {getattr(b, key) or b.type: b for b in blocks}


async def reload(gateway: Gateway, path: str | Path | None = None) -> ReloadResult:
    """Re-read ``path`` (default: the file the gateway was started from) and apply what changed; one reload
    at a time, and none once the gateway is stopping."""
    path = Path(path or gateway.config.path)
    async with gateway.reloading:
        if gateway.stopping:
            log.info("reload of %s skipped: the gateway is stopping", path)
            return ReloadResult(False, "the gateway is stopping")
        return await _reload(gateway, path)


async def _reload(gateway: Gateway, path: Path) -> ReloadResult:
    try:
        # in a thread: parsing a big file (up to 8 MiB) takes seconds the robots' loop must not stand still;
        # regular_only: a config swapped for a FIFO would hold it until a writer came
        new = await asyncio.to_thread(load_config, path, registry=gateway.registry, regular_only=True)
    except ConfigError as exc:
        why = exc.first(path, LOGGED_ISSUES)
        log.error("reload of %s refused, the running config stays: %s", path, why)
        return ReloadResult(False, why)
    old = gateway.config
    connectors = _Diff(_by_name(old.connectors), _by_name(new.connectors))
    services = _Diff(_by_name(old.services), _by_name(new.services))
    try:
        built = _build(gateway, connectors, services)
    except _BuildError as exc:
        log.error("reload of %s refused, the running config stays: %s", path, exc)
        return ReloadResult(False, str(exc))
    result = ReloadResult(True)
    result.needs_restart = [s for s in _NOT_RELOADED if _dump(getattr(old, s)) != _dump(getattr(new, s))]
    await _platforms(gateway, old, new, result)
    await _connectors(gateway, old, new, connectors, built, result)
    await _services(gateway, old, new, services, built, result)
    old.source = new.source  # the files a watch looks at
    if result.needs_restart:
        log.warning("reload of %s: %s changed; restart the gateway to apply", path, ", ".join(result.needs_restart))
    log.info(
        "reloaded %s: started %s, restarted %s, stopped %s, unchanged %s",
        path,
        *(", ".join(x) or "none" for x in (result.started, result.restarted, result.stopped, result.unchanged)),
    )
    return result


async def _platforms(gateway: Gateway, old: LoadedConfig, new: LoadedConfig, result: ReloadResult) -> None:
    diff = _Diff(_by_name(old.platforms, "id"), _by_name(new.platforms, "id"))
    gateway.authorizer.replace(new.platforms)  # first: commands are judged by the new rules from here on
    warn_unset_secrets(new.platforms)
    for pid in diff.to_stop():
        for egress in [e for e in gateway.extensions if e.platform.id == pid]:
            gateway.extensions.remove(egress)
            await close_within(f"the egress of platform {pid}", egress.close)
    old.platforms = new.platforms
    running = {e.platform.id for e in gateway.extensions}
    # an unchanged platform whose egress did not start before (a busy port then) is tried again
    retried = [
        p
        for p, cfg in diff.after.items()
        if p in diff.before and not diff.changed(p) and cfg.egress and p not in running
    ]
    for pid in [*diff.to_start(), *retried]:
        try:
            started = await open_egress(gateway, diff.after[pid])
        except Exception as exc:  # the platform goes without its egress; the rest of the reload goes on
            log.error("reload: the egress of platform %s did not start: %s", pid, exc)
            result.failed.append(f"platform {pid}")
            continue
        if started is not None:
            gateway.extensions.append(started)
    diff.record(result, lambda n: f"platform {n}")
    for pid in retried:
        result.unchanged.remove(f"platform {pid}")
        if f"platform {pid}" not in result.failed:
            result.started.append(f"platform {pid}")


class _BuildError(Exception):
    """A block that validated but whose plugin could not build it (a file it reads is gone): one line."""


def _build(gateway: Gateway, connectors: _Diff, services: _Diff) -> dict[str, Any]:
    """The connectors and services the reload is to start, built before anything is stopped (``service <name>``
    for a service), so that a block its plugin refuses refuses the whole reload instead of half of it."""
    built: dict[str, Any] = {}
    for kind, diff, table in (
        ("connector", connectors, gateway.registry.connectors),
        ("service", services, gateway.registry.services),
    ):
        for name in diff.to_start():
            cfg = diff.after[name]
            try:
                with plugin_code():
                    built[name if kind == "connector" else f"service {name}"] = table[cfg.type](cfg)
            except Exception as exc:
                raise _BuildError(f"{kind} {name}: {one_line(exc)}") from exc
    return built


async def _connectors(
    gateway: Gateway, old: LoadedConfig, new: LoadedConfig, diff: _Diff, built: dict[str, Any], result: ReloadResult
) -> None:
    for name in diff.to_stop():
        await gateway.stop_connector(name, "removed from the config" if name not in diff.after else "reconfigured")
    old.connectors = new.connectors
    for name in diff.to_start():
        gateway.start_connector(diff.after[name], built[name])
    diff.record(result, str)


async def _services(
    gateway: Gateway, old: LoadedConfig, new: LoadedConfig, diff: _Diff, built: dict[str, Any], result: ReloadResult
) -> None:
    for name in diff.to_stop():
        await gateway.stop_service(name)
    old.services = new.services
    for name in diff.to_start():
        gateway.start_service(diff.after[name], built[f"service {name}"])
    diff.record(result, lambda n: f"service {n}")


class Reloader:
    """One reload at a time: a request during one reloads once more after it."""

    def __init__(self, gateway: Gateway):
        self.gateway = gateway
        self._task: asyncio.Task[None] | None = None
        self._again = False

    async def reload(self) -> ReloadResult | None:
        """Reload now (after a running one); None when it raised (logged)."""
        try:
            return await reload(self.gateway)
        except Exception:
            log.exception("reload failed")
            return None

    def request(self) -> None:
        """Reload soon, from a signal handler: requests during a reload fold into one more."""
        if self._task is not None:
            self._again = True
            return
        self._task = asyncio.get_running_loop().create_task(self._run(), name="config reload")

    async def _run(self) -> None:
        try:
            while True:
                self._again = False
                await self.reload()
                if not self._again:
                    break
        finally:
            self._task = None


def watched_files(config: LoadedConfig) -> list[Path]:
    """The config file and every file it includes (``!include`` and file-naming keys)."""
    names = {str(config.path)}
    if config.source is not None:
        names.update(mark[0] for mark in config.source.marks.values())
    return sorted({Path(n).resolve() for n in names if not n.startswith("<")})


class FileWatch:
    """Polls files for a change: (mtime, size) first, then a hash of the content, so a touch is no change."""

    def __init__(self, files: Iterable[Path]):
        self._stat: dict[Path, tuple[int, int] | None] = {}
        self._hash: dict[Path, str | None] = {}
        self.reset(files)

    def reset(self, files: Iterable[Path]) -> None:
        """Look at these files from now on, their present content as the baseline."""
        self._stat, self._hash = {}, {}
        for path in files:
            self._stat[path], self._hash[path] = self._look(path)

    @staticmethod
    def _look(path: Path) -> tuple[tuple[int, int] | None, str | None]:
        try:
            # O_NONBLOCK: a file swapped for a FIFO must not block the loop in open() waiting for a writer
            with os.fdopen(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
                st = os.fstat(f.fileno())
                if not S_ISREG(st.st_mode):  # a FIFO or a device: reading would block the loop
                    return None, None
                head = f.read(MAX_FILE_BYTES + 1)  # what a reload reads at most (it refuses a larger file)
        except OSError:
            return None, None
        return (st.st_mtime_ns, st.st_size), f"{hashlib.sha256(head).hexdigest()} {st.st_size}"

    def changed(self) -> bool:
        """Whether some file's content differs from the baseline (which then moves on)."""
        changed = False
        for path, stat in list(self._stat.items()):
            try:
                st = path.stat()
                now: tuple[int, int] | None = (st.st_mtime_ns, st.st_size)
            except OSError:
                now = None
            if now == stat:
                continue
            self._stat[path], digest = self._look(path)
            if digest != self._hash[path]:
                self._hash[path] = digest
                changed = True
        return changed


async def watch(gateway: Gateway, reloader: Reloader, files: FileWatch, interval: float) -> None:
    """Reload when the config's files change and then stayed the same for one more ``interval`` (an editor
    that writes in pieces); a refused edit is logged once by the reload and ignored until the next change."""
    while True:
        await asyncio.sleep(interval)
        if not files.changed():
            continue
        await asyncio.sleep(interval)
        while files.changed():  # debounce: until the files stayed the same for one interval
            await asyncio.sleep(interval)
        log.info("config files changed; reloading")
        result = await reloader.reload()
        if result is not None and result.ok:
            files.reset(watched_files(gateway.config))


def install_reload(gateway: Gateway, watch_files: bool | None = None) -> Reloader:
    """Reload on SIGHUP and, when ``watch_files`` (default: the config's ``gateway.reload.watch``), when the
    files change; the watch is a task of the gateway, stopped with it."""
    reloader = Reloader(gateway)
    with contextlib.suppress(NotImplementedError, RuntimeError, AttributeError):
        asyncio.get_running_loop().add_signal_handler(signal.SIGHUP, reloader.request)
    settings = gateway.config.gateway.reload
    if watch_files or (watch_files is None and settings.watch):
        files = watched_files(gateway.config)
        log.info("watching %s for changes", ", ".join(map(str, files)))
        baseline = FileWatch(files)  # now: a change made before the task first runs is still one
        gateway._spawn("config watch", lambda: watch(gateway, reloader, baseline, settings.interval))
    return reloader
