"""Site frames on the gateway: robots' poses in site coordinates, and site commands in the robot's own frame.

The site registration service (``type: site`` in fleetmesh-mapmerge) publishes one
:class:`~fleetmesh.schemas.SiteRegistration` per robot map on
``fleetmesh/site/<site>/frame/<fleet>/<robot>``. :class:`SiteFrames` follows them
(and reads what is already there at start), and the connector context uses it to

* add ``site_pose`` to every RobotState of a registered robot (:meth:`SiteFrames.place`);
* turn a ``move_to`` whose ``pose.frame_id`` names a site into the robot's own frame, or refuse it
  when the robot has no verified transform there (:meth:`SiteFrames.localize`).

Nothing is guessed: a robot without a registration in a site gets no site pose there, and a
site command for it is refused. The transform math lives here once (:func:`apply`,
:func:`invert`, :func:`compose`); the registration service uses the same functions.
"""

from __future__ import annotations

import asyncio
import logging
import math
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import Message
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import (
    Command,
    MoveTo,
    Pose,
    RegistrationStatus,
    RobotState,
    SiteRegistration,
    Transform2D,
)
from fleetmesh.schemas.models import FollowRoute, InitPosition, Waypoint

if TYPE_CHECKING:
    from fleetmesh.gateway.infra.bus import Bus

__all__ = ["SiteFrames", "apply", "compose", "invert", "registration_fault", "wrap"]

log = logging.getLogger(__name__)

START_TIMEOUT = 2.0
"""Seconds :meth:`SiteFrames.start` waits for the registrations already published."""
MAX_CLOCK_SKEW = 300.0
"""Seconds a registration's timestamp may be ahead of this gateway's clock; one further ahead is ignored
(newer wins: a sample from 2999 would otherwise hold its transform against every later registration)."""


def wrap(theta: float) -> float:
    """An angle in (-pi, pi]."""
    wrapped = math.remainder(theta, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def apply(t: Transform2D, x: float, y: float, theta: float = 0.0) -> tuple[float, float, float]:
    """The pose ``(x, y, theta)`` of the transform's source frame, in its target frame (theta wrapped)."""
    c, s = math.cos(t.theta), math.sin(t.theta)
    return c * x - s * y + t.x, s * x + c * y + t.y, wrap(theta + t.theta)


def invert(t: Transform2D) -> Transform2D:
    """The transform from ``t``'s target frame back to its source frame."""
    c, s = math.cos(t.theta), math.sin(t.theta)
    return Transform2D(x=-(c * t.x + s * t.y), y=s * t.x - c * t.y, theta=wrap(-t.theta))


def compose(a: Transform2D, b: Transform2D) -> Transform2D:
    """``a`` after ``b``: a point goes through ``b`` first, then ``a``."""
    x, y, theta = apply(a, b.x, b.y, b.theta)
    return Transform2D(x=x, y=y, theta=theta)


_validate_pose = Pose.__pydantic_validator__.validate_python  # the hot path: cheaper than Pose(**kwargs)


def registration_fault(reg: SiteRegistration, key: str) -> tuple[str, str] | None:
    """Why a registration sample at ``key`` is to be ignored, as (kind, reason), or None when it may be
    applied: it names another robot or site than its key (``key``), its transform is not finite
    (``non_finite``), or its timestamp is more than :data:`MAX_CLOCK_SKEW` ahead (``future``: the newest
    wins, so one sample dated 2999 would hold its transform against every later one)."""
    try:
        expected = keys.registration(reg.site, reg.fleet, reg.robot_id)
    except ValueError:
        expected = None
    if expected != key:
        return "key", f"it names {reg.fleet[:60]}/{reg.robot_id[:60]} in site {reg.site[:60]}"
    t = reg.transform
    if t is not None and not all(math.isfinite(v) for v in (t.x, t.y, t.theta)):
        return "non_finite", "its transform is not finite"
    ahead = (reg.timestamp - datetime.now(UTC)).total_seconds()
    if ahead > MAX_CLOCK_SKEW:
        return "future", f"its timestamp {reg.timestamp.isoformat()} is {ahead:.0f} s ahead"
    return None


def _pose_in(t: Transform2D, pose: Pose, frame_id: str | None) -> Pose | None:
    """``pose`` through ``t``, in ``frame_id``; None when that overflows (finite poses and transforms near
    the largest double: the pose would be an infinity, which no Pose holds)."""
    x, y, theta = apply(t, pose.x, pose.y, pose.theta)
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return _validate_pose({"x": x, "y": y, "theta": theta, "frame_id": frame_id})


class SiteFrames:
    """The registrations of every site on the bus, as the gateway applies them.

    ``sites`` names sites that exist even before any registration of them was seen: a site
    command for such a site is refused rather than passed through in the robot's frame.
    """

    def __init__(self, bus: Bus | None = None, sites: list[str] | tuple[str, ...] = (), log_interval: float = 10.0):
        self.bus = bus
        self.sites: set[str] = set(sites)
        # (fleet, robot) -> {site: registration}, registered ones only: what the hot path reads
        self._registered: dict[tuple[str, str], dict[str, SiteRegistration]] = {}
        self._latest: dict[tuple[str, str, str], SiteRegistration] = {}
        self._sub: Any = None
        self._catch_up: asyncio.Task[int] | None = None
        self.rejected = 0
        """Registrations ignored: malformed, at a key that is not theirs, or with a non-finite transform."""
        self._ratelog = RateLimitedLog(log, log_interval)

    # ------------------------------------------------------------------ following the bus

    async def start(self) -> None:
        """Subscribe to every registration; the ones already published are read in the background
        (the gateway's start does not wait for them)."""
        assert self.bus is not None
        self._sub = self.bus.subscribe(keys.ALL_REGISTRATIONS, self.on_message)
        self._catch_up = asyncio.create_task(self.read_published(), name="site frames: catch up")

    async def read_published(self) -> int:
        """Read the registrations already on the bus (the registration service answers gets); how many."""
        assert self.bus is not None
        try:
            replies = await self.bus.get(keys.ALL_REGISTRATIONS, timeout=START_TIMEOUT)
        except Exception as exc:  # nobody answers yet: the subscription fills in
            log.debug("no site registrations at start: %s", exc)
            return 0
        for msg in replies:
            self.on_message(msg)
        return len(replies)

    def close(self) -> None:
        """Stop following registrations."""
        if self._catch_up is not None:
            self._catch_up.cancel()
            self._catch_up = None
        if self._sub is not None and self.bus is not None:
            self.bus.undeclare(self._sub)
            self._sub = None

    def on_message(self, msg: Message) -> None:
        """Take one registration sample (a malformed one is counted and ignored)."""
        if msg.deleted:
            return
        try:
            reg = SiteRegistration.model_validate_json(msg.payload)
        except ValidationError as exc:
            self._reject(msg.key, "malformed", f"malformed: {exc.errors()[0]['msg']}")
            return
        fault = registration_fault(reg, msg.key)
        if fault is not None:
            self._reject(msg.key, *fault)
            return
        self.update(reg)

    def _reject(self, key: str, kind: str, why: str) -> None:
        """Count and log (rate-limited by ``kind``, never by the sender's text) a registration ignored."""
        self.rejected += 1
        self._ratelog.warning(
            f"site:{kind}",
            "ignoring the site registration at %.200s: %s (%d ignored so far)",
            key,
            why,
            self.rejected,
        )

    def update(self, reg: SiteRegistration) -> None:
        """Apply one registration (newer than what is held for that robot and site, or ignored)."""
        ident = (reg.site, reg.fleet, reg.robot_id)
        held = self._latest.get(ident)
        if held is not None and held.timestamp > reg.timestamp:
            return
        self._latest[ident] = reg
        self.sites.add(reg.site)
        robot = (reg.fleet, reg.robot_id)
        if reg.status == RegistrationStatus.REGISTERED and reg.transform is not None:
            self._registered.setdefault(robot, {})[reg.site] = reg
        else:
            by_site = self._registered.get(robot)
            if by_site is not None:
                by_site.pop(reg.site, None)
                if not by_site:
                    del self._registered[robot]

    def registration(self, site: str, fleet: str, robot_id: str) -> SiteRegistration | None:
        """The latest registration of a robot in a site (registered or not), if any."""
        return self._latest.get((site, fleet, robot_id))

    # ------------------------------------------------------------------ states

    def registered(self, fleet: str, robot_id: str) -> bool:
        """Whether the robot is registered in any site frame (so :meth:`place` would add a site pose)."""
        return (fleet, robot_id) in self._registered

    def place(self, state: RobotState) -> RobotState:
        """``state`` with ``site_pose`` set when the robot is registered (unchanged otherwise)."""
        by_site = self._registered.get((state.fleet, state.robot_id))
        if by_site is None or state.pose is None:
            return state
        # one site per robot is the usual case; with several, the first by name
        site = min(by_site) if len(by_site) > 1 else next(iter(by_site))
        reg = by_site[site]
        pose = state.pose
        if pose.frame_id == site:
            site_pose = pose
        elif pose.frame_id is not None and reg.map_id is not None and pose.frame_id != reg.map_id:
            return state  # the robot says it is on another map than the registered one
        else:
            assert reg.transform is not None
            placed = _pose_in(reg.transform, pose, site)
            if placed is None:
                return state  # no finite site pose: none is guessed
            site_pose = placed
        return state.model_copy(update={"site_pose": site_pose})

    # ------------------------------------------------------------------ commands

    def localize(self, command: Command, on_map: str | None = None) -> tuple[Command, str | None]:
        """``command`` in the robot's own frame, or a reason to refuse it.

        Every pose of the action whose ``frame_id`` names a site (a ``move_to``'s or an ``init_position``'s
        pose, each pose of a ``follow_route``) is transformed into the robot's map frame (``frame_id``
        becomes the registered map id); one the robot has no verified transform for refuses the command,
        and so does a registration for another map than ``on_map``, the one the robot's latest state names
        (as :meth:`place` gives such a robot no site pose). Any other command is returned as it is.
        """
        action = command.action
        if isinstance(action, MoveTo | InitPosition):
            pose, why = self._local(command, action.pose, on_map)
            if why is not None or pose is action.pose:
                return command, why
            local: MoveTo | InitPosition | FollowRoute = action.model_copy(update={"pose": pose})
        elif isinstance(action, FollowRoute):
            waypoints: list[Waypoint] = []
            for i, stop in enumerate(action.waypoints):
                if stop.pose is None:  # a node the robot knows by id
                    waypoints.append(stop)
                    continue
                at, why = self._local(command, stop.pose, on_map)
                if why is not None:
                    return command, f"waypoint {i}: {why}"
                waypoints.append(stop if at is stop.pose else stop.model_copy(update={"pose": at}))
            if all(a is b for a, b in zip(waypoints, action.waypoints, strict=True)):
                return command, None
            local = action.model_copy(update={"waypoints": waypoints})
        else:
            return command, None
        return command.model_copy(update={"action": local}), None

    def _local(self, command: Command, pose: Pose, on_map: str | None) -> tuple[Pose, str | None]:
        """``pose`` in the robot's map frame when it is in a site frame (else as it is), or why it cannot be."""
        site = pose.frame_id
        if site is None or site not in self.sites:
            return pose, None
        reg = self._latest.get((site, command.fleet, command.robot_id))
        if reg is None or reg.status != RegistrationStatus.REGISTERED or reg.transform is None:
            why = reg.reason if reg is not None and reg.reason else "no registration yet"
            return pose, (
                f"{command.fleet}/{command.robot_id} is not registered in site {site!r} ({why}); "
                f"a site {command.action.type} needs a verified transform"
            )
        if on_map is not None and on_map != site and reg.map_id is not None and on_map != reg.map_id:
            return pose, (
                f"{command.fleet}/{command.robot_id} is on map {on_map[:60]!r}, but its registration in site "
                f"{site!r} holds for map {reg.map_id[:60]!r}; a site {command.action.type} needs a verified "
                "transform of the robot's map"
            )
        local = _pose_in(invert(reg.transform), pose, reg.map_id)
        if local is None:
            return (
                pose,
                f"the site pose ({pose.x:g}, {pose.y:g}) in {site!r} is beyond any finite pose of the robot's map",
            )
        return local, None
