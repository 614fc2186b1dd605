"""What both VDA 5050 directions share: headers, errors, action parameters, instant-action lists.

The ingest (:mod:`.vda5050`, fleetmesh as master control) and the egress
(:mod:`.vda5050_agv`, any robot presented as an AGV) build their messages
from these pieces, so a header or an error looks the same whichever side
wrote it.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from collections.abc import Hashable, Mapping
from datetime import UTC, datetime
from typing import Any

__all__ = [
    "VERSIONS",
    "HeaderIds",
    "HeaderOrder",
    "action_params",
    "angle",
    "error",
    "header_mismatch",
    "instant_actions",
    "now",
    "one_level",
    "param_list",
    "timestamp",
]

VERSIONS = ("2.0.0", "2.1.0")
"""The protocol versions fleetmesh writes (the ``version`` of every header)."""


def one_level(value: str | None) -> str | None:
    """``value`` when it can stand as one topic level (no ``/``, ``+``, ``#``, not empty); else ValueError."""
    if value is not None and (not value or any(c in value for c in "/+#\x00")):
        raise ValueError(f"{value[:100]!r} must be one topic level (no '/', '+', '#' or NUL, not empty)")
    return value


def now() -> str:
    """The current UTC time as VDA 5050 writes it (ISO 8601, milliseconds, ``Z``)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def angle(theta: float) -> float:
    """An angle in VDA 5050's range, [-pi, pi] (the schemas leave it open, the spec and vda-5050-lib do not)."""
    wrapped = math.remainder(theta, math.tau)
    return wrapped if math.isfinite(wrapped) else theta


class HeaderIds:
    """``headerId`` counters, one per key (an AGV and a topic): 0, 1, 2, ..."""

    def __init__(self) -> None:
        self._ids: defaultdict[Hashable, itertools.count[int]] = defaultdict(itertools.count)

    def header(self, key: Hashable, version: str, manufacturer: str, serial: str) -> dict[str, Any]:
        """The header of the next message under ``key``."""
        return {
            "headerId": next(self._ids[key]),
            "timestamp": now(),
            "version": version,
            "manufacturer": manufacturer,
            "serialNumber": serial,
        }


def header_mismatch(doc: Any, manufacturer: str, serial: str) -> str | None:
    """Why a message's header names another AGV than its topic (``manufacturer``, ``serial``), or None.

    A field that is absent, null or empty is tolerated (it names no other AGV); any other value must
    equal the topic's."""
    if not isinstance(doc, dict):
        return None
    for key, want in (("serialNumber", serial), ("manufacturer", manufacturer)):
        value = doc.get(key)
        if value is not None and value != "" and value != want:
            return f"the header's {key} {repr(value)[:60]} is not the topic's {want[:60]!r}"
    return None


def timestamp(value: Any) -> datetime | None:
    """A header's ``timestamp`` (ISO 8601; without a zone: UTC), or None when it is not one."""
    if not isinstance(value, str) or len(value) > 64:
        return None
    try:
        stamp = datetime.fromisoformat(value)
    except ValueError:
        return None
    return stamp if stamp.tzinfo is not None else stamp.replace(tzinfo=UTC)


class HeaderOrder:
    """The last admitted ``(headerId, timestamp)`` per key (an AGV and a topic): drops stale messages.

    A message is admitted when its headerId is above the last admitted one, or when its timestamp is
    later than the last admitted one's (an AGV that restarted counts from 0 again, with its clock
    still going forward). Anything else (the same or a lower headerId, not newer) is a stale,
    delayed or replayed message. A message without an integer headerId cannot be ordered: it is
    admitted, and not remembered. :meth:`forget` clears an AGV (its connection said ONLINE),
    so one whose clock went back over a restart is not held behind its old messages either.
    """

    def __init__(self) -> None:
        self._last: defaultdict[str, dict[str, tuple[int, datetime | None]]] = defaultdict(dict)

    def stale(self, serial: str, topic: str, doc: Any) -> str | None:
        """Why this message is stale (and it is not remembered), or None (it is admitted and remembered)."""
        header_id = doc.get("headerId") if isinstance(doc, dict) else None
        if not isinstance(header_id, int) or isinstance(header_id, bool):
            return None
        stamp = timestamp(doc.get("timestamp"))
        seen = self._last[serial]
        last = seen.get(topic)
        if (
            last is not None
            and header_id <= last[0]
            and not (stamp is not None and last[1] is not None and stamp > last[1])
        ):
            return (
                f"headerId {header_id} is not above {last[0]} and its timestamp is not later: "
                "a stale, delayed or replayed message"
            )
        seen[topic] = (header_id, stamp)
        return None

    def forget(self, serial: str) -> None:
        """Admit whatever comes next from this AGV (it is back online, perhaps restarted)."""
        self._last.pop(serial, None)


def error(kind: str, description: str, level: str = "WARNING", **refs: Any) -> dict[str, Any]:
    """A VDA 5050 error with ``errorReferences`` from ``refs`` (values written as text)."""
    return {
        "errorType": kind,
        "errorLevel": level,
        "errorDescription": description,
        "errorReferences": [{"referenceKey": k, "referenceValue": str(v)} for k, v in refs.items()],
    }


def action_params(action: Mapping[str, Any]) -> dict[str, Any]:
    """An action's ``actionParameters`` as a dict (entries without a text key are skipped)."""
    params = action.get("actionParameters")
    if not isinstance(params, list):
        return {}
    return {p["key"]: p.get("value") for p in params if isinstance(p, dict) and isinstance(p.get("key"), str)}


def param_list(params: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A dict as ``actionParameters``."""
    return [{"key": k, "value": v} for k, v in params.items()]


def instant_actions(doc: Mapping[str, Any]) -> list[Any]:
    """The actions of an ``instantActions`` message: under ``actions`` (the schema's key) or under
    ``instantActions`` (what vda-5050-lib 1.x sends)."""
    for key in ("actions", "instantActions"):
        value = doc.get(key)
        if isinstance(value, list):
            return value
    raise ValueError("an instantActions message without an 'actions' list")
