"""Publish on change: drop a message that says what the last one said, unless the heartbeat is due.

A polled robot standing still yields the same state every poll; with
``publish: {on_change: true}`` the gateway publishes it once, then again
only when something in it changes or ``heartbeat`` seconds have passed (so
consumers keep seeing it alive). Two messages are the same when their JSON
is equal once the timestamp is left out.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import orjson

__all__ = ["ChangeFilter"]


class ChangeFilter:
    """Remembers, per key, the content last let through and when."""

    def __init__(self, heartbeat: float, clock: Callable[[], float] = time.monotonic):
        self.heartbeat = heartbeat
        self._clock = clock
        self._last: dict[str, tuple[Any, float]] = {}

    def admit(self, key: str, data: bytes) -> bool:
        """True when ``data`` (a schema message's JSON) should be published at ``key``."""
        content = orjson.loads(data)
        if isinstance(content, dict):
            content.pop("timestamp", None)
        now = self._clock()
        last = self._last.get(key)
        if last is not None and last[0] == content and now - last[1] < self.heartbeat:
            return False
        self._last[key] = (content, now)
        return True

    def clear(self) -> None:
        """Let the next message at every key through whatever it says (the robot went offline)."""
        self._last.clear()
