"""The publish tap: one fan-out from what the gateway publishes (or what is on the bus) to its egresses.

Each listener names its source (``local``: what this gateway's connectors
publish; ``bus``: every robot message on the bus), the kinds it takes
(``state``, ``presence``, ``telemetry``, ``map``) and which robots it may read.
The tap parses a message's key once and asks those questions first: a message
no listener takes is never decoded and no model is built for it; one that is
taken is decoded once, whichever listeners take it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.lang.encoded import Encoded
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import OccupancyGrid, Presence, RobotState, Telemetry

if TYPE_CHECKING:
    from fleetmesh.gateway.infra.bus import Declared

__all__ = ["PublishTap", "TapListener"]

log = logging.getLogger(__name__)

MODELS: dict[str, type[BaseModel]] = {
    "state": RobotState,
    "presence": Presence,
    "telemetry": Telemetry,
    "map": OccupancyGrid,
}
"""The model of each robot message kind an egress can take."""


@dataclass(eq=False)
class TapListener:
    """One listener: its source, kinds, read permission and what it is handed (key, model)."""

    source: str
    kinds: frozenset[str]
    may_read: Callable[[str, str], bool]
    hear: Callable[[str, BaseModel], None]
    unreadable: Callable[[], None] | None = None


class PublishTap:
    """The runtime's tap; :meth:`published` is called by every connector context's publish."""

    def __init__(self, bus: Bus, log_interval: float = 10.0):
        self.bus = bus
        self._local: list[TapListener] = []
        self._bus: list[TapListener] = []
        self._subscriber: Declared | None = None
        self._ratelog = RateLimitedLog(log, log_interval)

    def listen(
        self,
        source: str,
        kinds: Iterable[str],
        may_read: Callable[[str, str], bool],
        hear: Callable[[str, BaseModel], None],
        unreadable: Callable[[], None] | None = None,
    ) -> Callable[[], None]:
        """Hand ``hear(key, model)`` the messages of ``source`` of these kinds of robots ``may_read``
        admits (``unreadable()`` for one from the bus that does not decode); returns what stops it."""
        listener = TapListener(source, frozenset(kinds), may_read, hear, unreadable)
        group = self._bus if source == "bus" else self._local
        if group is self._bus and self._subscriber is None:
            self._subscriber = self.bus.subscribe(f"{keys.ROBOT}/**", self._on_bus)
        group.append(listener)
        return lambda: self._remove(listener)

    def _remove(self, listener: TapListener) -> None:
        for group in (self._local, self._bus):
            if listener in group:
                group.remove(listener)
        if not self._bus and self._subscriber is not None:
            self.bus.undeclare(self._subscriber)
            self._subscriber = None

    @property
    def listening(self) -> bool:
        """Whether any listener takes this gateway's own publishes (a publish asks nothing more otherwise)."""
        return bool(self._local)

    @staticmethod
    def _takers(group: list[TapListener], key: str) -> tuple[str, list[TapListener]]:
        parsed = keys.parse_robot_key(key)
        if parsed is None:
            return "", []
        return parsed.kind, [t for t in group if parsed.kind in t.kinds and t.may_read(parsed.fleet, parsed.robot_id)]

    def published(self, key: str, message: BaseModel | Encoded[Any]) -> None:
        """A connector published ``message`` on ``key``."""
        _, takers = self._takers(self._local, key) if self._local else ("", [])
        if takers:
            self._hand(takers, key, message.model() if isinstance(message, Encoded) else message)

    def _on_bus(self, msg: Message) -> None:
        if msg.deleted:
            return
        kind, takers = self._takers(self._bus, msg.key)
        if not takers:
            return
        try:
            model = msg.model(MODELS[kind])
        except (ValueError, KeyError) as exc:
            for t in takers:
                if t.unreadable is not None:
                    t.unreadable()
            self._ratelog.warning("decode", "unreadable %s: %s", msg.key, exc)
            return
        self._hand(takers, msg.key, model)

    def _hand(self, takers: list[TapListener], key: str, model: BaseModel) -> None:
        for t in takers:
            try:
                t.hear(key, model)
            except Exception as exc:  # one listener's bug stays its own
                self._ratelog.error("hear", "a listener failed on %s: %r", key, exc)

    def close(self) -> None:
        """Stop every listener (the gateway stops)."""
        self._local.clear()
        self._bus.clear()
        if self._subscriber is not None:
            self.bus.undeclare(self._subscriber)
            self._subscriber = None
