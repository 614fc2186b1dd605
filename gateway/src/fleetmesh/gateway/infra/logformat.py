"""How the gateway's log lines look: plain text for people, or one JSON object a line for collectors.

Either way a record is one line (a text record's traceback follows it, indented): a line break in a
message, whoever chose its text (a command id, a robot's error), is written escaped.

``fleetmesh run --log-format json`` (or ``gateway.log_format: json``) writes
lines like::

    {"time": "2026-12-17T18:30:00.123Z", "level": "warning", "logger": "fleetmesh.connector.agv",
     "connector": "agv", "robot": "mir/mir-1", "category": "bad_json",
     "message": "mir/mir-1: rejected (bad_json): ..."}

``connector``, ``robot``, ``category`` and ``platform`` come, in this order of
precedence, from the record's ``extra`` (what the code logging it passes), from
the fields bound to the running task with :func:`bind` (the runtime binds each connector's
task to it) or :func:`log_fields`,
and from the logger's name (``fleetmesh.connector.<name>``,
``fleetmesh.egress.<platform>``); a field nobody knows is null. Rate limiting
is :class:`~fleetmesh.gateway.ratelimit.RateLimitedLog`'s, the same whatever
the format; a line that stands for suppressed repeats says how many in
``suppressed``.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import sys
import traceback
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any, Literal

import orjson

__all__ = ["FIELDS", "JsonFormatter", "LogFormat", "TextFormatter", "bind", "configure", "log_fields"]

LogFormat = Literal["text", "json"]

FIELDS = ("connector", "robot", "category", "platform")
"""The context fields of every JSON line (null when unknown)."""

TEXT_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"

_bound: contextvars.ContextVar[dict[str, str] | None] = contextvars.ContextVar("fleetmesh_log_fields", default=None)
_LOGGER_FIELDS = {"fleetmesh.connector.": "connector", "fleetmesh.egress.": "platform"}


def bind(**fields: str) -> None:
    """Add ``fields`` to every record logged from the current context (an asyncio task's, for its life)."""
    _bound.set({**(_bound.get() or {}), **fields})


@contextlib.contextmanager
def log_fields(**fields: str) -> Iterator[None]:
    """Bind ``fields`` for the duration of a ``with`` block."""
    token = _bound.set({**(_bound.get() or {}), **fields})
    try:
        yield
    finally:
        _bound.reset(token)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time (UTC, ISO 8601), level, logger, the context fields, message."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one line of JSON (newlines in the message or a traceback are escaped)."""
        line: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        context = _bound.get() or {}
        from_name = _fields_from_name(record.name)
        for name in FIELDS:
            value = getattr(record, name, None)
            if value is None:
                value = context.get(name, from_name.get(name))
            line[name] = value
        line["message"] = record.getMessage()
        suppressed = getattr(record, "suppressed", None)
        if suppressed:
            line["suppressed"] = suppressed
        if record.exc_info:
            line["exception"] = "".join(traceback.format_exception(*record.exc_info)).rstrip()
        if record.stack_info:
            line["stack"] = record.stack_info
        return orjson.dumps(line, default=str).decode()


class TextFormatter(logging.Formatter):
    """The text format, one line a record: a line break inside a message (a command id, a robot's text, an
    error that quotes them) is written as ``\\n``, so no sender can forge a log line of its own. A traceback
    keeps its lines, each indented: none of them can pass for a record either."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        record.message = record.message.replace("\r", "\\r").replace("\n", "\\n")
        return super().formatMessage(record)

    def formatException(self, ei: Any) -> str:
        return "\n".join("  " + line for line in super().formatException(ei).splitlines())


def _fields_from_name(logger: str) -> dict[str, str]:
    for prefix, name in _LOGGER_FIELDS.items():
        if logger.startswith(prefix):
            return {name: logger[len(prefix) :]}
    return {}


def configure(level: str, fmt: LogFormat = "text") -> None:
    """Set up the root logger: ``level`` and the ``text`` or ``json`` format, on stderr."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter(TEXT_FORMAT, "%H:%M:%S"))
    logging.basicConfig(level=level.upper(), handlers=[handler])
