"""The ``type: ros2`` connector: ROS 2 robots read and commanded over Zenoh, without a ROS install."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

from fleetmesh.connectors.ros2.config import Ros2Config
from fleetmesh.connectors.ros2.graph import Graph
from fleetmesh.connectors.ros2.link import RosLink
from fleetmesh.connectors.ros2.robot import Ros2Robot
from fleetmesh.connectors.ros2.types import TypeRegistry
from fleetmesh.gateway.sdk import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus

__all__ = ["Ros2Connector"]


class Ros2Connector(Connector[Ros2Config]):
    """Opens a Zenoh session towards the robots, follows the rmw_zenoh graph, and serves every robot."""

    type_name = "ros2"
    protocol = "ros2"
    Config = Ros2Config

    def __init__(self, config: Ros2Config):
        super().__init__(config)
        self.types = TypeRegistry(config.distro, config.definitions())
        self.link: RosLink | None = None
        self.graph: Graph | None = None
        self.robots: dict[RobotHandle, Ros2Robot] = {}

    async def run(self, context: ConnectorContext) -> None:
        cfg = self.config
        self.link = link = await RosLink(cfg.zenoh).open()
        encoder = ThreadPoolExecutor(1, thread_name_prefix=f"fleetmesh-{self.name}-maps")
        try:
            settings = [cfg.settings(r) for r in cfg.robots]
            if any(s.transport == "rmw_zenoh" for s in settings):
                self.graph = Graph(
                    cfg.domain_id,
                    lambda key: context.reject("liveliness", f"not an rmw_zenoh liveliness token: {key[:200]!r}"),
                )
            self.robots = {}
            for s in settings:
                robot = Ros2Robot(
                    s,
                    context,
                    link,
                    self.types,
                    domain_id=cfg.domain_id,
                    max_payload=cfg.max_payload,
                    graph=self.graph,
                    encoder=encoder,
                )
                self.robots[robot.handle] = robot
            if self.graph is not None:
                self.graph.watch(link)
            for robot in self.robots.values():
                robot.start()
                context.log.info("%s: serving %s", self.name, robot.info())
            await self._watch_stale()
        finally:
            self.link = None
            await link.close()
            encoder.shutdown(wait=False, cancel_futures=True)

    async def _watch_stale(self) -> None:
        stale = [r.cfg.stale_after for r in self.robots.values() if r.cfg.presence == "messages" and r.cfg.stale_after]
        period = min([0.5, *[s / 4 for s in stale]])
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            for robot in self.robots.values():
                robot.check_stale(now)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        target = self.robots.get(robot)
        if target is None or self.link is None:
            return reply(command, CommandStatus.UNREACHABLE, "the Zenoh session towards the robots is down")
        return await target.handle_command(command)

    async def close(self) -> None:
        if self.link is not None:
            await self.link.close()
