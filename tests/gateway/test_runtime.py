"""The runtime over real Zenoh sessions: supervision, presence, last values, commands."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path
from typing import Any, Literal

import pytest
from pydantic import BaseModel

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.configmodels import BusConfig, ConnectorConfig
from fleetmesh.gateway.contracts.connector import OFFLINE_LINES, Connector, ConnectorContext, RobotHandle, reply
from fleetmesh.gateway.contracts.egress import Egress, EgressConfig
from fleetmesh.gateway.contracts.hookspecs import hookimpl
from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager
from fleetmesh.gateway.engine.runtime import StartError
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.testing import (
    consumer_bus,
    free_port,
    registry_with,
    running_gateway,
    wait_until,
)
from fleetmesh.schemas import (
    Command,
    CommandReply,
    CommandStatus,
    Pause,
    Presence,
    Resume,
    RobotState,
)


class FlakyConfig(ConnectorConfig):
    type: Literal["flaky"] = "flaky"
    crash_after: int = 3


class FlakyConnector(Connector):
    """Publishes a few states (unless ``quiet``), then crashes; counts its runs."""

    type_name = "flaky"
    protocol = "test"
    Config = FlakyConfig
    runs = 0
    quiet = False

    async def run(self, context: ConnectorContext) -> None:
        type(self).runs += 1
        robot = context.robot("f1")
        for i in range(self.config.crash_after):  # type: ignore[attr-defined]
            if not self.quiet:
                robot.publish_state(RobotState(robot_id="f1", fleet=robot.fleet, task_id=f"run{self.runs}-{i}"))
            await asyncio.sleep(0.02)
        raise RuntimeError("boom")

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        if command.action.type == "pause":
            await asyncio.sleep(10)
        return reply(command, CommandStatus.SUCCEEDED)


@pytest.fixture
def plugins() -> Registry:
    FlakyConnector.quiet = False
    return registry_with(FlakyConnector)


async def test_crashing_connector_is_restarted_and_its_robots_go_offline(plugins: Registry) -> None:
    FlakyConnector.runs = 0
    config = """
        gateway: {restart: {initial: 0.05, maximum: 0.2}}
        connectors:
          - {type: flaky, fleet: t}
    """
    async with running_gateway(config, plugins=plugins) as gw, consumer_bus(gw) as bus:
        presence: list[Presence] = []
        bus.subscribe(keys.presence("t", "f1"), lambda m: presence.append(m.model(Presence)))
        await wait_until(lambda: FlakyConnector.runs >= 3, message="three runs")
        await wait_until(
            lambda: any(p.status.value == "offline" and "crashed" in p.reason for p in presence),
            message="an offline presence after a crash",
        )
        stats = (await bus.get(keys.stats(gw.id)))[0].json()
        assert stats["connectors"]["flaky"]["restarts"] >= 2
        assert "boom" in stats["connectors"]["flaky"]["last_error"]


async def test_late_joiner_gets_every_latest_state_with_one_get() -> None:
    config = """
        connectors:
          - {type: sim, fleet: a, robots: 3, rate: 20}
          - {type: sim, name: other, fleet: b, robots: 2, rate: 20, prefix: b-}
    """
    async with running_gateway(config) as gw:
        await asyncio.sleep(0.3)
        async with consumer_bus(gw) as bus:  # joins after the states were published
            states = await FleetClient(bus).states("fleetmesh/robot/**/state")
            assert sorted(states) == sorted(
                [keys.state("a", f"sim-{i}") for i in range(3)] + [keys.state("b", f"b-{i}") for i in range(2)]
            )
            only_b = await FleetClient(bus).states("fleetmesh/robot/b/*/state")
            assert set(only_b) == {keys.state("b", "b-0"), keys.state("b", "b-1")}
            alive = await bus.alive(keys.ALL_ROBOTS)
            assert len(alive) == 5


async def test_commands_reach_the_connector_and_malformed_ones_are_rejected() -> None:
    config = """
        gateway: {command_timeout: 0.5}
        connectors:
          - {type: sim, fleet: s, robots: 1, rate: 20}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="a state")
        r = await client.send("s", "sim-0", Pause())
        assert r.status is CommandStatus.SUCCEEDED
        state = await wait_until(lambda: _paused(client), message="the paused state on the bus")
        assert state
        r = await client.send("s", "sim-0", Resume())
        assert r.status is CommandStatus.SUCCEEDED
        raw = await bus.get(keys.cmd("s", "sim-0"), b'{"id": "x", "action": {"type": "fly"}}')
        bad = raw[0].model(CommandReply)
        assert bad.status is CommandStatus.REJECTED and "malformed command" in bad.message
        wrong = Command(id="w", robot_id="other", fleet="s", action=Pause())
        raw = await bus.get(keys.cmd("s", "sim-0"), wrong.model_dump_json())
        assert raw[0].model(CommandReply).status is CommandStatus.REJECTED


async def _paused(client: FleetClient) -> bool:
    states = await client.states()
    return any(s.operational_state.value == "paused" for s in states.values())


async def test_command_timeout_and_unreachable(plugins: Registry) -> None:
    FlakyConnector.runs = 0
    config = """
        gateway: {command_timeout: 0.3, restart: {initial: 5, maximum: 5}}
        connectors:
          - {type: flaky, fleet: t, crash_after: 100000}
    """
    async with running_gateway(config, plugins=plugins) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await wait_until(lambda: client.states(), message="a state")
        r = await client.send("t", "f1", Pause())  # the handler sleeps past the timeout
        assert r.status is CommandStatus.TIMEOUT
        FlakyConnector.quiet = True  # else its next state brings it back online before the command
        gw.contexts["flaky"].robot("f1").set_offline("test")
        r = await client.send("t", "f1", Resume())
        assert r.status is CommandStatus.UNREACHABLE and "offline" in r.message


async def test_stats_count_messages() -> None:
    async with (
        running_gateway("connectors: [{type: sim, fleet: s, robots: 2, rate: 50}]") as gw,
        consumer_bus(gw) as bus,
    ):

        async def enough() -> Any:
            data = json.loads((await bus.get(keys.stats(gw.id)))[0].payload)
            return data if data["connectors"]["sim"]["normalized"] >= 20 else None

        data = await wait_until(enough, message="20 normalized")
        assert data["robots"]["s/sim-0"]["received"] >= 10
        assert data["connectors"]["sim"]["rejected"] == {}


class LateFailureConfig(EgressConfig):
    type: Literal["late-failure"] = "late-failure"


class LateFailureEgress(Egress):
    """Fails to open its transport, but only once every robot of the gateway is online (the worst moment)."""

    type_name = "late-failure"
    Config = LateFailureConfig

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.seen: set[str] = set()

    async def open(self) -> None:
        await wait_until(lambda: len(self.seen) == 3, message="every robot online (a state of each heard)")
        raise OSError("cannot bind 127.0.0.1:65000: address already in use")

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        if isinstance(model, RobotState):
            self.seen.add(model.robot_id)
        return []


async def test_a_failed_start_withdraws_every_token_and_closes_the_bus(tmp_path: Path) -> None:
    class _Plugin:
        @staticmethod
        @hookimpl
        def fleetmesh_egresses() -> list[type[Egress]]:
            return [LateFailureEgress]

    pm = get_plugin_manager()
    pm.register(_Plugin(), name="late-failure-egress")
    observer = f"tcp/127.0.0.1:{free_port()}"
    config = f"""
        gateway: {{id: late}}
        bus: {{connect: [{observer}]}}
        connectors:
          - {{type: sim, fleet: a, robots: 3, rate: 20}}
        platforms:
          - id: erp
            read: ["**"]
            egress: {{type: late-failure, buffer: {{path: {tmp_path}/erp.sqlite}}}}
    """
    try:
        async with Bus(BusConfig(mode="router", listen=[observer])) as bus:
            events: list[tuple[str, bool]] = []
            bus.watch_liveliness("fleetmesh/**", lambda key, alive: events.append((key, alive)))
            with pytest.raises(StartError) as err:
                async with running_gateway(config, plugins=Registry(pm)):
                    pytest.fail("the gateway started")
            assert str(err.value) == (
                "platform erp: egress late-failure: cannot bind 127.0.0.1:65000: address already in use"
            )
            robots = {keys.robot("a", f"sim-{i}") for i in range(3)}
            await wait_until(lambda: robots <= {k for k, alive in events if alive}, message="robots were online")
            await wait_until(
                lambda: robots | {keys.gateway("late")} <= {k for k, alive in events if not alive},
                message="every token withdrawn",
            )
            assert await bus.alive("fleetmesh/**") == []
    finally:
        pm.unregister(name="late-failure-egress")


async def test_a_platform_whose_token_variable_is_unset_is_named_at_start_and_refused(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delenv("UNSET_FM_TOKEN", raising=False)
    config = """
        connectors:
          - {type: sim, fleet: a, robots: 1, rate: 20}
        platforms:
          - {id: fm, token_env: UNSET_FM_TOKEN, command: ["**"]}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        assert "platform fm: UNSET_FM_TOKEN is not set; every command of this platform is refused" in caplog.text
        await wait_until(lambda: gw.contexts["sim"].robots, message="a robot")
        for token in (None, "", "None"):
            r = await FleetClient(bus, "fm", token).send("a", "sim-0", Pause())
            assert r.status is CommandStatus.REJECTED and "bad credentials" in r.message, token


async def test_a_stop_withdraws_every_robot_at_once_and_says_so_in_a_few_lines(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """At a stop the robots' tokens and publishers go with the session's close (undeclared one by one, 10,000
    robots took minutes to stop); every robot is still published offline and its token seen withdrawn, and the
    log names the first OFFLINE_LINES robots and counts the rest in one line."""
    caplog.set_level(logging.INFO)
    n = 60
    observer = f"tcp/127.0.0.1:{free_port()}"
    config = f"""
        gateway: {{id: many}}
        bus: {{connect: [{observer}]}}
        connectors:
          - {{type: sim, fleet: a, robots: {n}, rate: 2}}
    """
    async with Bus(BusConfig(mode="router", listen=[observer])) as bus:
        events: list[tuple[str, bool]] = []
        bus.watch_liveliness("fleetmesh/**", lambda key, alive: events.append((key, alive)))
        presence: dict[str, str] = {}
        bus.subscribe("fleetmesh/robot/a/*/presence", lambda m: presence.__setitem__(m.key, m.json()["status"]))
        robots = {keys.robot("a", f"sim-{i}") for i in range(n)}
        async with running_gateway(config):
            await wait_until(lambda: robots <= {k for k, alive in events if alive}, message="every robot online")
        await wait_until(lambda: robots <= {k for k, alive in events if not alive}, message="every token withdrawn")
        await wait_until(
            lambda: len(presence) == n and set(presence.values()) == {"offline"}, message="every robot offline"
        )
    lines = [r.getMessage() for r in caplog.records if "offline: gateway stopping" in r.getMessage()]
    assert (
        len(lines) == OFFLINE_LINES + 1
        and lines[-1] == f"{n - OFFLINE_LINES} more robots of sim offline: gateway stopping"
    )
