"""A robot that dies, comes back, answers garbage, refuses the credentials or is too slow."""

from __future__ import annotations

import logging

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import OperationalState, PresenceStatus


async def _opstate(client: FleetClient, robot: str):
    s = (await client.states()).get(f"fleetmesh/robot/mir/{robot}/state")
    return s.operational_state if s else None


async def _presence(client: FleetClient, robot: str):
    p = (await client.presence()).get(f"fleetmesh/robot/mir/{robot}/presence")
    return p


async def test_killed_and_restarted_robot_comes_back_by_itself(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.IDLE), message="idle")
        sim.kill()
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.OFFLINE), message="offline")
        presence = await _presence(client, "mir-1")
        assert presence.status == PresenceStatus.OFFLINE and "attempts failed" in presence.reason
        assert await bus.alive("fleetmesh/robot/mir/mir-1") == []
        counters = gw.stats.robots["mir/mir-1"]
        assert counters.failures["connection"] >= 2 and not counters.rejected
        assert "Connection refused" in counters.last_error
        sim.start()
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.IDLE), message="back")
        assert (await _presence(client, "mir-1")).status == PresenceStatus.ONLINE
        assert counters.reconnects >= 1
        assert await bus.alive("fleetmesh/robot/mir/mir-1") == ["fleetmesh/robot/mir/mir-1"]


async def _opstate_is(client, robot, expected):
    return await _opstate(client, robot) == expected


async def test_garbage_is_counted_and_survived(sim, gw_yaml, caplog):
    caplog.set_level(logging.WARNING, "fleetmesh.connector")
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        for n in (1, 2, 3):
            await wait_until(
                lambda n=n: _opstate_is(client, f"mir-{n}", OperationalState.IDLE), timeout=60, message=f"mir-{n} idle"
            )
        sim.admin(1, fail="garbage")
        sim.admin(2, fail="partial")
        sim.admin(3, fail="500")
        robots = gw.stats.robots
        await wait_until(
            lambda: (
                robots["mir/mir-1"].rejected["bad_json"] >= 3
                and robots["mir/mir-2"].rejected["mapping"] >= 3
                and robots["mir/mir-3"].failures["http_500"] >= 3
            ),
            timeout=60,
            message="counted faults",
        )
        assert "not JSON" in robots["mir/mir-1"].last_error and "Oops" in robots["mir/mir-1"].last_error
        assert "missing 'position.x'" in robots["mir/mir-2"].last_error
        assert "HTTP 500" in robots["mir/mir-3"].last_error
        # a robot that answers 500 cannot report its state: offline; garbage keeps the last good state
        await wait_until(
            lambda: _opstate_is(client, "mir-3", OperationalState.OFFLINE), timeout=60, message="500 -> offline"
        )
        assert await _opstate(client, "mir-1") == OperationalState.IDLE
        lines = [r for r in caplog.records if "mir-1" in r.getMessage() and "bad_json" in r.getMessage()]
        assert 1 <= len(lines) <= 3 + robots["mir/mir-1"].rejected["bad_json"] // 5
        for n in (1, 2, 3):
            sim.admin(n, fail=None, battery=33.0)

        async def healed():
            states = await client.states()
            return all(
                (s := states.get(f"fleetmesh/robot/mir/mir-{n}/state"))
                and s.battery
                and s.battery.percent < 34
                and s.operational_state == OperationalState.IDLE
                for n in (1, 2, 3)
            )

        await wait_until(healed, message="all three healthy again")


async def test_bad_credentials_are_a_clear_error(sim, gw_yaml, monkeypatch, caplog):
    caplog.set_level(logging.WARNING, "fleetmesh.connector")
    monkeypatch.setenv("MIR_PASSWORD", "wrong-password")
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.OFFLINE), message="offline")
        counters = gw.stats.robots["mir/mir-1"]
        assert counters.failures["auth"] >= 2 and counters.normalized == 0
        assert "authentication failed (HTTP 401" in counters.last_error
        assert "Unauthorized" in counters.last_error
        text = "\n".join(r.getMessage() for r in caplog.records)
        assert "authentication failed" in text and "wrong-password" not in text
        presence = await _presence(client, "mir-1")
        assert "authentication failed" in presence.reason


async def test_slow_robot_times_out(sim_factory, gw_yaml):
    slow = sim_factory(robots=1, extra=("--fail", "slow", "--slow", "3"))
    yaml_text = gw_yaml(slow.port, robots={"count": 1, "id": "mir-${n}"}, timeouts={"connect": 0.5, "read": 0.3})
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.OFFLINE), message="offline")
        counters = gw.stats.robots["mir/mir-1"]
        assert counters.failures["timeout"] >= 2 and "no answer within 0.3 s" in counters.last_error
        slow.admin(1, fail=None)
        await wait_until(lambda: _opstate_is(client, "mir-1", OperationalState.IDLE), message="back")
