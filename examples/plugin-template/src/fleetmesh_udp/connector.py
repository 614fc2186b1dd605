"""Robots that send their state as one JSON document per UDP datagram."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Literal

from pydantic import Field

from fleetmesh.gateway.sdk import (
    Connector,
    ConnectorConfig,
    ConnectorContext,
    FieldSpec,
    MappingError,
    RobotRefused,
    StateMapping,
    StateNormalizer,
    compile_mapping,
)


class UdpJsonConfig(ConnectorConfig):
    """Where to listen and how to read the datagrams."""

    type: Literal["udpjson"] = "udpjson"
    bind: str = Field("127.0.0.1", description="Address to listen on.")
    port: int = Field(..., ge=1, le=65535, description="UDP port to listen on.")
    robot_id: FieldSpec = Field(..., description="Where the robot id is in the document.")
    state: StateMapping = Field(..., description="Mapping from the document to RobotState.")
    silence: float = Field(5.0, gt=0, description="Seconds without a datagram before a robot is offline.")


class UdpJsonConnector(Connector[UdpJsonConfig]):
    """Listens for datagrams; a robot silent for ``silence`` seconds goes offline."""

    type_name = "udpjson"
    protocol = "udp"
    Config = UdpJsonConfig

    def __init__(self, config: UdpJsonConfig):
        super().__init__(config)
        self.state = StateNormalizer(config.state)
        self.robot_id = compile_mapping({"id": config.robot_id})
        self.last_seen: dict[str, float] = {}

    async def run(self, context: ConnectorContext) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[bytes] = asyncio.Queue(10_000)

        class Protocol(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: object) -> None:
                if not queue.full():
                    queue.put_nowait(data)
                else:
                    context.counters.reject("queue_full")

        transport, _ = await loop.create_datagram_endpoint(Protocol, local_addr=(self.config.bind, self.config.port))
        try:
            while True:
                try:
                    async with asyncio.timeout(1.0):
                        data = await queue.get()
                except TimeoutError:
                    self._expire(context)
                    continue
                self._handle(context, data)
                self._expire(context)
        finally:
            transport.close()

    def _handle(self, context: ConnectorContext, data: bytes) -> None:
        try:
            doc = json.loads(data)
            rid = str(self.robot_id(doc)["id"])
        except (ValueError, MappingError, KeyError) as exc:
            context.counters.reject("bad_datagram")
            context.ratelog.warning("bad_datagram", "unusable datagram: %s", exc)
            return
        try:
            robot = context.robot(rid)
        except RobotRefused:  # an id like 'a/b', or one past max_robots: counted and logged there
            return
        if robot.ingest(doc, state=self.state):
            self.last_seen[rid] = time.monotonic()

    def _expire(self, context: ConnectorContext) -> None:
        now = time.monotonic()
        for rid, seen in list(self.last_seen.items()):
            if now - seen > self.config.silence:
                context.robot(rid).set_offline(f"no datagram for {self.config.silence:.0f} s")
                del self.last_seen[rid]
