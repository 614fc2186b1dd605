"""The decisions of site registration: which robot map sits where in the site frame, and when that changes.

Pure logic, no bus: :class:`SiteRegistry` takes what is known about robots and their maps
(:meth:`~SiteRegistry.saw_robot`, :meth:`~SiteRegistry.saw_map`) and each round of merging
(:meth:`~SiteRegistry.apply`, a :class:`~fleetmesh.mapmerge.site_solve.GroupsResult`), and keeps
one :class:`Entry` per robot. The rules (docs/site.md):

* The site frame is the floor plan's frame (a map named :data:`SITE_MAP` among the merged
  maps), or the reference robot's map frame, or, with neither, the frame of the first map that
  links to another (the merge's reference of the first group), kept afterwards.
* A group of linked maps is placed in the site frame through its best established member: the
  floor plan, the reference, a pinned robot, a registered one. A group with none stays unplaced
  ("not linked to the site frame"): nothing is guessed.
* A robot is registered at once by the first merge that places it. Afterwards its transform
  changes only when a different one verifies clearly better (``margin``) in ``confirmations``
  merges in a row; a merge that agrees (within ``tolerance`` metres over the map's extent)
  confirms it. A persisted transform (from the state file) yields to a verified different one
  confirmed the same way, without the margin.
* A pinned transform always wins; a merge that disagrees with it puts a warning in ``reason``.
* A new map id replaces the old map: the old transform is dropped, not applied to the new map.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationError

from fleetmesh.gateway.sdk import apply_transform as apply
from fleetmesh.gateway.sdk import compose_transforms as compose
from fleetmesh.gateway.sdk import invert_transform as invert
from fleetmesh.gateway.sdk import keys
from fleetmesh.mapmerge.site_solve import Group, GroupsResult, Link
from fleetmesh.schemas import (
    RegistrationSource,
    RegistrationStatus,
    SiteRegistration,
    Transform2D,
    utcnow,
)

__all__ = ["SITE_MAP", "Entry", "Pin", "Policy", "SiteRegistry", "disagreement"]

log = logging.getLogger(__name__)

SITE_MAP = "@site"
"""The floor plan's name among the maps handed to merging."""

STATE_VERSION = 1

IDENTITY = Transform2D()

_DEFAULT_EXTENT = [(-10.0, -10.0), (10.0, -10.0), (-10.0, 10.0), (10.0, 10.0)]


@dataclass(frozen=True)
class Policy:
    """How readily a registration changes."""

    tolerance: float = 0.15
    """Two transforms are the same when they place the map's extent within this many metres."""
    margin: float = 0.02
    """A different transform must verify this much better (score) to replace a merged one."""
    confirmations: int = 2
    """... in this many merges in a row."""


@dataclass(frozen=True)
class Pin:
    """An operator-given transform; ``map_id`` restricts it to one map of the robot."""

    transform: Transform2D
    map_id: str | None = None


@dataclass
class Entry:
    """One robot's registration as the registry holds it."""

    robot: str
    map_id: str | None = None
    has_map: bool = False
    transform: Transform2D | None = None
    score: float | None = None
    source: RegistrationSource | None = None
    since: datetime | None = None
    reason: str = "no map yet"
    extent: list[tuple[float, float]] = field(default_factory=lambda: list(_DEFAULT_EXTENT))
    pending: tuple[Transform2D, int] | None = None

    @property
    def registered(self) -> bool:
        """Whether the robot has a transform into the site frame."""
        return self.transform is not None

    def unregister(self, reason: str) -> None:
        """Drop the transform."""
        self.transform = self.score = self.source = self.since = self.pending = None
        self.reason = reason


def disagreement(a: Transform2D, b: Transform2D, extent: Sequence[tuple[float, float]]) -> float:
    """How far apart (metres) two transforms put the points of ``extent``, at most."""
    worst = 0.0
    for x, y in extent:
        ax, ay, _ = apply(a, x, y)
        bx, by, _ = apply(b, x, y)
        worst = max(worst, math.hypot(ax - bx, ay - by))
    return worst


def _fmt(t: Transform2D) -> str:
    return f"({t.x:.2f} m, {t.y:.2f} m, {math.degrees(t.theta):.1f} deg)"


class SiteRegistry:
    """Every robot's registration in one site; see the module doc."""

    def __init__(
        self,
        site: str,
        *,
        floor_plan: bool = False,
        reference_robot: str | None = None,
        pins: Mapping[str, Pin] | None = None,
        policy: Policy | None = None,
    ):
        self.site = site
        self.floor_plan = floor_plan
        self.reference_robot = reference_robot
        self.pins = dict(pins or {})
        self.policy = policy or Policy()
        self.entries: dict[str, Entry] = {}
        self.anchor: tuple[str, str | None] | None = None
        """(robot, map id) whose map frame is the site frame, once chosen (no floor plan)."""
        for robot in self.pins:
            self._pin(self.entry(robot))

    # ------------------------------------------------------------------ inputs

    def entry(self, robot: str) -> Entry:
        """The entry of ``robot`` (``fleet/robot``), created unregistered on first use."""
        e = self.entries.get(robot)
        if e is None:
            e = self.entries[robot] = Entry(robot)
        return e

    def saw_robot(self, robot: str) -> None:
        """A robot exists (its presence was seen), map or not."""
        self.entry(robot)

    def saw_map(
        self, robot: str, map_id: str, extent: list[tuple[float, float]] | None = None, now: datetime | None = None
    ) -> None:
        """A map of ``robot`` arrived; a new map id replaces the old map."""
        e = self.entry(robot)
        if extent:
            e.extent = extent
        previous, e.map_id, e.has_map = e.map_id, map_id, True
        if robot in self.pins:
            self._pin(e)
        elif previous is not None and previous != map_id and e.source is not None:
            log.info(
                "site %s: %s's map changed from %s to %s; its transform is dropped", self.site, robot, previous, map_id
            )
            e.unregister(f"its map changed from {previous} to {map_id}; waiting for a merge that links the new map")
        elif not e.registered:
            if robot == self.reference_robot and self.anchor is None:
                self.anchor = (robot, map_id)
                self._set(e, IDENTITY, 1.0, RegistrationSource.REFERENCE, now)
            elif e.reason == "no map yet" or e.reason.startswith("its map changed"):
                e.reason = "waiting for a merge"

    def _pin(self, e: Entry) -> None:
        pin = self.pins[e.robot]
        if pin.map_id is not None and e.map_id is not None and e.map_id != pin.map_id:
            e.unregister(f"pinned for map {pin.map_id}, but the robot's map is {e.map_id}")
            return
        if e.source != RegistrationSource.PINNED or e.transform != pin.transform:
            e.transform, e.score, e.source, e.since = pin.transform, None, RegistrationSource.PINNED, utcnow()
            e.reason, e.pending = "", None

    # ------------------------------------------------------------------ merging

    def apply(self, result: GroupsResult, now: datetime | None = None) -> list[tuple[Group, Transform2D]]:
        """Take one round of merging: place every group that reaches the site frame.

        Returns those groups, each with the transform from its frame into the site frame."""
        now = now or utcnow()
        placed: set[str] = set()
        framed: list[tuple[Group, Transform2D]] = []
        for group in result.groups:
            frame = self._group_frame(group.links, group.reference, now)
            if frame is not None:
                framed.append((group, frame))
            members = ", ".join(sorted(n for n in group.links if n != SITE_MAP))
            for name, link in sorted(group.links.items()):
                if name == SITE_MAP:
                    continue
                placed.add(name)
                e = self.entry(name)
                if frame is None:
                    if not e.registered:
                        e.reason = f"not linked to the site frame (its group: {members})"
                    continue
                if e.source == RegistrationSource.PINNED:
                    # checked against the other members: through itself, a pin always agrees
                    check = self._established_frame(group.links, exclude=name)
                    if check is not None:
                        self._check_pin(e, compose(check, link.transform), link.score)
                    continue
                self._decide(e, compose(frame, link.transform), link.score, now)
        for name, reason in result.problems.items():
            if name == SITE_MAP or name in placed:
                continue
            e = self.entry(name)
            if not e.registered:
                e.reason = reason
        return framed

    def _group_frame(self, links: Mapping[str, Link], reference: str, now: datetime) -> Transform2D | None:
        """The transform from the group's frame into the site frame, through its best established member."""
        frame = self._established_frame(links)
        if frame is not None:
            return frame
        if self.floor_plan or self.reference_robot is not None or self.anchor is not None:
            return None  # the site frame is elsewhere; this group does not reach it (yet)
        # no site frame yet: the first map that links to another defines it
        e = self.entry(reference)
        self.anchor = (reference, e.map_id)
        log.info("site %s: its frame is %s's map frame (map %s), the first linked map", self.site, reference, e.map_id)
        self._set(e, IDENTITY, links[reference].score, RegistrationSource.REFERENCE, now)
        return invert(links[reference].transform)

    def _established_frame(self, links: Mapping[str, Link], exclude: str | None = None) -> Transform2D | None:
        """The group's frame in the site frame through the floor plan or its best registered member."""
        if SITE_MAP in links:
            return invert(links[SITE_MAP].transform)
        rank = {
            RegistrationSource.REFERENCE: 0,
            RegistrationSource.PINNED: 1,
            RegistrationSource.MERGED: 2,
            RegistrationSource.PERSISTED: 3,
        }
        known = [
            (rank[e.source], -(e.score or 0.0), name)
            for name in links
            if name != exclude
            and (e := self.entries.get(name)) is not None
            and e.transform is not None
            and e.source is not None
        ]
        if not known:
            return None
        _, _, best = min(known)
        t = self.entries[best].transform
        assert t is not None
        return compose(t, invert(links[best].transform))

    def _check_pin(self, e: Entry, cand: Transform2D, score: float) -> None:
        assert e.transform is not None
        off = disagreement(e.transform, cand, e.extent)
        warning = (
            (f"warning: the maps place it at {_fmt(cand)}, {off:.2f} m from the pinned transform (score {score:.3f})")
            if off > self.policy.tolerance
            else ""
        )
        if warning and not e.reason.startswith("warning"):
            log.warning("site %s: %s: %s", self.site, e.robot, warning)
        e.reason = warning

    def _set(
        self, e: Entry, t: Transform2D, score: float | None, source: RegistrationSource, now: datetime | None
    ) -> None:
        e.transform, e.score, e.source, e.since = t, score, source, now or utcnow()
        e.reason, e.pending = "", None

    def _decide(self, e: Entry, cand: Transform2D, score: float, now: datetime) -> None:
        pol = self.policy
        if e.source == RegistrationSource.REFERENCE:
            return
        if e.transform is None or e.source is None:
            self._set(e, cand, score, RegistrationSource.MERGED, now)
            log.info("site %s: %s registered at %s (score %.3f)", self.site, e.robot, _fmt(cand), score)
            return
        current = e.score or 0.0
        if disagreement(e.transform, cand, e.extent) <= pol.tolerance:
            if score > current + pol.margin:
                e.transform = cand  # the same place, verified better: refine it
            if e.source == RegistrationSource.PERSISTED:
                e.source = RegistrationSource.MERGED
                log.info("site %s: %s's persisted transform confirmed", self.site, e.robot)
            e.score, e.pending, e.reason = max(current, score), None, ""
            return
        better = e.source == RegistrationSource.PERSISTED or score >= current + pol.margin
        if not better:
            e.pending = None
            return
        count = 1
        if e.pending is not None and disagreement(e.pending[0], cand, e.extent) <= pol.tolerance:
            count = e.pending[1] + 1
        if count >= pol.confirmations:
            log.warning(
                "site %s: %s moves from %s to %s (score %.3f, was %.3f)",
                self.site,
                e.robot,
                _fmt(e.transform),
                _fmt(cand),
                score,
                current,
            )
            self._set(e, cand, score, RegistrationSource.MERGED, now)
            return
        e.pending = (cand, count)

    # ------------------------------------------------------------------ outputs

    def registration(self, robot: str) -> SiteRegistration:
        """The SiteRegistration of ``robot`` as it stands."""
        e = self.entry(robot)
        fleet, _, robot_id = robot.partition("/")
        registered = e.transform is not None
        return SiteRegistration(
            site=self.site,
            robot_id=robot_id,
            fleet=fleet,
            map_id=e.map_id,
            status=RegistrationStatus.REGISTERED if registered else RegistrationStatus.UNREGISTERED,
            transform=e.transform,
            score=e.score if registered else None,
            source=e.source,
            since=e.since,
            reason=e.reason,
        )

    def robots(self) -> Iterable[str]:
        """Every robot with an entry, sorted."""
        return sorted(self.entries)

    # ------------------------------------------------------------------ persistence

    def dump(self) -> dict[str, Any]:
        """What the state file keeps: the anchor and every merged or reference registration."""
        robots = {}
        for name, e in sorted(self.entries.items()):
            if e.transform is None or e.source in (None, RegistrationSource.PINNED):
                continue
            robots[name] = {
                "map_id": e.map_id,
                "transform": e.transform.model_dump(),
                "score": e.score,
                "since": e.since.isoformat() if e.since else None,
                "reference": e.source == RegistrationSource.REFERENCE,
            }
        return {
            "version": STATE_VERSION,
            "site": self.site,
            "anchor": list(self.anchor) if self.anchor else None,
            "robots": robots,
        }

    def load(self, doc: Mapping[str, Any]) -> int:
        """Restore a :meth:`dump`: transforms come back ``persisted`` (the reference stays the reference);
        pins win over them. Returns how many were restored.

        Raises:
            ValueError: the document is not a state of this site.
        """
        if not isinstance(doc, Mapping) or doc.get("version") != STATE_VERSION or doc.get("site") != self.site:
            raise ValueError(f"not a version {STATE_VERSION} state of site {self.site!r}")
        try:  # all of it or nothing: a file that is wrong anywhere restores no robot
            state = _State.model_validate(doc)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            raise ValueError(f"{where}: {first['msg']} ({exc.error_count()} errors)") from None
        for name in [*state.robots, *([state.anchor[0]] if state.anchor else [])]:
            fleet, _, robot_id = name.partition("/")
            try:
                keys.registration(self.site, fleet, robot_id)
            except ValueError as exc:
                raise ValueError(f"robots: {name[:60]!r} is not a <fleet>/<robot>: {exc}") from None
        self.anchor = state.anchor
        n = 0
        for name, item in state.robots.items():
            if name in self.pins:
                continue
            e = self.entry(name)
            e.map_id, e.transform, e.score, e.since = item.map_id, item.transform, item.score, item.since or utcnow()
            e.source = RegistrationSource.REFERENCE if item.reference else RegistrationSource.PERSISTED
            e.reason = (
                "" if e.source == RegistrationSource.REFERENCE else "restored from the state file; not yet confirmed"
            )
            n += 1
        return n


class _Kept(BaseModel):
    """One robot's registration as :meth:`SiteRegistry.dump` keeps it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    map_id: str | None = None
    transform: Transform2D
    score: float | None = Field(None, ge=0, le=1)
    since: AwareDatetime | None = None
    reference: bool = False


class _State(BaseModel):
    """A state file (:meth:`SiteRegistry.dump`), checked whole before any of it is restored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    version: int
    site: str
    anchor: tuple[str, str | None] | None = None
    robots: dict[str, _Kept] = Field(default_factory=dict)
