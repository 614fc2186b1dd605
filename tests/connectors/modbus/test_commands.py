"""Commands as register writes against the simulated AGV (a real pymodbus server in this process)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, MoveTo, OperationalState, Pause, Pose, Resume, Teleop
from fleetmesh.schemas.models import Cancel, Custom, Dock

from .conftest import PROFILE, RegisterServer

STATE = "fleetmesh/robot/agv/agv-1/state"


def agv_yaml(port: int, profile: Path = PROFILE) -> str:
    return f"""
gateway: {{id: gw-cmd, command_timeout: 10}}
connectors:
  - type: modbus
    fleet: agv
    period: 0.05
    timeout: 1
    profiles: {{agv-x: {profile}}}
    devices:
      - {{id: agv-1, port: {port}, unit: 1, profile: agv-x}}
      - {{id: agv-2, port: {port}, unit: 2, profile: agv-x}}
"""


async def _state(client: FleetClient, key: str = STATE):
    return (await client.states()).get(key)


@pytest.mark.timeout(60)
async def test_move_to_drives_the_agv_and_pause_resume_read_back(agv_sim, port):
    async with (
        agv_sim.AgvServer(port, units=(1, 2), rate=50) as sim,
        running_gateway(agv_yaml(port)) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        await wait_until(lambda: _state(client), message="agv-1 state")
        reply = await client.send("agv", "agv-1", MoveTo(pose=Pose(x=1.2, y=-0.8, theta=math.pi / 2)), timeout=10)
        assert reply.status == CommandStatus.SUCCEEDED, reply.message
        assert "read back" in reply.message
        agv = sim.agvs[1]
        # the targets went out encoded per the register map: int32 mm, int16 centidegrees
        assert agv.holding(100, 5) == [0, 1200, 0xFFFF, 0x10000 - 800, 9000]

        async def moving():
            s = await _state(client)
            return s is not None and s.operational_state == OperationalState.MOVING

        await wait_until(moving, message="agv-1 moving")
        paused = await client.send("agv", "agv-1", Pause(), timeout=10)
        assert paused.status == CommandStatus.SUCCEEDED, paused.message

        async def state_is(expected):
            s = await _state(client)
            return s is not None and s.operational_state == expected

        await wait_until(lambda: state_is(OperationalState.PAUSED), message="paused")
        resumed = await client.send("agv", "agv-1", Resume(), timeout=10)
        assert resumed.status == CommandStatus.SUCCEEDED, resumed.message

        async def arrived():
            s = await _state(client)
            return (
                s is not None
                and s.operational_state == OperationalState.IDLE
                and s.pose is not None
                and abs(s.pose.x - 1.2) < 1e-3
                and abs(s.pose.y + 0.8) < 1e-3
            )

        await wait_until(arrived, message="arrival at (1.2, -0.8)")
        s = await _state(client)
        assert s.pose.theta == pytest.approx(math.pi / 2, abs=1e-3)
        assert s.vendor is None and s.extra["model_name"] == "AGV-X"
        # the other AGV on the same connection did not move
        other = await _state(client, "fleetmesh/robot/agv/agv-2/state")
        assert other.pose.x == pytest.approx(1.0) and other.operational_state == OperationalState.IDLE

        dock = await client.send("agv", "agv-2", Dock(), timeout=10)
        assert dock.status == CommandStatus.SUCCEEDED and "read back" not in dock.message
        cancel = await client.send("agv", "agv-2", Cancel(), timeout=10)
        assert cancel.status == CommandStatus.SUCCEEDED
        assert sim.agvs[2].holding(105, 1) == [3]


async def test_unsupported_and_unencodable_commands_are_rejected(agv_sim, port):
    async with (
        agv_sim.AgvServer(port, units=(1, 2)) as sim,
        running_gateway(agv_yaml(port)) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        await wait_until(lambda: _state(client), message="agv-1 state")
        before = sim.agvs[1].requests.copy()
        teleop = await client.send("agv", "agv-1", Teleop(linear=0.5), timeout=10)
        assert teleop.status == CommandStatus.REJECTED
        assert "does not support 'velocity'" in teleop.message and "move_to" in teleop.message
        # what it takes, as an egress asks (a VDA 5050 factsheet lists it): its profile's plans
        handle = gw.commands.robot("agv", "agv-1")
        assert handle is not None
        taken = handle.context.connector.actions_of(handle)
        assert taken is not None and "move_to" in taken and "velocity" not in taken
        custom = await client.send("agv", "agv-1", Custom(name="lift"), timeout=10)
        assert custom.status == CommandStatus.REJECTED and "'lift'" in custom.message
        far = await client.send("agv", "agv-1", MoveTo(pose=Pose(x=3e6, y=0.0)), timeout=10)
        assert far.status == CommandStatus.REJECTED
        assert "3000000000 does not fit int32" in far.message and "target_x" in far.message
        huge = await client.send("agv", "agv-1", MoveTo(pose=Pose(x=0.0, y=0.0, theta=400.0)), timeout=10)
        assert huge.status == CommandStatus.REJECTED, huge.message
        assert "does not fit int16" in huge.message and "target_theta" in huge.message
        # nothing was written for the rejected commands: no write function reached the AGV
        after = sim.agvs[1].requests
        assert all(after[fc] == before[fc] for fc in (5, 6, 15, 16, 22))


async def test_readback_mismatch_fails_and_device_refusal_rejects(port, tmp_path):
    profile = tmp_path / "clamp.yaml"
    profile.write_text("""
registers:
  level:   {table: holding_registers, address: 4, type: uint16}
  mode:    {table: holding_registers, address: 5, type: uint16, mask: 0x00F0}
  lamp:    {table: holding_registers, address: 5, bit: 0}
  missing: {table: holding_registers, address: 40, type: uint16}
state:
  extra.level: {path: level}
  extra.mode: {path: mode}
commands:
  pause:     {write: [{register: level, value: 500}], readback: true}
  set_level: {write: [{register: level, value: "${level}"}], readback: true}
  resume:    {write: [{register: mode, value: 9}, {register: lamp, value: true}], readback: true}
  lift:      [{register: missing, value: 1}]
""")
    yaml_text = f"""
gateway: {{id: gw-clamp}}
connectors:
  - type: modbus
    fleet: plc
    period: 0.05
    profiles: {{clamp: {profile}}}
    devices: [{{id: plc-1, port: {port}, profile: clamp}}]
"""
    # a device that clamps register 4 to 100; register 5 starts with other bits set
    async with (
        RegisterServer(port, [0, 0, 0, 0, 7, 0xAB02, 0, 0], clamp={4: 100}) as server,
        running_gateway(yaml_text) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        await wait_until(lambda: _state(client, "fleetmesh/robot/plc/plc-1/state"), message="state")
        # the device keeps 100, not 500: its echo says so already (a read-back mismatch behind a right echo
        # is test_protocol.py's)
        failed = await client.send("plc", "plc-1", Pause(), timeout=10)
        assert failed.status == CommandStatus.FAILED, failed.message
        assert "registers is [100], sent [500]" in failed.message
        assert server.holding(4) == [100]
        # a custom action's params feed its template
        ok = await client.send("plc", "plc-1", Custom(name="set_level", params={"level": 42}), timeout=10)
        assert ok.status == CommandStatus.SUCCEEDED, ok.message
        assert server.holding(4) == [42]
        missing = await client.send("plc", "plc-1", Custom(name="set_level"), timeout=10)
        assert missing.status == CommandStatus.REJECTED and "'level'" in missing.message
        lift = await client.send("plc", "plc-1", Custom(name="lift"), timeout=10)
        assert lift.status == CommandStatus.REJECTED
        assert "device refused lift" in lift.message and "illegal address" in lift.message
        masked = await client.send("plc", "plc-1", Resume(), timeout=10)
        assert masked.status == CommandStatus.SUCCEEDED, masked.message
        # function 22 changed only the bits of 'mode' and 'lamp': 0xAB02 -> 0xAB93
        assert server.holding(5) == [0xAB93]
        assert server.requests[22] == 2


async def test_a_text_that_reads_as_nan_or_infinity_is_never_written(port, tmp_path):
    """A custom action's params are free-form: the text "nan", "inf" or "1e999" was no number to the schema, but
    the float encoder took it with float(), and NaN or an infinity went into the device's float registers.
    Now the command is rejected (the schema refuses such a text in params), and nothing is written; a finite
    value, as text or number, still is."""
    profile = tmp_path / "drive.yaml"
    profile.write_text("""
registers:
  speed: {table: holding_registers, address: 0, type: float32}
state:
  extra.speed: {path: speed}
commands:
  set_speed: [{register: speed, value: "${speed}"}]
""")
    yaml_text = f"""
gateway: {{id: gw-drive}}
connectors:
  - type: modbus
    fleet: plc
    period: 0.05
    profiles: {{drive: {profile}}}
    devices: [{{id: plc-1, port: {port}, profile: drive}}]
"""
    async with (
        RegisterServer(port, [0, 0, 0, 0]) as server,
        running_gateway(yaml_text) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        await wait_until(lambda: _state(client, "fleetmesh/robot/plc/plc-1/state"), message="state")
        for text in ("nan", "NaN", "inf", "-Infinity", "1e999"):
            unchecked = Custom.model_construct(name="set_speed", params={"speed": text})  # the schema refuses it
            r = await client.send("plc", "plc-1", unchecked, timeout=10)
            assert r.status == CommandStatus.REJECTED, (text, r)
            assert "speed: the text" in r.message and "not a finite number" in r.message, (text, r.message)
        assert server.requests[16] == 0 and server.holding(0, 2) == [0, 0]
        for value in ("0.5", 0.5):
            ok = await client.send("plc", "plc-1", Custom(name="set_speed", params={"speed": value}), timeout=10)
            assert ok.status == CommandStatus.SUCCEEDED, ok.message
        assert server.requests[16] == 2 and server.holding(0, 2) == [0x3F00, 0]
