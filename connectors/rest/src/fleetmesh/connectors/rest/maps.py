"""Robots' own maps, fetched over HTTP and published as each robot's ``map`` (the ``map:`` section).

::

    map:
      path: /api/v2.0.0/maps/${map_id}     # the map resource (a template over the robot's variables and map_id)
      id: map_id                           # where the status names the robot's current map
      stamp: {path: map_changed, optional: true}   # and, if it does, when that map last changed
      endpoint: /api/v2.0.0/status         # the endpoint whose answers carry them (default: the first)
      period: 10                           # also fetch every 10 s (maps that grow without a stamp)
      fields:                              # the map document (see fleetmesh.gateway.lang.gridcodec)
        data: map
        resolution: resolution
        origin.x: origin_x
        origin.y: origin_y
        origin.theta: {path: origin_theta, unit: deg}

The map is fetched when the status names another map id or stamp, every
``period`` if one is set, and again ``retry`` seconds after a failed fetch;
never twice within ``min_interval``. A grid is published only when it differs
from the last one (a new id replaces the old map on the bus).
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from pydantic import Field, model_validator

from fleetmesh.connectors.rest.errors import BadResponse, HttpStatusError, RequestError
from fleetmesh.gateway.sdk import (
    FieldSpec,
    GridDecoder,
    GridFormat,
    MappingError,
    MapPublisher,
    Template,
    compile_mapping,
)

if TYPE_CHECKING:
    from fleetmesh.connectors.rest.link import RobotLink

__all__ = ["MapWatcher", "RestMapConfig"]


class RestMapConfig(GridFormat):
    """Where a robot serves its map and when to fetch it."""

    path: Template = Field(
        ...,
        description="The map resource below base_url: a template over the robot's "
        "variables and map_id (the id its status names).",
    )
    id: FieldSpec | None = Field(None, description="Where the status endpoint's answer names the current map.")
    stamp: FieldSpec | None = Field(
        None, description="Where it says when that map last changed (a new value fetches it again)."
    )
    endpoint: str | None = Field(
        None, description="Name or path of the endpoint whose answers carry id and stamp (default: the first endpoint)."
    )
    period: float | None = Field(
        None, gt=0, le=86400, description="Also fetch every this many seconds (for maps that grow without a stamp)."
    )
    min_interval: float = Field(1.0, ge=0, le=3600, description="Least seconds between two fetches.")
    retry: float = Field(5.0, gt=0, le=3600, description="Seconds before a failed fetch is tried again.")

    @model_validator(mode="after")
    def _when(self) -> RestMapConfig:
        if self.id is None and self.stamp is None and self.period is None:
            raise ValueError("say when to fetch the map: 'id' or 'stamp' (read from the status) or 'period'")
        if self.id is None and "map_id" in str(self.path.source):
            raise ValueError("the map path uses ${map_id}: give 'id', where the status names the map")
        return self

    def endpoint_index(self, labels: list[str], paths: list[str]) -> int:
        """Which endpoint feeds ``id`` and ``stamp``; ValueError when ``endpoint`` names none."""
        if self.endpoint is None:
            if (self.id is not None or self.stamp is not None) and not labels:
                raise ValueError("map: 'id' and 'stamp' are read from an endpoint, and there is none")
            return 0
        for i, (label, path) in enumerate(zip(labels, paths, strict=True)):
            if self.endpoint in (label, path):
                return i
        raise ValueError(f"map.endpoint {self.endpoint!r} is not one of the endpoints ({', '.join(labels)})")


class MapWatcher:
    """Fetches one robot's map when its status says it changed (or on the period) and publishes it."""

    def __init__(self, link: RobotLink, cfg: RestMapConfig, decoder: GridDecoder):
        self.link = link
        self.cfg = cfg
        self.publisher = MapPublisher(decoder, link.handle)
        specs = {k: s for k, s in (("id", cfg.id), ("stamp", cfg.stamp)) if s is not None}
        self._status = compile_mapping(specs) if specs else None
        self.wanted: tuple[Any, Any] | None = None
        """(map id, stamp) as the status names them last."""
        self.fetches = 0
        self._fetched: tuple[Any, Any] | None = None
        self._changed = asyncio.Event()
        self._failed = False

    def observe(self, doc: Any) -> None:
        """A status answer: remember the map id and stamp it names, and fetch when they changed."""
        if self._status is None:
            return
        try:
            named = self._status(doc, self.link.vars)
        except MappingError as exc:
            handle = self.link.handle
            handle.reject("map_id", f"the status names no map: {exc}")
            return
        wanted = (named.get("id"), named.get("stamp"))
        if wanted != self.wanted:
            self.wanted = wanted
            self._changed.set()

    def _due(self) -> bool:
        if self._status is None:
            return True
        if self.wanted is None or (self.cfg.id is not None and self.wanted[0] in (None, "")):
            return False
        return self._failed or self.wanted != self._fetched or self.cfg.period is not None

    async def run(self) -> None:
        """Fetch until cancelled."""
        cfg = self.cfg
        last = float("-inf")
        first = self._status is None  # a map without a status is fetched at once
        while True:
            wait = 0.0 if first else cfg.retry if self._failed else cfg.period
            first = False
            try:
                async with asyncio.timeout(wait):
                    await self._changed.wait()
            except TimeoutError:
                pass
            self._changed.clear()
            if self.link.down:
                await self.link.reach.wait_up()
                continue
            if not self._due():
                continue
            pause = last + cfg.min_interval - time.monotonic()
            if pause > 0:
                await asyncio.sleep(pause)
            last = time.monotonic()
            await self.fetch_once()

    async def fetch_once(self) -> bool:
        """Fetch the map the status names now; True when a new grid was published."""
        link, handle, cfg = self.link, self.link.handle, self.cfg
        wanted = self.wanted
        map_id = None if wanted is None or wanted[0] in (None, "") else str(wanted[0])
        self.fetches += 1
        self._failed = True
        try:
            # the id is the robot's word: quoted, it stays one path segment of the robot's own URL
            ids = {"map_id": quote(map_id, safe="")} if map_id is not None else {}
            path = str(cfg.path.render({**link.vars, **ids}))
            doc = await link.call("GET", path)
        except MappingError as exc:
            handle.reject("map_id", f"map path: {exc}")
            return False
        except (BadResponse, HttpStatusError) as exc:
            handle.reject(f"map_{exc.category}", f"map {map_id or ''}: {exc}")
            return False
        except RequestError as exc:  # the status polls decide whether the robot is down
            handle.counters.fail(f"map_{exc.category}")
            handle.context.ratelog.warning(
                f"{handle.prefix}:map_fetch",
                "%s/%s: map not fetched: %s",
                handle.fleet,
                handle.robot_id,
                exc,
                extra=handle.log_extra,
            )
            return False
        change_key = wanted if cfg.stamp is not None else None
        try:
            result = await link.pool.run(
                self.publisher.prepare, doc, link.vars, map_id, change_key, timeout=max(link.timeout, 30.0)
            )
        except RequestError as exc:  # the decoder's thread did not finish in time
            handle.reject("map_timeout", f"map {map_id or ''}: decoding: {exc}")
            return False
        self._failed = False
        self._fetched = wanted
        return self.publisher.accept(result)
