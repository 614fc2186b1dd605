"""Robots from wire ids are bounded and checked: ``max_robots``, and ids that cannot be key segments,
refused with a typed, counted rejection and a rate-limited log line, never a crash."""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable
from typing import Any, Literal

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from fleetmesh.connectors.mqtt.broker import Broker
from fleetmesh.gateway import keys
from fleetmesh.gateway.config import ConfigError
from fleetmesh.gateway.configmodels import ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotRefused
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.testing import (
    consumer_bus,
    free_port,
    registry_with,
    running_gateway,
    wait_until,
)

HOSTILE_IDS: list[Any] = [
    "a/b",
    "*",
    "$*",
    "**",
    "",
    " ",
    "a b",
    "é",
    "\udcff",
    "abc\n",
    "x" * 300,
    "a?b",
    "-lead",
    b"bytes",
    7,
    None,
]


class IdConfig(ConnectorConfig):
    type: Literal["ids"] = "ids"


class IdConnector(Connector):
    """Asks its context for every hostile id, then for good ones; records what happened."""

    type_name = "ids"
    protocol = "test"
    Config = IdConfig
    outcomes: list[tuple[Any, str]] = []
    done = False

    async def run(self, context: ConnectorContext) -> None:
        for rid in [*HOSTILE_IDS, "ok-1", "ok-2", "ok-3", "ok-4"]:
            try:
                context.robot(rid)
                self.outcomes.append((rid, "made"))
            except RobotRefused as exc:
                self.outcomes.append((rid, exc.category))
        type(self).done = True
        await asyncio.Event().wait()


async def test_unusable_and_surplus_ids_are_refused_typed_counted_and_logged_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    IdConnector.outcomes, IdConnector.done = [], False
    caplog.set_level(logging.WARNING, "fleetmesh.connector.ids")
    config = "connectors: [{type: ids, fleet: f, max_robots: 3}]"
    async with running_gateway(config, plugins=registry_with(IdConnector)) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: IdConnector.done, message="every id tried")
        stats = (await bus.get(keys.stats(gw.id)))[0].json()
        assert sorted(r for _, r in gw.contexts["ids"].robots) == ["ok-1", "ok-2", "ok-3"]
        assert gw.contexts["ids"].connector is gw.connectors[0]  # still the same run: nothing crashed
    assert IdConnector.outcomes == [
        *((rid, "robot_id") for rid in HOSTILE_IDS),
        ("ok-1", "made"),
        ("ok-2", "made"),
        ("ok-3", "made"),
        ("ok-4", "max_robots"),
    ]
    assert stats["connectors"]["ids"]["rejected"] == {"robot_id": len(HOSTILE_IDS), "max_robots": 1}
    assert stats["connectors"]["ids"]["restarts"] == 0
    refused = [r.getMessage() for r in caplog.records if "rejected (robot_id)" in r.getMessage()]
    assert len(refused) == 1  # rate-limited: one line for the lot
    assert "x" * 100 not in caplog.text  # a long id is cut short in the log


async def test_many_ids_on_one_mqtt_filter_are_bounded_by_max_robots(
    broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, "fleetmesh.connector.m")
    config = f"""
        gateway: {{id: gw-many}}
        connectors:
          - type: mqtt
            name: m
            fleet: f
            broker: {broker.url}
            max_robots: 40
            subscriptions:
              - topic: robots/+/state
                robot_id: {{topic_level: 1}}
                qos: 1
                state: {{pose.x: x, pose.y: y}}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        pub = paho.Client(CallbackAPIVersion.VERSION2)
        pub.connect(broker.host, broker.port)
        pub.loop_start()
        try:
            await wait_until(
                lambda: (
                    pub.publish("robots/r0/state", '{"x": 1, "y": 2}', qos=1)
                    and "r0" in {r for _, r in gw.contexts["m"].robots}
                ),
                message="subscribed",
            )
            for i in range(1, 300):
                pub.publish(f"robots/r{i}/state", '{"x": 1, "y": 2}', qos=1).wait_for_publish(5)
            pub.publish("robots/r0/state", '{"x": 3, "y": 4}', qos=1).wait_for_publish(5)

            async def settled() -> Any:
                data = (await bus.get(keys.stats(gw.id)))[0].json()["connectors"]["m"]
                return data if data["rejected"].get("max_robots", 0) >= 260 else None

            counters = await wait_until(settled, message="260 refused")
            assert len(gw.contexts["m"].robots) == 40

            def r0_moved() -> bool:
                state = gw.contexts["m"].robots[("f", "r0")].last_state
                return state is not None and state.pose is not None and state.pose.x == 3

            assert await wait_until(r0_moved, message="an admitted robot still served")
        finally:
            pub.loop_stop()
            pub.disconnect()
    assert counters["rejected"] == {"max_robots": 260}
    assert sum("rejected (max_robots)" in r.getMessage() for r in caplog.records) == 1


async def test_rest_push_from_unknown_robots_is_bounded(post: Callable[[str, bytes], int]) -> None:
    port = free_port()
    config = f"""
        connectors:
          - type: rest
            name: p
            fleet: f
            max_robots: 2
            push: {{host: 127.0.0.1, port: {port}, path: /push, accept_unknown: true, state: {{pose.x: x}}}}
    """
    async with running_gateway(config) as gw:
        await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint")  # type: ignore[attr-defined]
        codes = [await asyncio.to_thread(post, f"http://127.0.0.1:{port}/push/r{i}", b'{"x": 1}') for i in range(5)]
        assert codes == [204, 204, 422, 422, 422]
        assert len(gw.contexts["p"].robots) == 2
        assert gw.stats.connectors["p"].rejected == {"max_robots": 3}


def test_a_sim_with_more_robots_than_max_robots_is_a_config_error() -> None:
    from fleetmesh.gateway.config import load_config

    with pytest.raises(ConfigError, match="robots 20 is more than max_robots 10"):
        load_config("gw.yaml", registry(), text="connectors: [{type: sim, robots: 20, max_robots: 10}]")


@pytest.mark.parametrize("prefix", ["a/", "r+", "#", "x y", "$*", "p" * 300])
def test_a_sim_prefix_no_robot_id_can_start_with_is_a_config_error_at_its_line(prefix: str) -> None:
    """It crash-looped the connector at every start instead (the ids were checked only when made)."""
    from fleetmesh.gateway.config import load_config

    text = f"connectors:\n  - type: sim\n    prefix: {json.dumps(prefix)}\n"
    with pytest.raises(ConfigError, match="not a valid key segment") as info:
        load_config("gw.yaml", registry(), text=text)
    assert "gw.yaml:2:" in str(info.value)
