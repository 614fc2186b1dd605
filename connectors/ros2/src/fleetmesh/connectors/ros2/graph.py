"""The ROS graph of an rmw_zenoh network, from its liveliness tokens.

Each rmw_zenoh node holds an ``NN`` token and each endpoint an ``MP``/``MS``/
``SS``/``SC`` token while it exists; a node that stops (or whose session
dies) loses them at once. The graph keeps which nodes each namespace has
(robot presence) and the type hash each endpoint advertises (so commands use
the robot's exact keys).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from typing import TypeVar

from fleetmesh.connectors.ros2.link import RosLink
from fleetmesh.connectors.ros2.wire import ADMIN_SPACE, Entity, parse_token

__all__ = ["Graph", "NodesListener"]

_K = TypeVar("_K")
_V = TypeVar("_V")

NodesListener = Callable[[str, bool, frozenset[str]], None]
"""``(node name, appeared, nodes now in the namespace)``, called when a node of a watched namespace comes
or goes."""


class Graph:
    """Nodes per namespace and advertised endpoint hashes of one ROS domain."""

    def __init__(self, domain_id: int, on_reject: Callable[[str], None] | None = None):
        self.domain_id = domain_id
        self.on_reject = on_reject
        self.nodes: dict[str, dict[str, Entity]] = defaultdict(dict)
        self.hashes: dict[tuple[str, str, str], dict[str, str]] = defaultdict(dict)
        self.listeners: dict[str, list[NodesListener]] = defaultdict(list)
        self._sub: object | None = None

    def watch(self, link: RosLink) -> None:
        """Follow the domain's tokens (those already there first)."""
        self._sub = link.watch_liveliness(f"{ADMIN_SPACE}/{self.domain_id}/**", self._on_token)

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
        entity = parse_token(key)
        if entity is None or entity.domain_id != self.domain_id:
            if self.on_reject is not None:  # another rmw_zenoh version's layout, or garbage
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
