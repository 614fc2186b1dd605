"""A command's text can never end its line early: a line break or the profile's own terminator inside a value
(a goal name, a custom param) would make the robot read a second command of the sender's choosing."""

from __future__ import annotations

import asyncio

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, MoveToGoal
from fleetmesh.schemas.models import Custom

pytestmark = pytest.mark.timeout(60)


class Recorder:
    """A robot on a real socket that answers nothing and keeps every byte it is sent."""

    def __init__(self) -> None:
        self.received = bytearray()
        self.server: asyncio.Server | None = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while data := await reader.read(4096):
            self.received += data
        writer.close()

    async def __aenter__(self) -> Recorder:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self.server is not None
        self.server.close()

    @property
    def port(self) -> int:
        assert self.server is not None
        return int(self.server.sockets[0].getsockname()[1])


def config(port: int) -> str:
    return f"""
        gateway: {{id: gw-lines, command_timeout: 5}}
        connectors:
          - type: tcp
            fleet: semi
            robots: [{{id: r1, host: 127.0.0.1, port: {port}}}]
            framing: {{type: lines, terminator: ";"}}
            commands:
              move_to_goal: {{send: "goto ${{goal}}"}}
              custom: {{send: "say ${{text}}"}}
    """


async def test_no_command_value_can_end_the_line_and_start_another() -> None:
    async with Recorder() as robot, running_gateway(config(robot.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        handle = await wait_until(lambda: gw.contexts["tcp"].robots.get(("semi", "r1")), message="r1")
        await wait_until(lambda: handle.online, message="r1 online")
        for name, action in {
            "terminator": MoveToGoal(goal="A;shutdown"),
            "newline": MoveToGoal(goal="A\nshutdown"),
            "carriage return": Custom(name="custom", params={"text": "hi\rshutdown"}),
        }.items():
            r = await client.send("semi", "r1", action)
            assert r.status is CommandStatus.REJECTED, (name, r)
            assert r.message == "the command line would contain a line break or the terminator", (name, r.message)
        ok = await client.send("semi", "r1", MoveToGoal(goal="B"))
        assert ok.status is CommandStatus.SUCCEEDED, ok.message
        await wait_until(lambda: robot.received.endswith(b";"), message="the goto line")
        assert bytes(robot.received) == b"goto B;"
