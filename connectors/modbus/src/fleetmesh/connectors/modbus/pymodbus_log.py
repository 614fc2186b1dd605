"""pymodbus's own log lines, through our rate limit.

pymodbus warns once per failed connect attempt (``Failed to connect ...``) and
only folds a line repeated back to back, so a few endpoints down make a line
per attempt. Its warnings and errors are re-logged under
``fleetmesh.connectors.modbus.pymodbus`` through a :class:`RateLimitedLog`,
keyed by the line with its numbers left out (one key for every endpoint).
"""

from __future__ import annotations

import logging
import re

from fleetmesh.gateway.sdk import RateLimitedLog

__all__ = ["route_pymodbus_log"]

_NUMBERS = re.compile(r"\d+")
_LOG = logging.getLogger("fleetmesh.connectors.modbus.pymodbus")


class _RateLimited(logging.Filter):
    def __init__(self) -> None:
        super().__init__()
        self.ratelog = RateLimitedLog(_LOG)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        text = record.getMessage()
        if text != "Repeating....":  # pymodbus's own fold: ours counts what it suppressed
            self.ratelog.log(record.levelno, _NUMBERS.sub("#", text)[:120], "pymodbus: %s", text)
        return False


_FILTER = _RateLimited()


def route_pymodbus_log(interval: float) -> None:
    """Send pymodbus's warnings and errors through one rate-limited log: each kind of line at most once
    per ``interval`` seconds (counted afresh from this call: a connector's start)."""
    _FILTER.ratelog = RateLimitedLog(_LOG, interval)
    logger = logging.getLogger("pymodbus.logging")
    if _FILTER not in logger.filters:
        logger.addFilter(_FILTER)
