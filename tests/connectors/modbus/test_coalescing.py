"""Reads are coalesced: one request per block of neighbouring fields, planned once at config load."""

from __future__ import annotations

from typing import Any

import pytest

from fleetmesh.connectors.modbus import Profile
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until

from .conftest import PROFILE


def profile(registers: dict[str, Any], **options: Any) -> Profile:
    return Profile.model_validate(
        {"registers": registers, "telemetry": {"t": {"v": {"path": next(iter(registers))}}}, **options}
    )


def spans(p: Profile) -> list[tuple[str, int, int]]:
    return [(b.table.value, b.address, b.count) for b in p.blocks]


def test_neighbours_merge_and_far_fields_split():
    p = profile(
        {
            "a": {"table": "holding_registers", "address": 0, "type": "int32"},
            "b": {"table": "holding_registers", "address": 2},
            "c": {"table": "holding_registers", "address": 5, "type": "float32"},  # gap of 2: same request
            "d": {"table": "holding_registers", "address": 30},  # gap of 23: a new one
            "e": {"table": "input_registers", "address": 3},  # another table
            "f": {"table": "coils", "address": 0},
            "g": {"table": "coils", "address": 64},
            "h": {"table": "coils", "address": 300},
        }
    )
    assert spans(p) == [
        ("coils", 0, 65),
        ("coils", 300, 1),
        ("input_registers", 3, 1),
        ("holding_registers", 0, 7),
        ("holding_registers", 30, 1),
    ]
    assert p.blocks[3].names == ("a", "b", "c")
    strict = profile(
        {
            "a": {"table": "holding_registers", "address": 0},
            "b": {"table": "holding_registers", "address": 1},
            "c": {"table": "holding_registers", "address": 3},
        },
        max_gap=0,
    )
    assert spans(strict) == [("holding_registers", 0, 2), ("holding_registers", 3, 1)]


def test_requests_stay_within_the_protocol_limits():
    regs = {f"r{i}": {"table": "input_registers", "address": i} for i in range(300)}
    assert [b.count for b in profile(regs).blocks] == [125, 125, 50]
    assert [b.count for b in profile(regs, max_registers=100).blocks] == [100, 100, 100]
    bits = {"first": {"table": "discrete_inputs", "address": 0}, "last": {"table": "discrete_inputs", "address": 1999}}
    assert [b.count for b in profile(bits, max_bit_gap=1999).blocks] == [2000]
    bits["next"] = {"table": "discrete_inputs", "address": 2000}
    assert [b.count for b in profile(bits, max_bit_gap=1999).blocks] == [2000, 1]
    # a value never straddles two requests
    wide = {f"v{i}": {"table": "holding_registers", "address": 2 * i, "type": "uint32"} for i in range(70)}
    assert [b.count for b in profile(wide).blocks] == [124, 16]


@pytest.mark.timeout(60)
async def test_a_poll_costs_one_request_per_block_at_the_server(agv_sim, port):
    yaml_text = f"""
gateway: {{id: gw-coalesce}}
connectors:
  - type: modbus
    fleet: agv
    period: 60            # one poll at start, then the test polls by hand
    profiles: {{agv-x: {PROFILE}}}
    devices: [{{id: agv-1, port: {port}, profile: agv-x}}]
"""
    async with agv_sim.AgvServer(port, units=(1,)) as sim, running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _has_state(client), message="agv-1 state")
        agv = sim.agvs[1]
        connector = gw.connectors[0]
        device = connector.devices[("agv", "agv-1")]
        fields = len(device.profile.fields)
        blocks = len(device.profile.blocks)
        assert (fields, blocks) == (20, 4)  # input registers 0..23, discrete inputs, holding 100..105, coils

        def reads() -> int:
            return sum(agv.requests[fc] for fc in (1, 2, 3, 4))

        assert reads() == blocks
        for n in range(2, 5):
            doc = await device.poll()
            assert reads() == n * blocks
        assert set(doc) == set(device.profile.fields)
        assert doc["model_name"] == "AGV-X" and doc["drive_mode"] == 1 and doc["voltage"] == pytest.approx(51.4)
        stats = connector.stats()["agv/agv-1"]
        assert stats["requests"] == stats["responses"] == 4 * blocks and stats["blocks"] == blocks


async def _has_state(client: FleetClient) -> bool:
    return "fleetmesh/robot/agv/agv-1/state" in await client.states()
