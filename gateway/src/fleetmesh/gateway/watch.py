"""``fleetmesh watch``: a live terminal table of the robots seen on a bus."""

from __future__ import annotations

import asyncio
import math
import sys
import time
from typing import Any, TextIO

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.ratelimit import RateLimitedLog
from fleetmesh.schemas import Presence, RobotState

__all__ = ["RobotTable", "watch"]


class RobotTable:
    """The latest state and presence of every robot, rendered as text."""

    def __init__(self) -> None:
        self.states: dict[tuple[str, str], RobotState] = {}
        self.presence: dict[tuple[str, str], Presence] = {}
        self.alive: set[tuple[str, str]] = set()
        self.updated: dict[tuple[str, str], float] = {}
        self.stats: dict[str, dict[str, Any]] = {}

    def on_state(self, state: RobotState) -> None:
        key = (state.fleet, state.robot_id)
        self.states[key] = state
        self.updated[key] = time.monotonic()

    def on_presence(self, p: Presence) -> None:
        self.presence[(p.fleet, p.robot_id)] = p

    def on_alive(self, key: str, alive: bool) -> None:
        parsed = keys.parse_robot_key(key)
        if parsed:
            (self.alive.add if alive else self.alive.discard)((parsed.fleet, parsed.robot_id))

    def on_stats(self, stats: dict[str, Any]) -> bool:
        """Keep one gateway's stats; False (not kept) when they do not render: a buggy or hostile peer's
        document must not break the table of every other gateway."""
        gw = str(stats.get("gateway"))
        try:
            self._stats_lines(gw, stats)
        except (AttributeError, TypeError, ValueError, KeyError):
            return False
        self.stats[gw] = stats
        return True

    def render_stats(self) -> list[str]:
        """One line per connector of every gateway seen: messages and commands."""
        return [line for gw, stats in sorted(self.stats.items()) for line in self._stats_lines(gw, stats)]

    @staticmethod
    def _stats_lines(gw: str, stats: dict[str, Any]) -> list[str]:
        lines = []
        for name, c in sorted(stats.get("connectors", {}).items()):
            rejected = sum(c.get("rejected", {}).values())
            failures = sum(c.get("failures", {}).values())
            commands = ", ".join(f"{k} {v}" for k, v in sorted(c.get("commands", {}).items())) or "none"
            err = f"; last error: {c['last_error'][:60]}" if c.get("last_error") else ""
            unchanged = f" (+{c['unchanged']} unchanged)" if c.get("unchanged") else ""
            lines.append(
                f"{gw}/{name}: received {c.get('received', 0)}, normalized {c.get('normalized', 0)}"
                f"{unchanged}, rejected {rejected}, failures {failures}, reconnects {c.get('reconnects', 0)}, restarts "
                f"{c.get('restarts', 0)}, commands: {commands}{err}"
            )
        return lines

    HEADER = (
        "FLEET",
        "ROBOT",
        "PROTOCOL",
        "PRESENCE",
        "STATE",
        "X [m]",
        "Y [m]",
        "θ [deg]",
        "BATTERY",
        "TASK",
        "AGE [s]",
    )
    """The columns of :meth:`rows`."""

    def rows(self) -> list[tuple[str, ...]]:
        """One row of display text per robot (columns :attr:`HEADER`), sorted by fleet and id."""
        rows: list[tuple[str, ...]] = []
        now = time.monotonic()
        for key in sorted(set(self.states) | set(self.presence) | self.alive):
            s = self.states.get(key)
            p = self.presence.get(key)
            pose = s.pose if s else None
            batt = s.battery.percent if s and s.battery and s.battery.percent is not None else None
            online = key in self.alive or (p is not None and p.status.value == "online" and not self.alive)
            rows.append(
                (
                    key[0],
                    key[1],
                    (p.protocol if p else None) or "-",
                    "online" if online else "offline",
                    s.operational_state.value if s else "-",
                    f"{pose.x:8.2f}" if pose else "-",
                    f"{pose.y:8.2f}" if pose else "-",
                    f"{math.degrees(pose.theta):7.1f}" if pose else "-",
                    f"{batt:5.1f}%" if batt is not None else "-",
                    (s.task_id if s else None) or "-",
                    f"{now - self.updated[key]:.1f}" if key in self.updated else "-",
                )
            )
        return rows

    def render(self) -> str:
        """The table as text, robots sorted by fleet and id, then the gateways' counters."""
        header = self.HEADER
        rows = self.rows()
        widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
        lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
        lines.append(f"{len(rows)} robots, {sum(1 for r in rows if r[3] == 'online')} online")
        stats = self.render_stats()
        if stats:
            lines += ["", *stats]
        return "\n".join(lines)


async def watch(
    bus_config: BusConfig,
    keyexpr: str = keys.ALL_STATES,
    *,
    once: bool = False,
    interval: float = 1.0,
    duration: float | None = None,
    out: TextIO = sys.stdout,
) -> int:
    """Follow the robots on the bus and redraw the table every ``interval`` seconds."""
    import logging

    table = RobotTable()
    bad = RateLimitedLog(logging.getLogger(__name__), 30.0)

    def state(msg: Message) -> None:
        try:
            table.on_state(msg.model(RobotState))
        except ValueError as exc:
            bad.warning("state", "undecodable state at %s: %s", msg.key, exc)

    def presence(msg: Message) -> None:
        try:
            table.on_presence(msg.model(Presence))
        except ValueError as exc:
            bad.warning("presence", "undecodable presence at %s: %s", msg.key, exc)

    async with Bus(bus_config) as bus:
        bus.subscribe(keyexpr, state)
        bus.subscribe(keys.ALL_PRESENCE, presence)
        bus.watch_liveliness(keys.ALL_ROBOTS, table.on_alive)
        for msg in await bus.get(keyexpr, timeout=2.0):
            state(msg)
        for msg in await bus.get(keys.ALL_PRESENCE, timeout=2.0):
            presence(msg)

        async def poll_stats() -> None:
            try:
                for msg in await bus.get(keys.ALL_STATS, timeout=1.0):
                    doc = msg.json()
                    if not isinstance(doc, dict) or not table.on_stats(doc):
                        bad.warning("stats", "ignoring stats at %.200s that do not render", msg.key)
            except Exception as exc:  # a gateway that answers badly must not stop the view
                bad.warning("stats", "stats query failed: %s", exc)

        await poll_stats()
        await asyncio.sleep(0.2)
        if once:
            print(table.render(), file=out)
            return 0
        started = time.monotonic()
        tty: Any = out.isatty()
        try:
            while duration is None or time.monotonic() - started < duration:
                text = table.render()
                print(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"), file=out, flush=True)
                await asyncio.sleep(interval)
                await poll_stats()
        except asyncio.CancelledError:
            pass
    return 0
