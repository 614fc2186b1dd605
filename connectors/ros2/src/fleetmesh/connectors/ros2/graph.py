"""The ROS graph of an rmw_zenoh network, from its liveliness tokens.

Each rmw_zenoh node holds an ``NN`` token and each endpoint an ``MP``/``MS``/
``SS``/``SC`` token while it exists; a node that stops (or whose session
dies) loses them at once. The graph keeps which nodes each namespace has
(robot presence) and the type hash each endpoint advertises (so commands use
the robot's exact keys). Token events the loop could not take (a flood) are
counted and the graph is read again from the tokens alive then.
"""

from __future__ import annotations

import asyncio
import logging
from collections import defaultdict
from collections.abc import Callable
from typing import TypeVar

from fleetmesh.connectors.ros2.link import RosLink
from fleetmesh.connectors.ros2.wire import ADMIN_SPACE, Entity, parse_token

__all__ = ["Graph", "NodesListener"]

log = logging.getLogger(__name__)

_RESYNC_TIMEOUT = 10.0
"""How long the liveliness query that reads the graph again after an overflow waits for the tokens."""

_K = TypeVar("_K")
_V = TypeVar("_V")

NodesListener = Callable[[str, bool, frozenset[str]], None]
"""``(node name, appeared, nodes now in the namespace)``, called when a node of a watched namespace comes
or goes."""


class Graph:
    """Nodes per namespace and advertised endpoint hashes of one ROS domain."""

    def __init__(
        self,
        domain_id: int,
        on_reject: Callable[[str], None] | None = None,
        on_overflow: Callable[[int], None] | None = None,
    ):
        self.domain_id = domain_id
        self.on_reject = on_reject
        self.on_overflow = on_overflow
        self.nodes: dict[str, dict[str, Entity]] = defaultdict(dict)
        self.hashes: dict[tuple[str, str, str], dict[str, str]] = defaultdict(dict)
        self.listeners: dict[str, list[NodesListener]] = defaultdict(list)
        self._sub: object | None = None
        self._link: RosLink | None = None
        self._touched: set[str] | None = None
        """While the graph is read again: the keys whose events came meanwhile (newer than the reading)."""
        self._resync: asyncio.Task[None] | None = None
        self._lost = False

    @property
    def _keyexpr(self) -> str:
        return f"{ADMIN_SPACE}/{self.domain_id}/**"

    def watch(self, link: RosLink) -> None:
        """Follow the domain's tokens (those already there first)."""
        self._link = link
        self._sub = link.watch_liveliness(self._keyexpr, self._on_token, self._dropped)

    def close(self) -> None:
        """Stop reading the graph again, if it is."""
        if self._resync is not None:
            self._resync.cancel()

    def listen(self, namespace: str, listener: NodesListener) -> None:
        """Be told when nodes of ``namespace`` come and go."""
        self.listeners[namespace].append(listener)

    def node_names(self, namespace: str) -> frozenset[str]:
        """The nodes of ``namespace`` now alive."""
        return frozenset(e.node for e in self.nodes.get(namespace, {}).values())

    def type_hash(self, fqn: str, dds_type: str, kind: str) -> str | None:
        """The hash some live endpoint of that name, type and kind advertises, if any."""
        found = self.hashes.get((fqn, dds_type, kind))
        return next(iter(found.values())) if found else None

    def _on_token(self, event: tuple[str, bool]) -> None:
        key, alive = event
        if self._touched is not None:
            self._touched.add(key)
        self._apply(key, alive, report=True)

    def _dropped(self, n: int) -> None:
        """``n`` token events were dropped: some node may have come or gone unseen; read the graph again."""
        if self.on_overflow is not None:
            self.on_overflow(n)
        self._lost = True
        if self._resync is None:
            self._resync = asyncio.ensure_future(self._read_again())

    async def _read_again(self) -> None:
        """Query the tokens alive and make the graph theirs (as long as events keep being dropped meanwhile);
        a key whose event came during the query keeps what that event said."""
        assert self._link is not None
        try:
            while self._lost:
                self._lost, self._touched = False, set()
                try:
                    alive = await self._link.liveliness_keys(self._keyexpr, _RESYNC_TIMEOUT)
                except Exception as exc:  # the session closing: the next overflow tries again
                    log.warning("reading the ROS graph again failed: %s", exc)
                    return
                touched = self._touched
                known = {k for nodes in self.nodes.values() for k in nodes}
                known.update(k for slot in self.hashes.values() for k in slot)
                for key in known - alive - touched:
                    self._apply(key, False, report=False)
                for key in alive - touched:
                    self._apply(key, True, report=False)
        finally:
            self._touched, self._resync = None, None

    def _apply(self, key: str, alive: bool, *, report: bool) -> None:
        entity = parse_token(key)
        if entity is None or entity.domain_id != self.domain_id:
            if report and self.on_reject is not None:  # another rmw_zenoh version's layout, or garbage
                self.on_reject(key)
            return
        if entity.kind == "NN":
            self._node(key, entity, alive)
        elif entity.name is not None and entity.dds_type is not None and entity.type_hash is not None:
            endpoint = (entity.name, entity.dds_type, entity.kind)
            if alive:
                self.hashes[endpoint][key] = entity.type_hash
            else:
                _discard(self.hashes, endpoint, key)

    def _node(self, key: str, entity: Entity, alive: bool) -> None:
        if alive:
            nodes = self.nodes[entity.namespace]
            if key in nodes:
                return
            nodes[key] = entity
        elif not _discard(self.nodes, entity.namespace, key):
            return
        names = self.node_names(entity.namespace)
        for listener in self.listeners.get(entity.namespace, ()):
            listener(entity.node, alive, names)


def _discard(table: dict[_K, dict[str, _V]], outer: _K, key: str) -> bool:
    """Remove ``table[outer][key]`` (and ``table[outer]`` once empty: tokens of ever new names leave
    nothing behind); whether it was there."""
    inner = table.get(outer)
    if inner is None or inner.pop(key, None) is None:
        return False
    if not inner:
        del table[outer]
    return True
