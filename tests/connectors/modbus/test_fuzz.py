"""Fuzzing the modbus connector's inbound path (hypothesis): random register contents from a real server.

A real pymodbus server holds the words each example chooses (every type of the codec: int16 to
uint64, float32 and float64 in both word orders (NaN, Infinity, subnormals), strings of any bytes,
bits and masks); the gateway, in a thread of its own (hypothesis drives examples synchronously),
polls it back to back. After two more polls with the example's words: the connector never restarted,
the device is still polled, nothing was counted as the connector's own failure, and every state and
telemetry message on the bus validates against our schema. ``FLEETMESH_FUZZ=slow`` (or ``--hypothesis-profile=slow``): 10,000.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleetmesh.gateway.testing import GatewayThread, LoopThread, Published, free_port, wait_until

from .conftest import RegisterServer

pytestmark = pytest.mark.timeout(1800)  # the slow profile runs 10,000 examples

WORDS = 32
PROFILE = """
description: every codec type, for fuzzing
byte_order: big
word_order: big
registers:
  x:        {table: holding_registers, address: 0, type: int32}
  y:        {table: holding_registers, address: 2, type: float32}
  heading:  {table: holding_registers, address: 4, type: int16}
  battery:  {table: holding_registers, address: 5, type: uint16}
  state:    {table: holding_registers, address: 6, type: uint16}
  speed:    {table: holding_registers, address: 7, type: float64}
  charging: {table: holding_registers, address: 11, bit: 0}
  mode:     {table: holding_registers, address: 11, type: uint16, mask: 0x0F00}
  voltage:  {table: holding_registers, address: 12, type: float32, word_order: little}
  odometer: {table: holding_registers, address: 14, type: uint64}
  name:     {table: holding_registers, address: 18, type: string, length: 12}
  delta:    {table: holding_registers, address: 24, type: int64, word_order: little}
  temp:     {table: holding_registers, address: 28, type: float64, byte_order: little}
state:
  pose.x: {path: x, unit: mm}
  pose.y: {path: y, unit: mm}
  pose.theta: {path: heading, unit: centideg}
  velocity.linear: {path: speed, unit: mm/s}
  battery.percent: {path: battery, unit: permille}
  battery.charging: {path: charging}
  battery.voltage: {path: voltage}
  operational_state: {path: state, map: {0: idle, 1: moving}, default: unknown}
  extra.mode: {path: mode}
  extra.name: {path: name}
telemetry:
  drive:
    odometer: {path: odometer, unit: mm}
    delta: {path: delta}
    temperature: {path: temp}
"""


class Harness:
    def __init__(self, server: RegisterServer, gt: GatewayThread):
        self.server = server
        self.gt = gt
        self.gw = gt.gateway
        self.connector: Any = self.gw.contexts["modbus"].connector
        self.published = Published(self.gw, "modbus")

    def device(self) -> Any:
        return self.connector.devices.get(("fz", "agv-1"))

    def polled(self, words: list[int]) -> None:
        """Let the server hold ``words``, and wait until two polls read them (the first may have been on its way)."""
        assert self.server.server is not None
        _start, _n, registers, _flags = self.server.server.context.devices[1].block["h"]  # type: ignore[union-attr]
        registers[: len(words)] = words
        polls = self.device().polls
        self.gt.call(wait_until(lambda: self.device().polls >= polls + 2, interval=0.001, message="two polls"))


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Harness]:
    profile = Path(tmp_path_factory.mktemp("fuzz")) / "fuzz.yaml"
    profile.write_text(PROFILE)
    port = free_port()
    config = f"""
gateway: {{id: fuzz-modbus, log_interval: 3600}}
connectors:
  - type: modbus
    fleet: fz
    period: 0
    timeout: 2
    profiles: {{fz: {profile}}}
    devices: [{{id: agv-1, port: {port}, unit: 1, profile: fz}}]
"""
    with LoopThread() as server_loop:
        server = server_loop.run(RegisterServer(port, [0] * WORDS).start())
        gt = GatewayThread(config)
        try:
            h = Harness(server, gt)
            gt.call(wait_until(lambda: h.device() is not None and h.device().polls > 2, message="polling"))
            yield h
        finally:
            gt.close()
            server_loop.run(server.stop())


word = st.integers(0, 0xFFFF)
specials = st.sampled_from([0x7FC0, 0x7F80, 0xFF80, 0x7FF8, 0x7FF0, 0xFFF0, 0x8000, 0x0001, 0xFFFF, 0x0000])


@given(words=st.lists(word | specials, min_size=WORDS, max_size=WORDS))
def test_fuzzed_registers_reach_the_bus_valid(harness: Harness, words: list[int]) -> None:
    harness.polled(words)
    harness.polled([0] * WORDS)  # back to plain words: a poll still in flight cannot carry this example's
    counters = harness.gw.stats.connector("modbus")
    assert counters.restarts == 0, counters.last_error
    assert counters.rejected["internal"] == 0
    harness.published.assert_valid()
