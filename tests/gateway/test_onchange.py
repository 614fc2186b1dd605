"""``publish: {on_change: true}``: a robot that keeps reporting the same thing is published once,
then on each change and each heartbeat; offline and back always gets through."""

from __future__ import annotations

import asyncio
from typing import Any, Literal, cast

import pytest

from fleetmesh.gateway.configmodels import ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.contracts.plugins import Registry
from fleetmesh.gateway.infra.bus import Message
from fleetmesh.gateway.lang.normalize import StateNormalizer, TelemetryNormalizer
from fleetmesh.gateway.lang.onchange import ChangeFilter
from fleetmesh.gateway.testing import consumer_bus, registry_with, running_gateway, wait_until
from fleetmesh.schemas import Command, CommandReply, CommandStatus, RobotState, Telemetry


class RepeatConfig(ConnectorConfig):
    type: Literal["repeat"] = "repeat"


class RepeatConnector(Connector):
    """Feeds ``doc`` through the core's mapping every 10 ms, like a fast poll; ``fed`` counts the feeds."""

    type_name = "repeat"
    protocol = "test"
    Config = RepeatConfig

    def __init__(self, config: ConnectorConfig):
        super().__init__(config)
        self.doc: dict[str, Any] = {"x": 1.0, "battery": 80, "t": 21.5}
        self.fed = 0
        self.robot: RobotHandle | None = None

    async def run(self, context: ConnectorContext) -> None:
        state = StateNormalizer({"pose.x": "x", "battery.percent": "battery"})
        telemetry = TelemetryNormalizer({"env": {"temperature": {"path": "t", "symbol": "degC"}}})
        self.robot = context.robot("r1")
        while True:
            self.robot.ingest(self.doc, state=state, telemetry=telemetry)
            self.fed += 1
            await asyncio.sleep(0.01)

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        return reply(command, CommandStatus.SUCCEEDED)


@pytest.fixture
def plugins() -> Registry:
    return registry_with(RepeatConnector)


async def test_unchanged_reports_are_held_back_until_a_change_or_the_heartbeat(plugins: Registry) -> None:
    config = """
        connectors:
          - {type: repeat, fleet: t, publish: {on_change: true, heartbeat: 0.4}}
    """
    async with running_gateway(config, plugins=plugins) as gw, consumer_bus(gw) as bus:
        seen: list[Message] = []
        bus.subscribe("fleetmesh/robot/t/r1/*", seen.append)
        bus.subscribe("fleetmesh/robot/t/r1/telemetry/*", seen.append)
        conn = cast(RepeatConnector, gw.connectors[0])
        states = lambda: [m.model(RobotState) for m in seen if m.key.endswith("/state")]  # noqa: E731

        await wait_until(lambda: states(), message="the first state")
        fed = conn.fed
        await wait_until(lambda: conn.fed >= fed + 10, message="ten more feeds")
        assert len(states()) == 1  # ten identical feeds later: still the one state

        conn.doc = {**conn.doc, "battery": 79}
        await wait_until(lambda: len(states()) >= 2, message="the changed state")
        battery = states()[1].battery
        assert battery is not None and battery.percent == 79

        await wait_until(lambda: len(states()) >= 3, message="a heartbeat of the unchanged state")
        beat, before = states()[2], states()[1]
        assert beat.model_dump(exclude={"timestamp"}) == before.model_dump(exclude={"timestamp"})
        assert beat.timestamp > before.timestamp

        assert conn.robot is not None
        conn.robot.set_offline("test")  # offline, then the next (unchanged) report brings it back at once
        await wait_until(
            lambda: (
                states()[-1].operational_state.value != "offline"
                and any(s.operational_state.value == "offline" for s in states())
            ),
            message="back online",
        )

        counters = gw.stats.connector(conn.name)
        telemetry = [m.model(Telemetry) for m in seen if "/telemetry/" in m.key]
        assert telemetry and all(t.readings[0].value == 21.5 for t in telemetry)
        published_states = len([s for s in states() if s.operational_state.value != "offline"])
        assert counters.unchanged > 0
        assert counters.normalized + counters.unchanged == 2 * counters.received  # a state and a telemetry per feed
        assert published_states + len(telemetry) <= counters.normalized


async def test_without_on_change_every_report_is_published(plugins: Registry) -> None:
    async with (
        running_gateway("connectors: [{type: repeat, fleet: t}]", plugins=plugins) as gw,
        consumer_bus(gw) as bus,
    ):
        seen: list[Message] = []
        bus.subscribe("fleetmesh/robot/t/r1/state", seen.append)
        await wait_until(lambda: len(seen) >= 5, message="five identical states")
        assert gw.stats.connector(gw.connectors[0].name).unchanged == 0


def test_the_filter_compares_everything_but_the_timestamp() -> None:
    now = [0.0]
    f = ChangeFilter(heartbeat=5.0, clock=lambda: now[0])
    a = b'{"robot_id":"r","timestamp":"2026-01-01T00:00:00Z","battery":{"percent":80}}'
    a_later = b'{"robot_id":"r","timestamp":"2026-01-01T00:00:01Z","battery":{"percent":80}}'
    b = b'{"robot_id":"r","timestamp":"2026-01-01T00:00:02Z","battery":{"percent":79}}'
    assert f.admit("k", a)
    assert not f.admit("k", a_later)
    assert f.admit("other", a_later)  # each key on its own
    assert f.admit("k", b)
    now[0] = 4.9
    assert not f.admit("k", b)
    now[0] = 5.0  # the heartbeat is counted from the last message let through
    assert f.admit("k", b)
    f.clear()
    assert f.admit("k", b) and f.admit("other", a_later)
