"""Polling the simulated MiR fleet over real HTTP: values normalized as the mapping says."""

from __future__ import annotations

import math

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import OperationalState, Severity


async def _state(client: FleetClient, robot: str):
    states = await client.states()
    return states.get(f"fleetmesh/robot/mir/{robot}/state")


async def test_status_is_normalized(sim, gw_yaml):
    sim.admin(2, position={"x": 3.5, "y": -1.25, "orientation": 90.0}, battery=42.5)
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def ready():
            s = await _state(client, "mir-2")
            return s if s and s.pose and abs(s.pose.x - 3.5) < 1e-9 else None

        state = await wait_until(ready, message="mir-2 state")
        assert state.vendor == "MiR" and state.model == "MiR250"
        assert state.pose.y == -1.25
        assert math.isclose(state.pose.theta, math.pi / 2)
        assert state.battery.percent == pytest.approx(42.5, abs=0.2) and state.battery.charging is False
        assert state.operational_state == OperationalState.IDLE
        assert state.errors == []
        assert state.extra["state_text"] == "Ready"

        async def all_three():
            return {k.split("/")[3] for k in await client.states()} == {"mir-1", "mir-2", "mir-3"}

        await wait_until(all_three, message="all three robots")


async def test_state_ids_and_errors(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        for state_id, expected in [
            (10, OperationalState.EMERGENCY_STOP),
            (11, OperationalState.MANUAL),
            (8, OperationalState.CHARGING),
            (3, OperationalState.IDLE),
        ]:
            sim.admin(1, state_id=state_id)

            async def reached(expected=expected):
                s = await _state(client, "mir-1")
                return s if s and s.operational_state == expected else None

            state = await wait_until(reached, message=f"mir-1 {expected}")
            assert state.battery.charging is (state_id == 8)
        sim.admin(
            3,
            state_id=12,
            errors=[
                {"code": 3001, "description": "Localization lost", "module": "Navigation"},
                {"code": 10, "description": "Battery low", "module": "Battery"},
            ],
        )

        async def errored():
            s = await _state(client, "mir-3")
            return s if s and s.operational_state == OperationalState.ERROR and s.errors else None

        state = await wait_until(errored, message="mir-3 in error")
        assert [(e.code, e.severity, e.message) for e in state.errors] == [
            ("3001", Severity.FATAL, "Localization lost"),
            ("10", Severity.WARNING, "Battery low"),
        ]


async def test_telemetry_published(sim, gw_yaml):
    sim.admin(1, battery=77.0)
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:

        async def telemetry():
            msgs = await bus.get("fleetmesh/robot/mir/mir-1/telemetry/battery", timeout=2)
            return msgs[0].json() if msgs else None

        doc = await wait_until(telemetry, message="battery telemetry")
        readings = {r["name"]: r for r in doc["readings"]}
        assert readings["percent"]["unit"] == "%" and readings["time_remaining"]["unit"] == "s"
        assert 70 < readings["percent"]["value"] <= 77.0


async def test_endpoints_merge_into_one_state(sim, gw_yaml, example):
    """Two endpoints, each feeding part of the state, at different periods."""
    base = example["connectors"][0]["endpoints"][0]["state"]
    endpoints = [
        {
            "name": "pose",
            "path": "/api/v2.0.0/status",
            "period": 0.1,
            "state": {k: v for k, v in base.items() if k.startswith("pose.")},
        },
        {
            "name": "battery",
            "path": "/api/v2.0.0/status",
            "period": 0.3,
            "state": {"battery.percent": "battery_percentage", "operational_state": base["operational_state"]},
        },
    ]
    sim.admin(1, battery=55.0, position={"x": 1.5, "y": 2.5, "orientation": 180})
    async with running_gateway(gw_yaml(sim.port, endpoints=endpoints)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def merged():
            s = await _state(client, "mir-1")
            return s if s and s.pose and s.battery and s.battery.percent > 54 else None

        state = await wait_until(merged, message="merged state")
        assert (state.pose.x, state.pose.y) == (1.5, 2.5)
        assert math.isclose(state.pose.theta, math.pi)
        assert state.operational_state == OperationalState.IDLE
