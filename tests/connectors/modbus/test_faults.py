"""A device that goes away and comes back, one that never answers, and Modbus exception responses."""

from __future__ import annotations

import asyncio
import logging
import sys

import pytest

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import (
    FAULTS,
    PeerProcess,
    Relay,
    consumer_bus,
    fault,
    free_port,
    running_gateway,
    wait_until,
)
from fleetmesh.schemas import CommandStatus, OperationalState, Pause, PresenceStatus

from .conftest import PROFILE, SIMULATOR

STATE = "fleetmesh/robot/agv/agv-1/state"
PRESENCE = "fleetmesh/robot/agv/agv-1/presence"


def fast_yaml(port: int, *, unit: int = 1, profile: str = str(PROFILE), timeout: float = 0.5) -> str:
    return f"""
gateway: {{id: gw-faults, log_interval: 0.5}}
connectors:
  - type: modbus
    fleet: agv
    period: 0.05
    timeout: {timeout}
    offline_after: 2
    backoff: {{initial: 0.05, maximum: 0.3}}
    profiles: {{agv-x: {profile}}}
    devices: [{{id: agv-1, port: {port}, unit: {unit}, profile: agv-x}}]
"""


async def _presence(client: FleetClient):
    return (await client.presence()).get(PRESENCE)


async def _status_is(client: FleetClient, status: PresenceStatus) -> bool:
    p = await _presence(client)
    return p is not None and p.status == status


@pytest.mark.timeout(60)
async def test_device_restart_goes_offline_and_comes_back(agv_sim, port):
    async with running_gateway(fast_yaml(port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        sim = await agv_sim.AgvServer(port, units=(1,)).start()
        try:
            await wait_until(lambda: _status_is(client, PresenceStatus.ONLINE), message="online")
            await sim.stop()
            await wait_until(lambda: _status_is(client, PresenceStatus.OFFLINE), message="offline")
            presence = await _presence(client)
            assert "2 attempts failed" in presence.reason and f"127.0.0.1:{port}" in presence.reason
            state = (await client.states())[STATE]
            assert state.operational_state == OperationalState.OFFLINE
            counters = gw.stats.robots["agv/agv-1"]
            assert counters.failures["connect"] + counters.failures["timeout"] >= 2
            refused = await client.send("agv", "agv-1", Pause(), timeout=10)
            assert refused.status == CommandStatus.UNREACHABLE
            await asyncio.sleep(0.5)  # a few backoff rounds against a closed port
            sim = await agv_sim.AgvServer(port, units=(1,)).start()
            await wait_until(lambda: _status_is(client, PresenceStatus.ONLINE), message="back online")
            await wait_until(lambda: _not_offline(client), message="a fresh state")
            assert counters.reconnects >= 1
            link = gw.connectors[0].links[("127.0.0.1", port)]
            assert link.stats.connects >= 2 and link.stats.connect_failures >= 1
            assert (await client.send("agv", "agv-1", Pause(), timeout=10)).status == CommandStatus.SUCCEEDED
        finally:
            await sim.stop()


async def _not_offline(client: FleetClient) -> bool:
    s = (await client.states()).get(STATE)
    return s is not None and s.operational_state != OperationalState.OFFLINE


@pytest.mark.timeout(60)
async def test_silent_device_times_out_and_goes_offline(port):
    async def swallow(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while await reader.read(1024):
            pass  # a device that takes requests and never answers
        writer.close()

    server = await asyncio.start_server(swallow, "127.0.0.1", port)
    try:
        async with running_gateway(fast_yaml(port, timeout=0.2)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            await wait_until(lambda: _status_is(client, PresenceStatus.OFFLINE), message="offline")
            presence = await _presence(client)
            assert "no response within 0.2 s" in presence.reason
            counters = gw.stats.robots["agv/agv-1"]
            assert counters.failures["timeout"] >= 2
            assert gw.connectors[0].links[("127.0.0.1", port)].stats.timeouts >= 2
    finally:
        server.close()
        await server.wait_closed()


@pytest.mark.timeout(60)
async def test_exception_responses_are_counted_and_survived(agv_sim, port, tmp_path, caplog):
    caplog.set_level(logging.WARNING, "fleetmesh.connector")
    broken = PROFILE.read_text().replace(
        "  go:           {table: coils, address: 0}",
        "  go:           {table: coils, address: 0}\n"
        "  ghost:        {table: input_registers, address: 500, type: uint32}",
    )
    profile = tmp_path / "agv-x-broken.yaml"
    profile.write_text(broken)
    async with (
        agv_sim.AgvServer(port, units=(1,)),
        running_gateway(fast_yaml(port, profile=str(profile))) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        counters = gw.stats.robots["agv/agv-1"]
        await wait_until(lambda: counters.rejected["illegal_address"] >= 5, message="counted exceptions")
        # the rest of the map still arrives and the device stays online
        assert await _status_is(client, PresenceStatus.ONLINE)
        state = (await client.states())[STATE]
        assert state.operational_state == OperationalState.IDLE and state.battery.percent == pytest.approx(90.0)
        assert "input_registers 500..501: Modbus exception 2 (illegal address)" in counters.last_error
        assert "fields ghost left out" in counters.last_error
        link = gw.connectors[0].links[("127.0.0.1", port)]
        assert link.stats.exceptions["illegal_address"] >= 5
        polls = gw.connectors[0].devices[("agv", "agv-1")].polls
        assert polls >= 5
        logged = [r for r in caplog.records if "illegal address" in r.getMessage()]
        assert 1 <= len(logged) < polls  # rate-limited, not one line per poll


@pytest.mark.timeout(60)
async def test_unknown_unit_is_a_device_failure(agv_sim, port):
    async with (
        agv_sim.AgvServer(port, units=(1,)),
        running_gateway(fast_yaml(port, unit=7)) as gw,
        consumer_bus(gw) as bus,
    ):
        client = FleetClient(bus)
        await wait_until(lambda: _status_is(client, PresenceStatus.OFFLINE), message="offline")
        presence = await _presence(client)
        assert "unit 7" in presence.reason and "device failure" in presence.reason
        assert gw.stats.robots["agv/agv-1"].failures["device_failure"] >= 2


@pytest.mark.timeout(60)
async def test_back_to_back_polling_stops_promptly(agv_sim, port):
    yaml_text = fast_yaml(port).replace("period: 0.05", "period: 0")
    async with agv_sim.AgvServer(port, units=(1,)):
        for _ in range(3):
            gateway = running_gateway(yaml_text)
            gw = await gateway.__aenter__()
            connector = gw.connectors[0]
            await wait_until(
                lambda c=connector: ("agv", "agv-1") in c.devices and c.devices[("agv", "agv-1")].polls >= 50,
                timeout=60,
                message="50 polls",
            )
            device = connector.devices[("agv", "agv-1")]
            # a cancel swallowed inside pymodbus would keep this poll loop (and the stop) going forever
            async with asyncio.timeout(15):
                await gateway.__aexit__(None, None, None)
            polls = device.polls
            await asyncio.sleep(0.2)
            assert device.polls == polls


@pytest.mark.timeout(60)
async def test_failed_reconnects_log_a_bounded_number_of_lines(caplog):
    """pymodbus warns once per failed connect attempt ("Failed to connect ..."; it only folds a line
    repeated back to back): with three endpoints down, those go through our rate-limited log, so 60
    failed reconnects within the log interval make a line or two, not 60."""
    caplog.set_level(logging.WARNING)
    ports = [free_port() for _ in range(3)]
    devices = ", ".join(f"{{id: agv-{i}, port: {p}, unit: 1, profile: agv-x}}" for i, p in enumerate(ports))
    config = fast_yaml(ports[0]).replace("log_interval: 0.5", "log_interval: 60")
    config = config[: config.index("    devices:")] + f"    devices: [{devices}]\n"
    async with running_gateway(config) as gw:

        def failures() -> int:
            stats = gw.contexts["modbus"].connector.stats().values()
            return sum(int(d["connect_failures"]) for d in stats)

        await wait_until(lambda: failures() >= 60, message="60 failed connects")
    pymodbus_lines = [r for r in caplog.records if "Failed to connect" in r.getMessage()]
    assert 1 <= len(pymodbus_lines) <= 2, [r.getMessage() for r in pymodbus_lines]
    assert all(r.name.startswith("fleetmesh") for r in pymodbus_lines)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("kind", FAULTS)
async def test_fault_matrix(kind, port):
    """The example AGV as a real process behind a relay: killed (then restarted), frozen (SIGSTOP), slow
    (each chunk 0.1 s late, within the 0.5 s timeout) or sending garbage (bytes that are no Modbus reply).
    Figures: a killed or frozen device goes offline, counted, and comes back by itself; a slow one stays
    online with no failure; garbage costs at most a dropped connection, counted, and polling goes on."""
    peer = await PeerProcess([sys.executable, str(SIMULATOR), "--port", str(port)], port).start()
    relay = await Relay(port).start()
    try:
        async with running_gateway(fast_yaml(relay.port)) as gw, consumer_bus(gw) as bus:
            client = FleetClient(bus)
            await wait_until(lambda: _status_is(client, PresenceStatus.ONLINE), message="online")
            counters = gw.stats.robots["agv/agv-1"]
            device = gw.contexts["modbus"].connector.devices[("agv", "agv-1")]
            failures = sum(counters.failures.values())
            async with fault(kind, peer, relay, slow=0.1, garbage=b"\x00\x01\x00\x00\x00\xff" + b"\xee" * 300):
                if kind in ("killed", "frozen"):
                    await wait_until(lambda: _status_is(client, PresenceStatus.OFFLINE), message="offline")
                    state = (await client.states())[STATE]
                    assert state.operational_state == OperationalState.OFFLINE
                else:
                    polls = device.polls
                    await wait_until(lambda: device.polls > polls + 5, message="polls go on")
            await wait_until(
                lambda: _status_is(client, PresenceStatus.ONLINE), timeout=60, message="online after the fault"
            )
            polls = device.polls
            await wait_until(lambda: device.polls > polls + 5, message="polling after the fault")
            if kind in ("killed", "frozen"):
                assert sum(counters.failures.values()) >= failures + 2 and counters.reconnects >= 1
                assert relay.connections >= 2
            elif kind == "slow":
                assert sum(counters.failures.values()) == failures and relay.connections == 1
            else:
                assert sum(counters.failures.values()) <= failures + 1  # one failed poll, if any
            assert gw.stats.connector("modbus").restarts == 0
    finally:
        await relay.close()
        peer.close()
