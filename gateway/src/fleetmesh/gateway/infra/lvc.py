"""Last-value cache: a platform that joins late gets every robot's latest state with one get.

The gateway records the last payload it published per key and answers gets on
:data:`fleetmesh.gateway.keys.CACHED` (``fleetmesh/robot/*/*/state`` and the
like) with every cached key the selector intersects.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import zenoh

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import Bus

if TYPE_CHECKING:
    from fleetmesh.gateway.infra.bus import Declared

__all__ = ["LastValueCache"]


class LastValueCache:
    """Latest payload per key, answered over the bus."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self._values: dict[str, tuple[bytes, zenoh.Encoding]] = {}
        self._queryables: list[Declared] = []

    def start(self) -> None:
        """Declare the queryables."""
        for keyexpr in keys.CACHED:
            self._queryables.append(self.bus.queryable(keyexpr, self._answer))

    def update(self, key: str, payload: bytes, encoding: zenoh.Encoding) -> None:
        """Remember ``payload`` as the latest at ``key``."""
        self._values[key] = (payload, encoding)

    def forget(self, prefix: str) -> None:
        """Drop every key under ``prefix`` (a robot removed for good)."""
        for key in [k for k in self._values if k.startswith(prefix + "/")]:
            del self._values[key]

    def get(self, key: str) -> bytes | None:
        """The cached payload at ``key``."""
        value = self._values.get(key)
        return value[0] if value else None

    def __len__(self) -> int:
        return len(self._values)

    def _answer(self, query: zenoh.Query) -> None:
        selector = query.key_expr
        for key, (payload, encoding) in list(self._values.items()):
            if selector.intersects(zenoh.KeyExpr(key)):
                query.reply(key, payload, encoding=encoding)
