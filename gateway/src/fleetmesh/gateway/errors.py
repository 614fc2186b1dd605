"""The one base of every connector's errors, and a plugin's exits turned into failures.

Each connector package keeps its own hierarchy (``RestError``, ``MQTTError``,
``TcpError``, ``ModbusConnectorError``, ``Ros2Error``), rooted here, so that
the runtime and a plugin author can catch and count any of them the same way::

    except ConnectorError as exc:
        robot.failure(str(exc), exc.category)
"""

from __future__ import annotations

import contextlib
from collections.abc import Awaitable, Iterator
from typing import TypeVar

__all__ = ["EXITS", "ConnectorError", "PluginExit", "contained", "failure", "plugin_code"]

T = TypeVar("T")


class ConnectorError(Exception):
    """A connector's failure; ``category`` is the short key it is counted and logged under
    (``timeout``, ``connection``, ``bad_json``, ...), refined by each subclass."""

    category: str = "connector"


EXITS = (KeyboardInterrupt, SystemExit, GeneratorExit)
"""What a plugin may raise that is no Exception (asyncio re-raises the first two out of the loop: the
gateway's end; the last ends a task unseen)."""


class PluginExit(Exception):
    """A plugin's coroutine raised one of :data:`EXITS`: a failure of that coroutine like any other."""


@contextlib.contextmanager
def plugin_code() -> Iterator[None]:
    """Around a call into a plugin (its constructor, its config's validators): its SystemExit,
    KeyboardInterrupt or GeneratorExit turned into :class:`PluginExit`, so that what handles its failures
    handles that too."""
    try:
        yield
    except EXITS as exc:
        raise PluginExit(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__) from exc


async def contained(awaitable: Awaitable[T]) -> T:
    """Await a plugin's coroutine (a run, a background task, a bus handler) under :func:`plugin_code`."""
    with plugin_code():
        return await awaitable


def failure(exc: BaseException) -> str:
    """``Type: message`` of a failure, as logs, counters and replies say it (a PluginExit: what it contains)."""
    return str(exc) if isinstance(exc, PluginExit) else f"{type(exc).__name__}: {exc}"
