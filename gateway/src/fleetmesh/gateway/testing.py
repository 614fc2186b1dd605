"""Helpers for testing connectors and services against a real gateway on loopback.

For fleetmesh's own suite and for third-party plugin authors::

    async with running_gateway(CONFIG_YAML) as gw:
        async with consumer_bus(gw) as bus:
            states = await FleetClient(bus).states()

Everything binds 127.0.0.1 and turns multicast scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import socket
import sys
import textwrap
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

from fleetmesh.gateway.bus import Bus
from fleetmesh.gateway.config import BusConfig, load_config
from fleetmesh.gateway.connector import Connector
from fleetmesh.gateway.hookspecs import hookimpl
from fleetmesh.gateway.plugins import Registry, get_plugin_manager
from fleetmesh.gateway.runtime import Gateway

__all__ = ["LoopThread", "Published", "consumer_bus", "free_port", "gateway_thread", "import_script", "registry_with",
           "running_gateway", "wait_until"]


def import_script(path: Path, name: str) -> ModuleType:
    """Import a script that is not in a package (a simulated robot in examples/) as module ``name``, once."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def registry_with(*connectors: type[Connector], name: str = "test-connectors") -> Registry:
    """The installed plugins plus ``connectors`` (test-only connector classes), for ``running_gateway(plugins=)``."""

    class _Plugin:
        @staticmethod
        @hookimpl
        def fleetmesh_connectors() -> list[type[Connector]]:
            return list(connectors)

    pm = get_plugin_manager()
    pm.register(_Plugin(), name=name)
    return Registry(pm)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def wait_until(predicate: Callable[[], Any | Awaitable[Any]], timeout: float = 10.0,
                     interval: float = 0.05, message: str = "condition") -> Any:
    """Poll ``predicate`` until it returns something truthy; raise AssertionError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {message}")
        await asyncio.sleep(interval)


@contextlib.asynccontextmanager
async def running_gateway(yaml_text: str, path: str | Path = "<test>.yaml", port: int | None = None,
                          plugins: Registry | None = None) -> AsyncIterator[Gateway]:
    """Run a gateway in this process from a YAML text, listening on 127.0.0.1 (``gw.endpoint``)."""
    config = load_config(path, registry=plugins, text=textwrap.dedent(yaml_text))
    port = port or free_port()
    if config.bus.listen == ["tcp/127.0.0.1:0"]:
        config.bus.listen = [f"tcp/127.0.0.1:{port}"]
    gateway = Gateway(config, plugins)
    gateway.endpoint = config.bus.listen[0]  # type: ignore[attr-defined]
    await gateway.start()
    try:
        yield gateway
    finally:
        await gateway.stop()


def consumer_bus(target: Gateway | str, mode: str = "client") -> Bus:
    """A Bus that connects to a gateway (or an endpoint) from this process."""
    endpoint = target if isinstance(target, str) else target.endpoint  # type: ignore[attr-defined]
    return Bus(BusConfig(mode=mode, listen=[], connect=[endpoint]))  # type: ignore[arg-type]


class LoopThread:
    """An event loop in a thread of its own, for tests driven synchronously (hypothesis examples)::

        with LoopThread() as loop:
            value = loop.run(some_coroutine())   # runs on that loop, returns its result
    """

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="test loop", daemon=True)

    def __enter__(self) -> LoopThread:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()

    def run(self, coro: Awaitable[Any], timeout: float = 30.0) -> Any:
        """Run ``coro`` on the thread's loop and wait for its result (exceptions are raised here)."""
        async def wrapped() -> Any:
            return await coro
        return asyncio.run_coroutine_threadsafe(wrapped(), self.loop).result(timeout)


@contextlib.contextmanager
def gateway_thread(yaml_text: str, plugins: Registry | None = None) -> Iterator[tuple[Gateway, LoopThread]]:
    """:func:`running_gateway` on a :class:`LoopThread`: the gateway and the loop to reach it with."""
    with LoopThread() as thread:
        gate: contextlib.AbstractAsyncContextManager[Gateway] = running_gateway(yaml_text, plugins=plugins)
        gateway = thread.run(gate.__aenter__())
        try:
            yield gateway, thread
        finally:
            thread.run(gate.__aexit__(None, None, None))


class Published:
    """What a connector publishes, exactly as it goes on the bus, hooked on its context's ``on_publish``
    (called as it publishes: a test knows what one input produced, no waiting on the bus)."""

    def __init__(self, gateway: Gateway, connector: str):
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []
        gateway.contexts[connector].on_publish.append(self._hook)

    def _hook(self, key: str, model: Any, data: bytes) -> None:
        with self._lock:
            self._items.append((key, data))

    def drain(self) -> list[tuple[str, bytes]]:
        """``(key, payload)`` published since the last drain."""
        with self._lock:
            out, self._items = self._items, []
        return out

    def assert_valid(self) -> int:
        """Every state, presence and telemetry payload published since the last drain validates against its
        schema (raises pydantic's ValidationError otherwise); returns how many there were."""
        from fleetmesh.gateway import keys
        from fleetmesh.schemas import Presence, RobotState, Telemetry

        models: dict[str, Any] = {"state": RobotState, "presence": Presence, "telemetry": Telemetry}
        items = self.drain()
        for key, data in items:
            parsed = keys.parse_robot_key(key)
            model = models.get(parsed.kind) if parsed else None
            if model is not None:
                model.model_validate_json(data)
        return len(items)
