"""A command's text can never end its line early: a line break or the profile's own terminator inside a value
(a goal name, a custom param) would make the robot read a second command of the sender's choosing."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.tcp.commands import CommandTracker, CompiledCommand
from fleetmesh.connectors.tcp.config import CommandSpec
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.sdk import command_context
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandReply, CommandStatus, MoveToGoal
from fleetmesh.schemas.models import Command, Custom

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


def config(port: int, framing: str = "", goto: str = '{send: "goto ${goal}"}') -> str:
    return f"""
        gateway: {{id: gw-lines, command_timeout: 5}}
        connectors:
          - type: tcp
            fleet: semi
            robots: [{{id: r1, host: 127.0.0.1, port: {port}}}]
            framing: {{type: lines, terminator: ";"{framing}}}
            commands:
              move_to_goal: {goto}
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


async def test_a_command_the_lines_encoding_cannot_write_is_refused_and_takes_over_nothing() -> None:
    goto = '{send: "goto ${goal}", succeeded: "^Arrived", timeout: 1}'
    async with Recorder() as robot:
        text = config(robot.port, framing=", encoding: ascii", goto=goto)
        async with running_gateway(text) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            handle = await wait_until(lambda: gw.contexts["tcp"].robots.get(("semi", "r1")), message="r1")
            await wait_until(lambda: handle.online, message="r1 online")
            first = asyncio.create_task(client.send("semi", "r1", MoveToGoal(goal="A")))
            await wait_until(lambda: robot.received == b"goto A;", message="the first goto")
            r = await client.send("semi", "r1", MoveToGoal(goal="caf\u00e9"))
            assert r.status is CommandStatus.REJECTED
            assert r.message == "the command line is not ascii text (ordinal not in range(128): '\u00e9')"
            waited = await first  # still the outstanding command: not superseded by the refused one
            assert (waited.status, waited.message) == (CommandStatus.TIMEOUT, "no outcome within 1 s")
            assert bytes(robot.received) == b"goto A;"


@given(
    value=st.text(st.characters(codec="utf-8"), max_size=12),
    terminator=st.sampled_from(["\r\n", "\n", ";", "\r"]),
    encoding=st.sampled_from(["utf-8", "ascii", "latin-1"]),
)
@settings(max_examples=300, deadline=None)
def test_any_command_value_is_one_line_in_the_encoding_or_refused(value: str, terminator: str, encoding: str) -> None:
    written: list[bytes] = []

    async def send(line: str) -> None:  # what Session.send writes
        written.append(line.encode(encoding) + terminator.encode(encoding))

    async def run() -> CommandReply:
        compiled = CompiledCommand("move_to_goal", CommandSpec.model_validate("goto ${goal}"), [])
        command = Command(id="c1", robot_id="r1", fleet="semi", action=MoveToGoal(goal=value))
        tracker = CommandTracker(terminator, encoding)
        return await tracker.execute(command, compiled, command_context(command), send)

    result = asyncio.run(run())
    if result.status is CommandStatus.REJECTED:
        assert not written and result.message.startswith("the command line ")
        return
    assert result.status is CommandStatus.SUCCEEDED
    term = terminator.encode(encoding)
    assert written == [f"goto {value}".encode(encoding) + term]
    body = written[0][: -len(term)]
    assert term not in body and b"\n" not in body and b"\r" not in body
