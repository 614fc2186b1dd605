"""Fuzzing the tcp connector's inbound path (hypothesis): lines and binary frames over a real socket.

The gateway runs in a thread (hypothesis drives examples synchronously) and dials a robot played by
the test on a real loopback socket. Each example writes arbitrary bytes (lines with the ARCL example's
keys and huge or odd numbers, bytes that are no text, overlong lines; frames of any size and content)
and then a sync line or frame; once the sync is on the bus, nothing may have escaped: the connection
is the first one still (no session ended on an exception), the connector never restarted, and what
reached the bus validates against our schema. ``FLEETMESH_FUZZ=slow`` (or ``--hypothesis-profile=slow``): 10,000 examples each.
"""

from __future__ import annotations

import asyncio
import copy
import struct
from collections.abc import Iterator
from typing import Any

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from fleetmesh.gateway.testing import GatewayThread, LoopThread, Published, wait_until

from .conftest import arcl_connector

pytestmark = pytest.mark.timeout(1800)  # the slow profile runs 10,000 examples

MAX_LINE = 512


class Robot:
    """The robot's side of one real socket, on the gateway thread's loop, and the bus as the gateway fills it."""

    def __init__(self, thread: LoopThread):
        self.thread = thread
        self.connections = 0
        self.writer: asyncio.StreamWriter | None = None
        self.port = 0
        self.sync = -1
        self.gw: Any = None
        self.published: Published | None = None
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writer = writer
        await reader.read()

    def on_publish(self, key: str, model: Any, data: bytes) -> None:
        if key.endswith("/telemetry/sync"):
            self.sync = int(model.readings[0].value)

    def send(self, data: bytes, sync: int) -> None:
        async def write() -> None:
            await wait_until(lambda: self.writer is not None, message="the gateway connected")
            assert self.writer is not None
            self.writer.write(data)
            await self.writer.drain()
            await wait_until(lambda: self.sync == sync, interval=0.001, message=f"sync {sync}")

        self.thread.run(write())


def line_block(port: int) -> dict[str, Any]:
    block = arcl_connector(port, framing={"terminator": "\r\n", "max_length": MAX_LINE}, poll=[])
    block["session"] = {"timeout": 5, "keepalive": {"tcp": False}}
    block["patterns"] = [
        *copy.deepcopy(block["patterns"]),
        {"match": r"^SYNC (?P<n>\d+)$", "telemetry": {"sync": {"n": {"path": "n", "type": "int"}}}},
    ]
    return block


FRAME = struct.Struct("<iihBB2x8sI")  # x mm, y mm, heading centideg, charge %, mode, pad, task, seq


def frame_block(port: int) -> dict[str, Any]:
    fields = [
        {"name": "x", "format": "i"},
        {"name": "y", "format": "i"},
        {"name": "heading", "format": "h"},
        {"name": "soc", "format": "B"},
        {"name": "mode", "format": "B"},
        {"format": "2x"},
        {"name": "task", "format": "8s"},
        {"name": "seq", "format": "I"},
    ]
    return {
        "type": "tcp",
        "name": "arcl",
        "fleet": "arcl",
        "offline_after": 2,
        "backoff": {"initial": 0.1, "maximum": 0.5},
        "robots": [{"id": "ld-1", "host": "127.0.0.1", "port": port}],
        "framing": {"type": "binary", "header": "!H", "max_length": 64, "byte_order": "<", "fields": fields},
        "frames": {
            "state": {
                "pose.x": {"path": "x", "unit": "mm"},
                "pose.y": {"path": "y", "unit": "mm"},
                "pose.theta": {"path": "heading", "unit": "centideg"},
                "battery.percent": {"path": "soc", "unit": "percent"},
                "operational_state": {"path": "mode", "map": {0: "idle", 1: "moving"}, "default": "unknown"},
                "task_id": {"path": "task", "optional": True},
            },
            "telemetry": {"sync": {"n": {"path": "seq"}}},
        },
    }


def harness(block_for: Any) -> Iterator[Robot]:
    """The robot on a loop of its own, the gateway (dialing it) on another."""
    with LoopThread() as robot_loop:
        robot = Robot(robot_loop)
        robot_loop.run(robot.start())
        text = yaml.safe_dump(
            {"gateway": {"id": "fuzz-tcp", "log_interval": 3600}, "connectors": [block_for(robot.port)]},
            sort_keys=False,
        )
        gt = GatewayThread(text)
        try:
            robot.gw = gt.gateway
            robot.published = Published(gt.gateway, "arcl")
            gt.gateway.contexts["arcl"].on_publish.append(robot.on_publish)
            yield robot
        finally:
            gt.close()


@pytest.fixture(scope="module")
def lines() -> Iterator[Robot]:
    yield from harness(line_block)


@pytest.fixture(scope="module")
def frames() -> Iterator[Robot]:
    yield from harness(frame_block)


def assert_nothing_escaped(robot: Robot) -> None:
    counters = robot.gw.stats.connector("arcl")
    assert robot.connections == 1, counters.last_error
    assert counters.restarts == 0
    assert counters.rejected["internal"] == 0
    assert robot.published is not None
    robot.published.assert_valid()


ARCL_KEYS = [
    "Status",
    "StateOfCharge",
    "Location",
    "LocalizationScore",
    "Temperature",
    "DockingState",
    "EStop pressed",
    "Arrived at",
    "Going to",
    "Docked",
    "CommandError",
]
numbers = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "1e999", "1e308", "-0"]),
    st.integers().map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    st.integers(300, 5000).map(lambda n: "9" * n),
    st.text("0123456789.-eE", max_size=30),
)
arcl_lines = st.builds(
    lambda k, parts: f"{k}: {' '.join(parts)}",
    st.sampled_from(ARCL_KEYS),
    st.lists(numbers | st.text(max_size=10), max_size=4),
)
digits = st.one_of(
    st.integers(-(10**6), 10**6).map(str),
    st.integers(300, 2000).map(lambda n: "9" * n),
    st.builds(lambda a, b: f"{a}.{b}", st.integers(0, 10**4), st.integers(0, 10**4)),
)
arcl_values = st.one_of(  # what the example's patterns take, with numbers past any float
    st.builds(lambda x, y, t: f"Location: {x} {y} {t}", digits, digits, digits),
    st.builds(lambda d: f"StateOfCharge: {d}", digits),
    st.builds(lambda d: f"Temperature: {d}", digits),
    st.builds(lambda d: f"LocalizationScore: {d}", st.text("0123456789.", min_size=1, max_size=400)),
    st.builds(lambda t: f"Status: {t}", st.sampled_from(["Going to x", "Docked", "Idle", "EStop pressed", "Nope"])),
)
chunks = st.lists(
    st.one_of(
        arcl_values.map(lambda s: s.encode() + b"\r\n"),
        arcl_lines.map(lambda s: s.encode("utf-8", "surrogatepass") + b"\r\n"),
        st.binary(max_size=200),
        st.text(max_size=100).map(lambda s: s.encode("utf-8", "surrogatepass")),
        st.integers(MAX_LINE - 2, MAX_LINE * 3).map(lambda n: b"L" * n + b"\r\n"),
        st.sampled_from([b"\r", b"\n", b"\r\n\r\n", b"\x00" * 10, b"\xff\xfe\r\n", b"Status: \xe9\r\n"]),
    ),
    max_size=8,
).map(b"".join)

_seq = iter(range(1, 10**9))


@given(data=chunks)
def test_fuzzed_lines_never_escape_the_connector(lines: Robot, data: bytes) -> None:
    n = next(_seq)
    lines.send(data + b"\r\nSYNC %d\r\n" % n, n)
    assert_nothing_escaped(lines)


def _frame(size: int, body: bytes) -> bytes:
    return struct.pack("!H", size) + body[:size].ljust(size, b"\0")


frame_bodies = st.one_of(
    st.builds(
        FRAME.pack,
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**31), 2**31 - 1),
        st.integers(-(2**15), 2**15 - 1),
        st.integers(0, 255),
        st.integers(0, 255),
        st.binary(max_size=8),
        st.integers(2**31, 2**32 - 1),
    ),
    st.binary(min_size=FRAME.size, max_size=FRAME.size).filter(lambda b: b[-1] & 0x80),
)
frame_streams = st.lists(
    st.one_of(
        frame_bodies.map(lambda b: _frame(FRAME.size, b)),
        st.builds(_frame, st.integers(0, 64).filter(lambda n: n != FRAME.size), st.binary(max_size=64)),
    ),
    max_size=8,
).map(b"".join)


@given(data=frame_streams)
def test_fuzzed_frames_never_escape_the_connector(frames: Robot, data: bytes) -> None:
    n = next(_seq)  # below 2**31: the fuzzed frames' seq values are all above it
    sync = FRAME.pack(0, 0, 0, 50, 0, b"sync", n)
    frames.send(data + _frame(FRAME.size, sync), n)
    assert_nothing_escaped(frames)
