"""One robot's map stream on the bus: documents decoded by a :class:`~fleetmesh.gateway.lang.gridcodec.GridDecoder`,
bad ones rejected (counted), a grid published only when it changed."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fleetmesh.gateway.contracts.connector import RobotHandle
from fleetmesh.gateway.lang.gridcodec import GridDecoder, MapError
from fleetmesh.schemas import OccupancyGrid

__all__ = ["Decoded", "MapPublisher"]


def _digest(grid: OccupancyGrid) -> str:
    o = grid.origin
    head = f"{grid.map_id}|{grid.resolution!r}|{o.x!r},{o.y!r},{o.theta!r}|{grid.width}x{grid.height}|"
    return hashlib.sha1(head.encode() + grid.data.encode()).hexdigest()


@dataclass(frozen=True, slots=True)
class Decoded:
    """What :meth:`MapPublisher.prepare` made of a document: a grid, a rejection, or nothing new."""

    grid: OccupancyGrid | None = None
    error: MapError | None = None
    key: tuple[Any, ...] | None = None


class MapPublisher:
    """One robot's map stream: decodes documents, rejects bad ones (counted, rate-limited log),
    and publishes a grid only when it differs from the one published before."""

    def __init__(self, decoder: GridDecoder, handle: RobotHandle):
        self.decoder = decoder
        self.handle = handle
        self.map_id: str | None = None
        """The id of the map published last."""
        self.published = 0
        self._digest: str | None = None
        self._key: tuple[Any, ...] | None = None

    def prepare(
        self, doc: Any, ctx: Mapping[str, Any] | None = None, map_id: str | None = None, change_key: Any = None
    ) -> Decoded:
        """Decode ``doc`` (no side effects: safe on a worker thread); :meth:`accept` the result.

        ``map_id`` (the id the robot's status names) wins over the document's own; without either
        the map id is the robot id. When the document maps a ``stamp`` or a ``change_key`` is given
        (an id and stamp known before fetching), a repeat of the last published one is not decoded.
        """
        handle = self.handle
        try:
            fields = self.decoder.fields(doc, ctx)
            mid = map_id if map_id is not None else fields.get("map_id")
            mid = str(mid) if mid not in (None, "") else handle.robot_id
            key = (mid, fields.get("stamp"), change_key) if "stamp" in fields or change_key is not None else None
            if key is not None and key == self._key:
                return Decoded(key=key)
            grid = self.decoder.decode(fields, map_id=mid, robot_id=handle.robot_id, fleet=handle.fleet)
        except MapError as exc:
            return Decoded(error=exc)
        except Exception as exc:  # a surprise in decoding is this map's rejection, never the connector's crash
            return Decoded(error=MapError("map_internal", f"{type(exc).__name__}: {exc}"[:300]))
        return Decoded(grid=grid, key=key)

    def accept(self, result: Decoded) -> bool:
        """Count ``result`` and publish its grid if it is new; True when a grid was published."""
        handle = self.handle
        if result.error is not None:
            handle.reject(result.error.category, str(result.error))
            return False
        handle.counters.receive()
        grid = result.grid
        if grid is None:
            handle.counters.unchange()
            return False
        self._key = result.key
        digest = _digest(grid)
        if digest == self._digest:
            handle.counters.unchange()
            return False
        if self.map_id is not None and grid.map_id != self.map_id:
            handle.context.log.info(
                "%s/%s: map %s replaces map %s",
                handle.fleet,
                handle.robot_id,
                grid.map_id,
                self.map_id,
                extra=handle.log_extra,
            )
        self._digest = digest
        self.map_id = grid.map_id
        handle.publish_map(grid)
        handle.counters.normalize()
        self.published += 1
        return True

    def offer(
        self, doc: Any, ctx: Mapping[str, Any] | None = None, map_id: str | None = None, change_key: Any = None
    ) -> bool:
        """:meth:`prepare` and :meth:`accept` in one go (on the event loop)."""
        return self.accept(self.prepare(doc, ctx, map_id, change_key))
