"""MQTT topic names and filters: validation, and the filter a topic template subscribes to."""

from __future__ import annotations

import re

__all__ = ["MAX_TOPIC", "check_filter", "check_topic", "literal_wildcards", "template_filter"]

_PLACEHOLDER = re.compile(r"\$\{[^}]*\}")


def check_filter(value: str) -> str:
    """Return ``value`` if it is a valid MQTT topic filter (``+`` a whole level, ``#`` only last)."""
    if not value:
        raise ValueError("empty topic filter")
    if "\x00" in value:
        raise ValueError("a topic filter cannot contain NUL")
    levels = value.split("/")
    for i, level in enumerate(levels):
        if "#" in level and (level != "#" or i != len(levels) - 1):
            raise ValueError(f"bad topic filter {value!r}: '#' must be a whole level and the last one")
        if "+" in level and level != "+":
            raise ValueError(f"bad topic filter {value!r}: '+' must be a whole level")
    return value


MAX_TOPIC = 65535
"""Bytes of a topic in UTF-8, at most (MQTT's two-byte length)."""


def _shown(value: str, limit: int = 60) -> str:
    return repr(value) if len(value) <= limit else repr(value[: limit - 3]) + "..."


def check_topic(value: str) -> str:
    """Return ``value`` if it is a valid topic name to publish to (no wildcards, at most 65535 bytes of UTF-8)."""
    if not value:
        raise ValueError("empty topic")
    if "+" in value or "#" in value or "\x00" in value:
        raise ValueError(f"bad topic {_shown(value)}: a topic to publish to has no wildcards")
    try:
        size = len(value.encode())
    except UnicodeEncodeError:
        raise ValueError(f"bad topic {_shown(value)}: not UTF-8 text") from None
    if size > MAX_TOPIC:
        raise ValueError(f"bad topic {_shown(value)}: {size} bytes, MQTT takes at most {MAX_TOPIC}")
    return value


def template_filter(template: str) -> str:
    """The filter that matches every topic a template can render to: a level with ``${...}`` becomes ``+``.

    ``robots/${robot_id}/reply`` -> ``robots/+/reply``.
    """
    levels = [("+" if _PLACEHOLDER.search(level) else level) for level in template.split("/")]
    return check_filter("/".join(levels))


def literal_wildcards(template: str) -> bool:
    """Whether a template has ``+`` or ``#`` of its own, outside ``${...}``: what it renders is a filter."""
    return any(c in _PLACEHOLDER.sub("", template) for c in "+#")
