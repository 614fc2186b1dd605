"""The REST connector: robots polled over HTTP, commands sent as requests, states optionally pushed."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from fleetmesh.connectors.rest.client import RobotClient
from fleetmesh.connectors.rest.commands import CommandRunner
from fleetmesh.connectors.rest.config import OAuth2Auth, RestConfig, RobotTarget
from fleetmesh.connectors.rest.link import HttpPool, PollStats, RobotLink
from fleetmesh.connectors.rest.maps import MapWatcher
from fleetmesh.connectors.rest.poller import CompiledEndpoint, EndpointPoller
from fleetmesh.connectors.rest.push import PushReceiver, push_server
from fleetmesh.connectors.rest.tokens import TokenAuth
from fleetmesh.gateway.sdk import (
    Connector,
    ConnectorContext,
    GridDecoder,
    HttpServer,
    Poller,
    RobotHandle,
)
from fleetmesh.schemas import Command, CommandReply

__all__ = ["RestConnector", "default_workers"]


def default_workers(polls: int) -> int:
    """Threads for ``polls`` concurrent pollers: enough to hide latency, few enough not to fight over the GIL."""
    return max(4, min(32, polls))


class RestConnector(Connector[RestConfig]):
    """Polls each robot's endpoints on their periods, maps them into RobotState and Telemetry,
    sends commands as configured requests and, with ``push``, accepts states robots POST."""

    type_name = "rest"
    protocol = "rest"
    Config = RestConfig

    def __init__(self, config: RestConfig):
        super().__init__(config)
        self.endpoints = [CompiledEndpoint(e) for e in config.endpoints]
        self.runner = CommandRunner(config.commands)
        self.links: dict[str, RobotLink] = {}
        self._shared_tokens: dict[int, TokenAuth] = {}
        """Fetched tokens by the id of their auth settings, where robots share a token endpoint."""
        self.stats = PollStats()
        self.pool: HttpPool | None = None
        self.push_server: HttpServer | None = None
        self.map_decoder = GridDecoder(config.map) if config.map is not None else None
        self.maps: dict[str, MapWatcher] = {}
        """Each robot's map watcher (with a ``map`` section)."""
        self.poller = Poller()
        """Runs every robot's endpoints (a new one each run)."""

    @property
    def push_port(self) -> int | None:
        """The port the push endpoint listens on, once it does."""
        return self.push_server.port if self.push_server is not None and self.push_server.listening else None

    async def run(self, context: ConnectorContext) -> None:
        cfg = self.config
        polls = len(cfg.targets) * len(self.endpoints)
        self.pool = HttpPool(cfg.workers or default_workers(polls), self.name)
        self.links = {}
        self._shared_tokens = {}
        try:
            for target in cfg.targets:
                self._link(context, target)
            if cfg.push is not None:
                await self._start_push(context)
            self.poller = Poller()
            async with asyncio.TaskGroup() as tg:
                links = list(self.links.values())
                for i, link in enumerate(links):
                    observer = self._watch_map(tg, link)
                    for j, ep in enumerate(self.endpoints):
                        # the first endpoint added for a robot is its probe while it is down
                        poller = EndpointPoller(
                            link,
                            ep,
                            observer if j == self._map_endpoint else None,
                            offset=ep.config.period * i / len(links),
                        )
                        self.poller.add(poller.target)
                tg.create_task(self.poller.run(), name="rest poller")
                if cfg.push is not None and (not self.endpoints or not links):
                    tg.create_task(self._watch_pushes(cfg.push.stale_after), name="rest push watchdog")
        finally:
            await self._shutdown()

    @property
    def _map_endpoint(self) -> int:
        cfg = self.config
        if cfg.map is None:
            return -1
        return cfg.map.endpoint_index([e.label for e in cfg.endpoints], [str(e.path.source) for e in cfg.endpoints])

    def _watch_map(self, tg: asyncio.TaskGroup, link: RobotLink) -> Callable[[Any], None] | None:
        """Start ``link``'s map watcher (with a ``map`` section); returns what the status poller feeds it."""
        if self.config.map is None or self.map_decoder is None:
            return None
        watcher = self.maps[link.handle.robot_id] = MapWatcher(link, self.config.map, self.map_decoder)
        tg.create_task(watcher.run(), name=f"rest {link.handle.robot_id} map")
        return watcher.observe

    def _link(self, context: ConnectorContext, target: RobotTarget) -> RobotLink:
        cfg = self.config
        assert self.pool is not None
        client = None
        if target.base_url is not None:
            client = RobotClient(
                target.base_url,
                auth=target.auth,
                token_auth=self._shared_tokens.get(id(target.auth)),
                headers=cfg.headers,
                timeouts=cfg.timeouts,
                tls=cfg.tls,
                trust_env=cfg.trust_env,
                pool_size=len(self.endpoints) + 2,
                max_response=cfg.max_response,
            )
            if isinstance(target.auth, OAuth2Auth) and target.auth.token_url.startswith(("http://", "https://")):
                # one token endpoint for every robot of these credentials: one token, not one per robot
                assert isinstance(client.session.auth, TokenAuth)
                self._shared_tokens.setdefault(id(target.auth), client.session.auth)
        link = RobotLink(
            context.robot(target.id),
            target,
            client,
            self.pool,
            cfg.backoff,
            cfg.offline_after,
            cfg.timeouts.overall,
            self.stats,
        )
        self.links[target.id] = link
        return link

    async def _start_push(self, context: ConnectorContext) -> None:
        push = self.config.push
        assert push is not None

        def pushed(handle: RobotHandle) -> None:
            link = self.links.get(handle.robot_id)
            if link is None:
                target = RobotTarget(handle.robot_id, 0, None, {"robot_id": handle.robot_id, "fleet": handle.fleet})
                link = self._link(context, target)
            link.last_push = time.monotonic()

        receiver = PushReceiver(push, context, set(self.links), pushed)
        self.push_server = push_server(push, receiver, self.name)
        port = await self.push_server.start()
        context.log.info(
            "push endpoint on %s://%s:%d%s", "https" if push.tls else "http", push.host, port, receiver.prefix or "/"
        )

    async def _watch_pushes(self, stale_after: float) -> None:
        while True:
            await asyncio.sleep(stale_after)
            now = time.monotonic()
            for link in list(self.links.values()):
                last = link.last_push
                if last is None or now - last > stale_after:
                    silent = "never pushed" if last is None else f"no push for {now - last:.0f} s"
                    link.handle.failure(silent, "stale")

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        return await self.runner.run(robot, self.links.get(robot.robot_id), command)

    async def _shutdown(self) -> None:
        if self.push_server is not None:
            await self.push_server.close()
            self.push_server = None
        for link in self.links.values():
            link.close()
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    async def close(self) -> None:
        await self._shutdown()
