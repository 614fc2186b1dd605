"""The map-merging bus service.

Keys (``<base>`` is ``fleetmesh/service/<name>``, name defaulting to ``mapmerge``):

* ``<base>/merge`` - queryable, on its exact key (a wildcard get is refused). The get's payload is JSON, one of
  ``{"maps": [OccupancyGrid, ...]}`` (maps given inline),
  ``{"keys": ["fleetmesh/robot/<fleet>/<robot>/map", ...]}`` (key expressions of
  robot maps, ``*`` allowed for the fleet or the robot and nothing else, fetched
  with a get, falling back to the maps this service has seen) or empty (every
  robot map this service has seen); at most ``max_maps`` maps. Optional fields
  ``detector``, ``scale`` and ``rule`` override the service's config. The one
  reply is JSON ``{"map": OccupancyGrid | null, "report": MergeReport}``, or
  an error reply ``{"error": ...}``.
* ``<base>/map`` - the global merged OccupancyGrid (continuous mode).
* ``<base>/report`` - its MergeReport as JSON (continuous mode).

In continuous mode the service subscribes to ``maps_keyexpr`` (every robot
map by default), and when a map changes, merges again after ``debounce``
seconds of quiet (at most ``max_wait`` seconds after the change, however often
maps keep changing) and publishes the result. Merging runs in a worker thread.
It holds at most ``max_maps`` robot maps: a map of one more robot is refused
undecoded (``too_many_maps``) until a held one is deleted; a map whose key has a
wildcard (a put on ``fleetmesh/robot/*/*/map``) or a character no robot id has (a newline, a
space) names no robot and is refused (``bad_map``).

Maps are decoded in a worker thread, the newest of each robot first (:mod:`~fleetmesh.mapmerge.inbox`),
and so are the maps of a query. A map that does not decode (bad data, over the schema's cell limit) is ignored, counted
(``bad_map`` in the service's counters) and logged at most once per 10 s (whatever the robot id); a merge that
fails is logged and the service goes on with the next change.
"""

from __future__ import annotations

import asyncio
import json
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from pydantic import Field, field_validator

from fleetmesh.gateway.sdk import Message, RateLimitedLog, Service, ServiceConfig, ServiceContext, keys
from fleetmesh.mapmerge.errors import MapMergeError
from fleetmesh.mapmerge.grid import GridMap, from_occupancy_grid, to_occupancy_grid
from fleetmesh.mapmerge.inbox import InboxFullError, MapInbox
from fleetmesh.mapmerge.merge import DEFAULT_DETECTOR, MergeResult, merge

if TYPE_CHECKING:
    from fleetmesh.schemas import OccupancyGrid

__all__ = ["MapMergeConfig", "MapMergeService", "merge_reply", "merged_grid"]

GLOBAL_MAP_ID = "global"


class MapMergeConfig(ServiceConfig):
    """Config block of the ``mapmerge`` service."""

    detector: Literal["akaze", "brisk", "kaze", "orb", "sift"] = Field(
        DEFAULT_DETECTOR, description="Feature detector."
    )
    scale: Literal["auto", "fixed", "free"] = Field("auto", description="Scale mode (see fleetmesh.mapmerge.pair).")
    rule: Literal["max", "vote"] = Field("max", description="Fusion rule (see fleetmesh.mapmerge.fuse).")
    continuous: bool = Field(True, description="Merge robot maps as they change and publish the global map.")
    maps_keyexpr: str = Field(keys.ALL_MAPS, description="Robot maps to follow in continuous mode.")
    debounce: float = Field(2.0, ge=0, description="Seconds of quiet after a map change before merging again.")
    max_wait: float = Field(
        30.0,
        gt=0,
        description="Most seconds a change waits for quiet: maps that never stop changing (a robot publishing "
        "several a second) are merged at least this often, the other robots' maps with them.",
    )
    query_timeout: float = Field(5.0, gt=0, description="Seconds to wait when fetching maps named in a query.")

    @field_validator("maps_keyexpr")
    @classmethod
    def _a_key_expression(cls, value: str) -> str:
        """A key expression Zenoh takes: one it refuses crashed the service at every start, in a back-off loop."""
        import zenoh

        try:
            zenoh.KeyExpr(value)
        except Exception as exc:  # zenoh.ZError, which names where it failed in zenoh's sources
            raise ValueError(f"{value!r} is not a Zenoh key expression: {str(exc).split(' at /')[0]}") from None
        return value

    max_maps: int = Field(
        64,
        ge=2,
        description="Most maps one merge query may merge (inline, by key or all seen), and most robot maps held "
        "and merged in continuous mode (a map of one more robot is refused, counted as too_many_maps): a merge's "
        "time grows with the square of their number, and merges run one at a time.",
    )


def map_keyexpr(expr: object) -> str:
    """``expr`` if it is a robot map key expression (``fleetmesh/robot/<fleet>/<robot>/map``, ``*``
    for the fleet or the robot allowed); ValueError otherwise: a query may not make the service
    fetch other keys."""
    text = str(expr)
    parts = text.split("/")
    if (
        len(parts) != 5
        or parts[:2] != [keys.ROOT, "robot"]
        or parts[4] != "map"
        or not all(p == "*" or keys.is_segment(p) for p in parts[2:4])
    ):
        shown = repr(text) if len(text) <= 80 else repr(text[:77]) + "..."
        raise ValueError(f"{shown} is not a robot map key expression (fleetmesh/robot/<fleet or *>/<robot or *>/map)")
    return text


def _robot_name(key: str) -> str:
    parsed = keys.parse_robot_key(key)
    return f"{parsed.fleet}/{parsed.robot_id}" if parsed else key


def merged_grid(result: MergeResult) -> OccupancyGrid | None:
    """The merged map of ``result`` as the bus carries it (None when nothing was merged)."""
    return None if result.merged is None else to_occupancy_grid(result.merged, map_id=GLOBAL_MAP_ID)


def merge_reply(result: MergeResult, grid: OccupancyGrid | None) -> dict[str, Any]:
    """The JSON document a merge query is answered with; ``grid`` is :func:`merged_grid` of ``result``."""
    return {
        "map": None if grid is None else grid.model_dump(mode="json"),
        "report": result.report.model_dump(mode="json"),
    }


def _merged(grids: list[GridMap], opts: dict[str, Any]) -> tuple[MergeResult, OccupancyGrid | None]:
    # in the worker thread: encoding the merged map costs as much as a merge (8000 x 8000 cells: 1.3 s)
    result = merge(grids, **opts)
    return result, merged_grid(result)


class MapMergeService(Service[MapMergeConfig]):
    """Merges robot maps on request and, in continuous mode, as they change."""

    type_name: ClassVar[str] = "mapmerge"
    Config: ClassVar[type[ServiceConfig]] = MapMergeConfig

    def __init__(self, config: ServiceConfig) -> None:
        super().__init__(config)
        self.maps: dict[str, GridMap] = {}
        self._inbox = MapInbox(
            _decoded, self._accept, self._refuse, self._gone, self._superseded, max_keys=self.config.max_maps
        )
        self._changed = asyncio.Event()
        self._lock = asyncio.Lock()
        self.merges = 0
        self.last: MergeResult | None = None

    # ------------------------------------------------------------------ keys

    @property
    def base(self) -> str:
        """``fleetmesh/service/<name>``."""
        return keys.service(self.name)

    # ------------------------------------------------------------------ merging

    async def _merge(
        self, grids: list[GridMap], options: dict[str, Any] | None = None
    ) -> tuple[MergeResult, OccupancyGrid | None]:
        """Merge ``grids`` and encode the result, in a worker thread, one merge at a time."""
        opts = {
            "detector": self.config.detector,
            "scale": self.config.scale,
            "rule": self.config.rule,
            **(options or {}),
        }
        async with self._lock:
            return await asyncio.to_thread(_merged, grids, opts)

    def _accept(self, key: str, grid: GridMap, _msg: Message) -> None:
        self.maps[key] = grid
        self._changed.set()

    def _refuse(self, key: str, exc: Exception) -> None:
        category = "too_many_maps" if isinstance(exc, InboxFullError) else "bad_map"
        self._counters.reject(category)
        self._ratelog.warning(  # keyed by kind, never by the sender's key: made-up robot ids cost no lines
            category, "ignoring the map at %.200s: %.300s", ascii(key)[1:-1], " ".join(str(exc).split())
        )

    def _superseded(self, _key: str) -> None:
        self._counters.reject("map_superseded")

    def _gone(self, key: str) -> None:
        if self.maps.pop(key, None) is not None:
            self._changed.set()

    async def _fetch(self, keyexprs: list[str]) -> list[GridMap]:
        found: dict[str, GridMap] = {}
        for expr in keyexprs:
            try:
                replies = await self._bus.get(expr, timeout=self.config.query_timeout)
            except Exception:
                replies = []
            answered = {msg.key: msg for msg in replies}
            # counted before any is decoded: a key expression matching every robot of a site decoded all their maps
            self._bounded([*found.keys() | answered.keys()], "maps match the keys")
            for key, msg in answered.items():
                try:
                    found[key] = await asyncio.to_thread(_decoded, msg)
                except Exception as exc:
                    self._refuse(key, exc)
            if not replies:
                import zenoh

                pattern = zenoh.KeyExpr(expr)
                for key, grid in self.maps.items():
                    if pattern.intersects(zenoh.KeyExpr(key)):
                        found.setdefault(key, grid)
        return [found[k] for k in sorted(found)]

    async def _answer(self, query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            # parsed and decoded in a worker thread, as maps from the bus are (inbox.py)
            request = await asyncio.to_thread(json.loads, payload) if payload.strip() else {}
            if not isinstance(request, dict):
                raise ValueError("the request must be a JSON object")
            options = {k: request[k] for k in ("detector", "scale", "rule") if k in request}
            if "maps" in request:
                inline = self._bounded(request["maps"], "maps")
                grids = await asyncio.to_thread(_inline_grids, inline)
            elif "keys" in request:
                grids = await self._fetch([map_keyexpr(k) for k in self._bounded(request["keys"], "keys")])
            else:
                grids = [self.maps[k] for k in sorted(self.maps)]
            if not grids:
                raise ValueError("no maps to merge")
            self._bounded(grids, "maps")
            result, grid = await self._merge(grids, options)
        except (MapMergeError, ValueError, TypeError, RecursionError) as exc:  # RecursionError: JSON nested too deep
            self._counters.reject("bad_query")
            self._ratelog.warning("query", "refused a merge query: %.300s", exc)
            query.reply_err(json.dumps({"error": str(exc)}))
            return
        query.reply(str(query.key_expr), json.dumps(merge_reply(result, grid)).encode())

    def _bounded(self, items: Any, what: str) -> list[Any]:
        if not isinstance(items, list):
            raise ValueError(f"{what} must be a list")
        if len(items) > self.config.max_maps:
            raise ValueError(f"{len(items)} {what}: at most {self.config.max_maps} maps are merged at once (max_maps)")
        return items

    async def _continuous(self) -> None:
        while True:
            await self._changed.wait()
            # debounce: wait for a quiet period, but no longer than max_wait after the first change
            loop = asyncio.get_running_loop()
            latest = loop.time() + self.config.max_wait
            while (quiet := min(self.config.debounce, latest - loop.time())) > 0:
                self._changed.clear()
                try:
                    async with asyncio.timeout(quiet):
                        await self._changed.wait()
                except TimeoutError:
                    break
            self._changed.clear()
            grids = [self.maps[k] for k in sorted(self.maps)]
            if not grids:
                continue
            try:
                result, grid = await self._merge(grids)
            except Exception as exc:  # a map no check foresaw must not end continuous merging
                self._ratelog.error("merge", "merge failed: %s", exc)
                continue
            self.merges += 1
            self.last = result
            if grid is not None:
                self._bus.publish(f"{self.base}/map", grid)
            self._bus.put(f"{self.base}/report", json.dumps(result.report.model_dump(mode="json")))
            if result.report.left_out:
                self._log.info("merged %d maps, left out %d", len(grids) - len(result.left_out), len(result.left_out))

    # ------------------------------------------------------------------ lifecycle

    async def run(self, context: ServiceContext) -> None:
        """Declare the queryable, follow robot maps (continuous mode) and serve until cancelled."""
        self._bus = context.bus
        self._log = context.log
        self._counters = context.counters
        self._ratelog = RateLimitedLog(context.log)
        context.bus.queryable(f"{self.base}/merge", self._answer, exact=True)
        if not self.config.continuous:
            await asyncio.Event().wait()
            return
        context.bus.subscribe(self.config.maps_keyexpr, self._inbox.offer)
        try:
            for msg in await context.bus.get(self.config.maps_keyexpr, timeout=1.0):
                self._inbox.offer(msg)
        except Exception:  # nothing cached yet
            pass
        try:
            await self._continuous()
        finally:
            self._inbox.close()


def _decoded(msg: Message) -> GridMap:
    """The map a robot map message holds, named after its robot (raises when it does not decode)."""
    grid = from_occupancy_grid(msg.model(_occupancy_grid_cls()))
    grid.name = _robot_name(msg.key)
    return grid


def _inline_grids(docs: list[Any]) -> list[GridMap]:
    cls = _occupancy_grid_cls()
    return [from_occupancy_grid(cls.model_validate(m)) for m in docs]


def _occupancy_grid_cls() -> Any:
    from fleetmesh.schemas import OccupancyGrid

    return OccupancyGrid
