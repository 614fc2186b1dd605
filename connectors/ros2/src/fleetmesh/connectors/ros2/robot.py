"""One ROS 2 robot: its subscriptions, its presence, and the commands it takes."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Any

from fleetmesh.connectors.ros2.commands import RobotCommands
from fleetmesh.connectors.ros2.config import MapConfig, RobotConfig, TopicConfig
from fleetmesh.connectors.ros2.endpoints import Endpoints
from fleetmesh.connectors.ros2.graph import Graph
from fleetmesh.connectors.ros2.inbound import GRID, GRID_UPDATE, MapRoute, TopicRoute
from fleetmesh.connectors.ros2.link import RosLink
from fleetmesh.connectors.ros2.profile import nav2_topics
from fleetmesh.connectors.ros2.types import TypeRegistry
from fleetmesh.gateway.sdk import ConnectorContext, RobotHandle
from fleetmesh.schemas import Command, CommandReply

__all__ = ["Ros2Robot"]


def _topics(cfg: RobotConfig) -> list[TopicConfig]:
    """The profile's topics with the robot's own (a robot's entry for the same topic replaces the profile's)."""
    own = list(cfg.topics or [])
    names = {t.topic for t in own}
    base = nav2_topics(cfg.nav2) if cfg.profile == "nav2" and cfg.nav2 is not None else []
    return [t for t in base if t.topic not in names] + own


def _map(cfg: RobotConfig) -> MapConfig | None:
    if cfg.map is not None:
        return cfg.map
    return cfg.nav2.map if cfg.profile == "nav2" and cfg.nav2 is not None else None


class Ros2Robot:
    """A robot's routes on the ROS side and its handle on the bus."""

    def __init__(
        self,
        cfg: RobotConfig,
        context: ConnectorContext,
        link: RosLink,
        types: TypeRegistry,
        *,
        domain_id: int,
        max_payload: int,
        graph: Graph | None,
        encoder: Executor,
    ):
        self.cfg = cfg
        self.handle: RobotHandle = context.robot(cfg.id)
        self.handle.vars.update(namespace=cfg.namespace)
        assert cfg.transport is not None
        self.endpoints = Endpoints(
            link,
            types,
            transport=cfg.transport,
            namespace=cfg.namespace,
            domain_id=domain_id,
            bridge_prefix=cfg.bridge_prefix,
            graph=graph,
            max_payload=max_payload,
        )
        self.last_seen = time.monotonic()
        self.topic_configs = _topics(cfg)
        self.topics = [
            TopicRoute(t, self.handle, types, max_payload=max_payload, seen=self._seen) for t in self.topic_configs
        ]
        map_cfg = _map(cfg)
        self.map = (
            MapRoute(map_cfg, self.handle, types, self._seen, max_payload=max_payload, encoder=encoder)
            if map_cfg is not None
            else None
        )
        self.commands = RobotCommands(cfg, self.handle, self.endpoints)
        self.graph = graph

    def _seen(self) -> None:
        self.last_seen = time.monotonic()

    def start(self) -> None:
        """Subscribe everything and follow the robot's presence."""
        ep = self.endpoints
        for route, cfg in zip(self.topics, self.topic_configs, strict=True):
            ep.link.subscribe(
                ep.key(cfg.topic, cfg.type, subscribe=True),
                route.handle,
                transient_local=cfg.transient_local,
                on_overflow=self._overflow(cfg.topic),
            )
        if self.map is not None:
            topic = self.map.cfg.topic
            ep.link.subscribe(
                ep.key(topic, GRID, subscribe=True),
                self.map.handle_map,
                transient_local=True,
                on_overflow=self._overflow(topic),
            )
            if updates := self.map.cfg.updates:
                ep.link.subscribe(
                    ep.key(updates, GRID_UPDATE, subscribe=True),
                    self.map.handle_update,
                    on_overflow=self._overflow(updates),
                )
        self.commands.start()
        if self.cfg.presence == "liveliness" and self.graph is not None:
            self.graph.listen(self.cfg.namespace, self._on_nodes)
            self._on_nodes("", False, self.graph.node_names(self.cfg.namespace), initial=True)

    def _overflow(self, topic: str) -> Callable[[int], None]:
        def dropped(n: int) -> None:
            self.handle.reject("overflow", f"{topic}: {n} samples dropped, more than the gateway could take", n=n)

        return dropped

    def _on_nodes(self, node: str, appeared: bool, nodes: frozenset[str], *, initial: bool = False) -> None:
        wanted = set(self.cfg.presence_nodes) if self.cfg.presence_nodes else None
        alive = nodes & wanted if wanted is not None else nodes
        if wanted is not None and node and node not in wanted:
            return
        if alive:
            self.handle.set_online(f"node {node} is up" if node else f"nodes {', '.join(sorted(alive))} up")
        elif not initial:
            self.handle.set_offline(f"node {node} is gone from {self.cfg.namespace}")

    def check_stale(self, now: float) -> None:
        """With message presence: offline once no message came for ``stale_after`` seconds."""
        stale = self.cfg.stale_after
        if (
            self.cfg.presence == "messages"
            and stale is not None
            and self.handle.online
            and now - self.last_seen > stale
        ):
            self.handle.set_offline(f"no message for {now - self.last_seen:.1f} s")

    async def handle_command(self, command: Command) -> CommandReply:
        """Carry out one command."""
        return await self.commands.handle(command)

    def info(self) -> dict[str, Any]:
        """A summary for logs."""
        return {
            "id": self.cfg.id,
            "namespace": self.cfg.namespace,
            "transport": self.cfg.transport,
            "topics": [t.topic for t in self.topics],
        }
