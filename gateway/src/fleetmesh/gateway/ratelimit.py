"""Rate-limited logging, so a flood of bad payloads costs a line per interval, not a line per message."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Logs each distinct key at most once per ``interval`` seconds, then says how many were suppressed."""

    def __init__(self, logger: logging.Logger, interval: float = 10.0, max_keys: int = 1024):
        self.logger = logger
        self.interval = interval
        self.max_keys = max_keys
        self._last: dict[str, tuple[float, int]] = {}

    def log(self, level: int, key: str, msg: str, *args: object, extra: Mapping[str, object] | None = None) -> bool:
        """Log ``msg`` unless ``key`` was logged within the interval; returns whether it was logged.

        ``extra`` goes into the record (``connector``, ``robot``, ``category``: the JSON log's fields);
        the count of suppressed repeats is in its ``suppressed``.
        """
        now = time.monotonic()
        last, suppressed = self._last.get(key, (float("-inf"), 0))
        if now - last < self.interval:
            self._last[key] = (last, suppressed + 1)
            return False
        if len(self._last) >= self.max_keys and key not in self._last:
            self._last.clear()
        self._last[key] = (now, 0)
        if suppressed:
            msg += " (%d similar suppressed)"
            args = (*args, suppressed)
        self.logger.log(level, msg, *args, extra={**(extra or {}), "suppressed": suppressed})
        return True

    def warning(self, key: str, msg: str, *args: object, extra: Mapping[str, object] | None = None) -> bool:
        """:meth:`log` at WARNING."""
        return self.log(logging.WARNING, key, msg, *args, extra=extra)

    def error(self, key: str, msg: str, *args: object, extra: Mapping[str, object] | None = None) -> bool:
        """:meth:`log` at ERROR."""
        return self.log(logging.ERROR, key, msg, *args, extra=extra)
