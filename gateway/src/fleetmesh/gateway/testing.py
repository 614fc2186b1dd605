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
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from types import ModuleType
from typing import Any, TypeVar

from fleetmesh.gateway.bus import Bus
from fleetmesh.gateway.config import BusConfig, load_config
from fleetmesh.gateway.connector import Connector
from fleetmesh.gateway.hookspecs import hookimpl
from fleetmesh.gateway.plugins import Registry, get_plugin_manager
from fleetmesh.gateway.runtime import Gateway

__all__ = ["GatewayThread", "consumer_bus", "free_port", "import_script", "registry_with", "running_gateway",
           "wait_until"]

T = TypeVar("T")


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


class GatewayThread:
    """A gateway (:func:`running_gateway`) on an event loop of its own thread, for synchronous tests
    such as hypothesis properties: :meth:`call` runs a coroutine there, :meth:`run` a plain function."""

    def __init__(self, yaml_text: str, plugins: Registry | None = None):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="gateway-loop", daemon=True)
        self._thread.start()
        self._running = running_gateway(yaml_text, plugins=plugins)
        self.gateway: Gateway = self.call(self._running.__aenter__())
        self.endpoint: str = self.gateway.endpoint  # type: ignore[attr-defined]

    def call(self, coro: Awaitable[T], timeout: float = 30.0) -> T:
        """Run ``coro`` on the gateway's loop and return its result."""
        async def wrapped() -> T:
            return await coro

        return asyncio.run_coroutine_threadsafe(wrapped(), self.loop).result(timeout)

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Call ``fn(*args)`` on the gateway's loop (where connectors and robot handles live)."""
        async def call() -> T:
            return fn(*args)

        return self.call(call())

    def close(self) -> None:
        """Stop the gateway and its loop."""
        try:
            self.call(self._running.__aexit__(None, None, None), timeout=120)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(30)
            if not self._thread.is_alive():
                self.loop.close()


def consumer_bus(target: Gateway | str, mode: str = "client") -> Bus:
    """A Bus that connects to a gateway (or an endpoint) from this process."""
    endpoint = target if isinstance(target, str) else target.endpoint  # type: ignore[attr-defined]
    return Bus(BusConfig(mode=mode, listen=[], connect=[endpoint]))  # type: ignore[arg-type]
