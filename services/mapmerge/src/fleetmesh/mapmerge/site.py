"""The site registration service (``type: site``): every robot's map in one site frame, on the bus.

It follows every robot map (``maps_keyexpr``, ``fleetmesh/robot/*/*/map`` by default) and
every robot's presence, merges the maps after ``debounce`` seconds of quiet (through
:func:`fleetmesh.mapmerge.merge.merge`, in a worker thread), decides with
:class:`~fleetmesh.mapmerge.site_registry.SiteRegistry` and publishes, per robot, a
:class:`~fleetmesh.schemas.SiteRegistration` on ``fleetmesh/site/<site>/frame/<fleet>/<robot>``
whenever it changes (and all of them every ``republish`` seconds), and the largest group of maps placed
in the site frame, fused, on ``fleetmesh/site/<site>/map`` (an OccupancyGrid whose origin is in site
coordinates). It answers gets on those keys with what it holds, and keeps its registrations in
``state_file`` so a restart starts from them.
See docs/site.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import zenoh
from pydantic import Field, PrivateAttr, field_validator, model_validator

from fleetmesh.gateway.sdk import (
    ConfigFile,
    Message,
    RateLimitedLog,
    Service,
    ServiceConfig,
    ServiceContext,
    StrictModel,
    encoding_for,
    keys,
)
from fleetmesh.gateway.sdk import apply_transform as apply
from fleetmesh.mapmerge.errors import MapFileError
from fleetmesh.mapmerge.grid import GridMap, from_occupancy_grid, load_map, to_occupancy_grid
from fleetmesh.mapmerge.inbox import MapInbox
from fleetmesh.mapmerge.merge import DEFAULT_DETECTOR
from fleetmesh.mapmerge.site_registry import SITE_MAP, Pin, Policy, SiteRegistry
from fleetmesh.mapmerge.site_solve import (
    Group,
    GroupsResult,
    map_extent,
    merge_groups,
    solve_anchors,
)
from fleetmesh.schemas import OccupancyGrid, Presence, SiteRegistration, Transform2D

__all__ = ["AnchorPair", "PinConfig", "SiteConfig", "SiteService"]

MAX_STATE_BYTES = 32 * 1024 * 1024
"""A state file larger than this is not read (10,000 robots take about 3 MB)."""
MAX_ANCHORS = 1000
"""Anchor pairs one pin may have (an operator measures a handful)."""
_ROBOT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*/[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


class AnchorPair(StrictModel):
    """One point seen in both frames (as Open-RMF's reference_coordinates)."""

    robot: tuple[float, float] = Field(..., description="The point in the robot's map frame, metres.")
    site: tuple[float, float] = Field(..., description="The same point in the site frame, metres.")


class PinConfig(StrictModel):
    """An operator-given transform of one robot's map into the site frame: x/y/theta, or anchor points."""

    x: float | None = Field(None, allow_inf_nan=False, description="Translation along the site's x, metres.")
    y: float | None = Field(None, allow_inf_nan=False, description="Translation along the site's y, metres.")
    theta: float | None = Field(None, allow_inf_nan=False, description="Rotation, radians.")
    anchors: list[AnchorPair] = Field(
        default_factory=list,
        max_length=MAX_ANCHORS,
        description="Two or more points in both frames (at most 1000); the transform is their least-squares "
        "rigid fit (instead of x/y/theta), whose residual must be within the site's tolerance.",
    )
    map_id: str | None = Field(None, description="Only for this map id of the robot (default: whatever map it has).")
    _solved: tuple[Transform2D, float] | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _one_way(self) -> PinConfig:
        given = [v is not None for v in (self.x, self.y, self.theta)]
        if self.anchors and any(given):
            raise ValueError("give either x/y/theta or anchors, not both")
        if not self.anchors and not any(given):
            raise ValueError("give x/y/theta or at least two anchors")
        if self.anchors:  # raises on too few or degenerate points
            self._solved = solve_anchors([(a.robot, a.site) for a in self.anchors])
        return self

    def transform(self) -> tuple[Transform2D, float]:
        """The pinned transform and its anchor residual (0 for x/y/theta)."""
        if self._solved is not None:
            return self._solved
        return Transform2D(x=self.x or 0.0, y=self.y or 0.0, theta=self.theta or 0.0), 0.0


class SiteConfig(ServiceConfig):
    """Config block of the ``site`` service."""

    site: str = Field(
        "site",
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$",
        description="The site frame's name: the frame_id of site poses and site commands.",
    )
    floor_plan: ConfigFile | None = Field(
        None,
        description="A map_server YAML (floor plan or site map) whose frame is the site frame "
        "(relative to the config's folder).",
    )
    reference_robot: str | None = Field(
        None, description="<fleet>/<robot> whose (first) map frame is the site frame, instead of a floor plan."
    )
    pins: dict[str, PinConfig] = Field(
        default_factory=dict, description="Operator-given transforms by <fleet>/<robot>; a pin wins over merging."
    )
    state_file: str | None = Field(
        None, description="Where the registrations are kept across restarts (JSON); none: not kept."
    )
    maps_keyexpr: str = Field(keys.ALL_MAPS, description="Robot maps to follow.")
    debounce: float = Field(1.0, ge=0, description="Seconds of quiet after a map change before merging again.")
    republish: float = Field(
        10.0, ge=0, description="Seconds between republishing every registration; 0: on change only."
    )
    detector: Literal["akaze", "brisk", "kaze", "orb", "sift"] = Field(
        DEFAULT_DETECTOR, description="Feature detector."
    )
    scale: Literal["auto", "fixed", "free"] = Field("auto", description="Scale mode of merging.")
    tolerance: float = Field(
        0.15, gt=0, description="Metres (over a map's extent) within which two transforms are the same one."
    )
    margin: float = Field(
        0.02, ge=0, le=1, description="How much better a different transform must verify to replace a merged one."
    )
    confirmations: int = Field(2, ge=1, description="Merges in a row that must find that different transform.")

    @field_validator("reference_robot")
    @classmethod
    def _robot(cls, value: str | None) -> str | None:
        if value is not None and not _ROBOT_RE.match(value):
            raise ValueError(f"expected <fleet>/<robot>, got {value!r}")
        return value

    @field_validator("floor_plan")
    @classmethod
    def _floor_plan_loads(cls, value: Path | None) -> Path | None:
        """A floor plan that does not load (its image missing, too large, malformed) is a config error at its
        place, not a service that fails at every start."""
        if value is not None:
            try:
                load_map(value)
            except MapFileError as exc:
                raise ValueError(str(exc)) from None
        return value

    @field_validator("pins")
    @classmethod
    def _pins(cls, value: dict[str, PinConfig]) -> dict[str, PinConfig]:
        for name in value:
            if not _ROBOT_RE.match(name):
                raise ValueError(f"pins: expected <fleet>/<robot> keys, got {name!r}")
        return value

    @model_validator(mode="after")
    def _one_site_map(self) -> SiteConfig:
        if self.floor_plan and self.reference_robot:
            raise ValueError("give floor_plan or reference_robot, not both")
        for name, pin in self.pins.items():
            residual = pin.transform()[1]
            if not residual <= self.tolerance:  # inf and NaN too: squares that overflowed
                raise ValueError(
                    f"pins: {name}: its anchors fit no rigid transform within tolerance {self.tolerance:g} m "
                    f"(residual {residual:.3g} m): a pair swapped or mistyped, or in other units?"
                )
        return self


def _robot_name(key: str) -> str | None:
    parsed = keys.parse_robot_key(key)
    return f"{parsed.fleet}/{parsed.robot_id}" if parsed else None


def _decoded(msg: Message) -> tuple[str, GridMap]:
    """(map id, map) of a robot map message, named after its robot (raises when it does not decode)."""
    grid_msg = OccupancyGrid.model_validate_json(msg.payload)
    grid = from_occupancy_grid(grid_msg)
    grid.name = _robot_name(msg.key) or msg.key
    return grid_msg.map_id, grid


class SiteService(Service[SiteConfig]):
    """Registers every robot's map in one site frame; see the module doc."""

    type_name: ClassVar[str] = "site"
    Config: ClassVar[type[ServiceConfig]] = SiteConfig

    def __init__(self, config: ServiceConfig) -> None:
        super().__init__(config)
        cfg = self.config
        pins = {name: Pin(p.transform()[0], p.map_id) for name, p in cfg.pins.items()}
        self.registry = SiteRegistry(
            cfg.site,
            floor_plan=cfg.floor_plan is not None,
            reference_robot=cfg.reference_robot,
            pins=pins,
            policy=Policy(tolerance=cfg.tolerance, margin=cfg.margin, confirmations=cfg.confirmations),
        )
        self.maps: dict[str, GridMap] = {}
        self._inbox = MapInbox(_decoded, self._accept, self._refuse, superseded=self._superseded)
        self._digests: dict[str, str] = {}
        self._merged_digests: dict[str, str] | None = None
        self._floor: GridMap | None = None
        self._published: dict[str, str] = {}
        self._changed = asyncio.Event()
        self.merges = 0
        self.last: GroupsResult | None = None
        self.site_map: OccupancyGrid | None = None
        """The latest merged map in the site frame (published on ``fleetmesh/site/<site>/map``)."""
        self.merge_done = asyncio.Condition()
        """Notified after every round of merging (tests and the benchmark wait on it)."""

    # ------------------------------------------------------------------ state

    def _load_state(self) -> None:
        if not self.config.state_file:
            return
        path = Path(self.config.state_file)
        if not path.exists():
            return
        if not path.is_file():  # a FIFO would block the event loop here, a device feed it forever
            self._log.error("site %s: ignoring the state file %s: not a regular file", self.config.site, path)
            return
        if (size := path.stat().st_size) > MAX_STATE_BYTES:  # read whole on the event loop, parsed in memory
            self._log.error(
                "site %s: ignoring the state file %s: %d bytes, over the %d-byte limit of a state file",
                self.config.site,
                path,
                size,
                MAX_STATE_BYTES,
            )
            return
        try:
            n = self.registry.load(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self._log.error("site %s: ignoring the state file %s: %s", self.config.site, path, exc)
            return
        self._log.info("site %s: %d registrations restored from %s", self.config.site, n, path)

    def _save_state(self) -> None:
        if not self.config.state_file:
            return
        path = Path(self.config.state_file)
        tmp = path.with_name(path.name + ".tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self.registry.dump(), indent=1), encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:  # the last good state stays; a half-written copy must not hold the disk
            with contextlib.suppress(OSError):
                tmp.unlink()
            self._log.error("site %s: cannot write the state file %s: %s", self.config.site, path, exc)

    # ------------------------------------------------------------------ inputs

    def _on_map(self, msg: Message) -> None:
        if _robot_name(msg.key) is not None:
            self._inbox.offer(msg)

    def _accept(self, key: str, decoded: tuple[str, GridMap], msg: Message) -> None:
        map_id, grid = decoded
        name = grid.name
        self._digests[name] = hashlib.sha1(msg.payload).hexdigest()
        self.maps[name] = grid
        self.registry.saw_map(name, map_id, map_extent(grid))
        self._publish_changes()
        self._changed.set()

    def _superseded(self, _key: str) -> None:
        self._counters.reject("map_superseded")

    def _refuse(self, key: str, exc: Exception) -> None:
        self._counters.reject("bad_map")
        self._ratelog.warning(  # keyed by kind, never by the sender's key: made-up robot ids cost no lines
            "bad map", "site %s: ignoring the map at %.200s: %.300s", self.config.site, key, " ".join(str(exc).split())
        )

    def _on_presence(self, msg: Message) -> None:
        try:
            p = Presence.model_validate_json(msg.payload)
        except Exception:
            return
        name = f"{p.fleet}/{p.robot_id}"
        try:
            followed = self._maps_expr.intersects(zenoh.KeyExpr(keys.map_(p.fleet, p.robot_id)))
        except ValueError:
            return
        if followed and name not in self.registry.entries:
            self.registry.saw_robot(name)
            self._publish_changes()

    # ------------------------------------------------------------------ outputs

    def _publish_changes(self, everything: bool = False) -> int:
        n = 0
        for name in self.registry.robots():
            reg = self.registry.registration(name)
            digest = reg.model_dump_json(exclude={"timestamp"})
            if not everything and self._published.get(name) == digest:
                continue
            self._published[name] = digest
            self._bus.publish(keys.registration(reg.site, reg.fleet, reg.robot_id), reg)
            n += 1
        return n

    async def _publish_site_map(self, framed: list[tuple[Group, Transform2D]]) -> None:
        """The largest group placed in the site frame, fused, with its origin in site coordinates
        (encoded in a worker thread: 8000 x 8000 cells take over a second)."""
        best = max(framed, key=lambda gf: (len(gf[0].links), SITE_MAP in gf[0].links), default=None)
        if best is None or best[0].merged is None:
            return
        group, frame = best
        merged = group.merged
        assert merged is not None
        origin = apply(frame, *merged.origin)
        grid = GridMap(cells=merged.cells, resolution=merged.resolution, origin=origin, name=f"site-{self.config.site}")
        site_map = await asyncio.to_thread(to_occupancy_grid, grid)
        self.site_map = site_map
        self._bus.publish(keys.site_map(self.config.site), site_map)

    def _answer_map(self, query: zenoh.Query) -> None:
        if self.site_map is not None:
            query.reply(
                keys.site_map(self.config.site),
                self.site_map.model_dump_json(exclude_none=True),
                encoding=encoding_for(OccupancyGrid),
            )

    def _answer(self, query: zenoh.Query) -> None:
        asked = zenoh.KeyExpr(str(query.key_expr))
        for name in self.registry.robots():
            reg = self.registry.registration(name)
            key = keys.registration(reg.site, reg.fleet, reg.robot_id)
            if asked.intersects(zenoh.KeyExpr(key)):
                query.reply(key, reg.model_dump_json(exclude_none=True), encoding=encoding_for(SiteRegistration))

    # ------------------------------------------------------------------ merging

    def _inputs(self) -> dict[str, GridMap]:
        maps = dict(self.maps)
        if self._floor is not None:
            maps[SITE_MAP] = self._floor
        return maps

    async def merge_now(self) -> GroupsResult | None:
        """One round: merge the maps (unless none changed since the last round), decide, publish."""
        if self._merged_digests == self._digests:
            return None
        digests = dict(self._digests)
        maps = self._inputs()
        if not maps:
            return None
        t0 = time.monotonic()
        try:
            result = await asyncio.to_thread(merge_groups, maps, detector=self.config.detector, scale=self.config.scale)
        except Exception as exc:  # a map no check foresaw must not end the site's merging
            self._ratelog.error("merge", "site %s: merge failed: %s", self.config.site, exc)
            return None
        self._merged_digests = digests
        framed = self.registry.apply(result)
        await self._publish_site_map(framed)
        self.merges += 1
        self.last = result
        changed = self._publish_changes()
        if changed:
            self._save_state()
        self._log.info(
            "site %s: merged %d maps in %.1f s (%d merge calls, %d groups), %d registrations changed",
            self.config.site,
            len(maps),
            time.monotonic() - t0,
            result.merges,
            len(result.groups),
            changed,
        )
        async with self.merge_done:
            self.merge_done.notify_all()
        return result

    async def _merging(self) -> None:
        while True:
            await self._changed.wait()
            while True:  # debounce: wait for a quiet period
                self._changed.clear()
                try:
                    async with asyncio.timeout(self.config.debounce):
                        await self._changed.wait()
                except TimeoutError:
                    break
            self._changed.clear()
            await self.merge_now()

    async def _republishing(self) -> None:
        while True:
            await asyncio.sleep(self.config.republish)
            self._publish_changes(everything=True)

    # ------------------------------------------------------------------ lifecycle

    async def run(self, context: ServiceContext) -> None:
        """Restore the state, follow maps and presence, merge and publish until cancelled."""
        self._bus = context.bus
        self._log = context.log
        self._counters = context.counters
        self._ratelog = RateLimitedLog(context.log)
        self._maps_expr = zenoh.KeyExpr(self.config.maps_keyexpr)
        if self.config.floor_plan:  # (a big plan takes a while: not on the loop)
            self._floor = await asyncio.to_thread(load_map, self.config.floor_plan)
            self._floor.name = SITE_MAP
        self._load_state()
        for name, pin in self.config.pins.items():
            t, residual = pin.transform()
            self._log.info(
                "site %s: %s pinned at (%.3f, %.3f, %.4f rad)%s",
                self.config.site,
                name,
                t.x,
                t.y,
                t.theta,
                f", anchor residual {residual:.3f} m" if pin.anchors else "",
            )
        context.bus.queryable(f"{keys.SITE}/{self.config.site}/frame/*/*", self._answer)
        context.bus.queryable(keys.site_map(self.config.site), self._answer_map)
        self._publish_changes(everything=True)
        context.bus.subscribe(self.config.maps_keyexpr, self._on_map)
        context.bus.subscribe(keys.ALL_PRESENCE, self._on_presence)
        for expr, handler in ((self.config.maps_keyexpr, self._on_map), (keys.ALL_PRESENCE, self._on_presence)):
            with contextlib.suppress(Exception):  # nothing cached yet
                for msg in await context.bus.get(expr, timeout=2.0):
                    handler(msg)
        tasks = [asyncio.create_task(self._merging(), name=f"site {self.config.site}: merging")]
        if self.config.republish > 0:
            tasks.append(asyncio.create_task(self._republishing(), name=f"site {self.config.site}: republish"))
        try:
            await asyncio.gather(*tasks)
        finally:
            for task in tasks:
                task.cancel()
            self._inbox.close()
            self._save_state()

    def registration(self, robot: str) -> SiteRegistration:
        """The current registration of ``robot`` (``fleet/robot``)."""
        return self.registry.registration(robot)

    def status(self) -> dict[str, Any]:
        """Counts for logs and tests."""
        regs = [self.registry.registration(n) for n in self.registry.robots()]
        return {
            "merges": self.merges,
            "robots": len(regs),
            "registered": sum(r.status.value == "registered" for r in regs),
        }
