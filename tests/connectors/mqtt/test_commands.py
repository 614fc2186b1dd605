"""Configured commands against hostile robots and platforms: forged replies, reused correlations, topics
no broker takes."""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

import paho.mqtt.client as paho
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from fleetmesh.connectors.mqtt.config import ReplyConfig
from fleetmesh.connectors.mqtt.topics import check_topic
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import Relay, consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus
from fleetmesh.schemas.models import Custom

from .conftest import MQTT5_BROKERS, Publisher


def config(broker_url: str, correlate: str = "payload", command_timeout: float = 30) -> str:
    protocol = '"5"' if correlate == "mqtt5" else '"3.1.1"'
    return f"""
    gateway: {{log_interval: 30, command_timeout: {command_timeout}}}
    connectors:
      - type: mqtt
        name: dev
        fleet: lab
        broker: {broker_url}
        protocol: {protocol}
        backoff: {{initial: 0.1, maximum: 0.5}}
        subscriptions:
          - topic: dev/+/status
            format: text
            robot_id: {{topic_level: 1}}
            presence: {{path: value}}
        commands:
          calibrate:
            topic: dev/${{robot_id}}/cmd
            payload: {{id: "${{id}}", op: calibrate}}
            reply:
              topic: dev/${{robot_id}}/reply
              correlate: {correlate}
              status: {{path: result, map: {{ok: succeeded, error: failed}}}}
              timeout: 20
          set:
            topic: dev/${{robot_id}}/set/${{key}}
            payload: "${{value}}"
          beep:
            topic: dev/${{robot_id}}/cmd
            payload: {{id: "${{id}}", op: beep}}
          ack:
            topic: dev/${{robot_id}}/cmd
            payload: {{id: "${{id}}", op: ack}}
            reply: {{topic: "acks/+/${{robot_id}}", timeout: 20}}
    """


async def both_online(gw: Any, publisher: Publisher) -> None:
    for rid in ("r1", "r2"):
        publisher.publish(f"dev/{rid}/status", "online", retain=True)
    await wait_until(
        lambda: all((h := gw.contexts["dev"].robots.get(("lab", r))) and h.online for r in ("r1", "r2")),
        message="r1 and r2 online",
    )


def answer(publisher: Publisher, rid: str, correlation: str, result: str, mqtt5: bool) -> None:
    """``rid``'s reply on its own reply topic, carrying ``correlation`` (in the payload or as MQTT 5
    correlation data)."""
    props = None
    if mqtt5:
        props = Properties(PacketTypes.PUBLISH)
        props.CorrelationData = correlation.encode()
    payload = json.dumps({"id": correlation, "result": result})
    publisher.client.publish(f"dev/{rid}/reply", payload, 1, properties=props).wait_for_publish(5)


@pytest.mark.brokers(*MQTT5_BROKERS)
@pytest.mark.parametrize("correlate", ["payload", "mqtt5"])
async def test_a_robot_cannot_answer_another_robots_command(broker: Any, correlate: str) -> None:
    """Replies were matched by their correlation alone, on any topic of the reply filter: r2, seeing r1's
    command (its id), answered it on its own reply topic and r1's command came back ``succeeded``; and two
    commands with the same id to two robots (two platforms' ids) could not both wait. A reply now counts
    only on the reply topic rendered for its command."""
    mqtt5 = correlate == "mqtt5"
    publisher = Publisher(broker, "5" if mqtt5 else "3.1.1")
    try:
        publisher.subscribe("dev/+/cmd")
        async with running_gateway(config(broker.url, correlate)) as gw, consumer_bus(gw) as bus:
            await both_online(gw, publisher)
            client = FleetClient(bus)
            first = asyncio.create_task(client.send("lab", "r1", Custom(name="calibrate"), command_id="c-1"))
            await wait_until(lambda: publisher.messages("dev/r1/cmd"), message="r1's command")
            second = asyncio.create_task(client.send("lab", "r2", Custom(name="calibrate"), command_id="c-1"))
            await wait_until(lambda: second.done() or publisher.messages("dev/r2/cmd"), message="r2's command")
            answer(publisher, "r2", "c-1", "ok", mqtt5)  # r2's own command succeeds, r1's does not
            answer(publisher, "r1", "c-1", "error", mqtt5)
            r1, r2 = await first, await second
            assert (r1.status, r2.status) == (CommandStatus.FAILED, CommandStatus.SUCCEEDED), (r1, r2)
    finally:
        publisher.close()


async def test_a_topic_no_broker_takes_is_a_rejected_command_not_a_failure(
    broker: Any, publisher: Publisher, caplog: pytest.LogCaptureFixture
) -> None:
    """A param rendering a topic longer than MQTT's 65535 bytes went to paho, whose ValueError came out of
    the connector: the command ``failed`` with a traceback in the log, one per command a platform sent.
    Such a topic (or one with a character UTF-8 cannot carry) is now refused like any template that
    cannot be built, and nothing is logged as an error."""
    async with running_gateway(config(broker.url)) as gw, consumer_bus(gw) as bus:
        await both_online(gw, publisher)
        client = FleetClient(bus)
        caplog.clear()
        for key in ("k" * 65_536, "\u00e9" * 32_768):
            r = await client.send("lab", "r1", Custom(name="set", params={"key": key, "value": 1}))
            assert r.status is CommandStatus.REJECTED and "65535" in r.message, r
        r = await client.send("lab", "r1", Custom(name="set", params={"key": "k" * 65_000, "value": 1}))
        assert r.status is CommandStatus.ACCEPTED, r
        assert not [rec for rec in caplog.records if rec.levelno >= logging.ERROR]


@given(st.builds(lambda t, n: t * n, st.text(max_size=40), st.sampled_from([1, 2, 1700, 20_000])))
@example("\ud800")
@example("a" * 65_535)
@example("\u00e9" * 32_768)
def test_a_checked_topic_is_one_paho_publishes(topic: str) -> None:
    """check_topic passes only topics paho's publish takes (what it refuses is a rejected command)."""
    try:
        check_topic(topic)
    except ValueError as exc:
        assert len(str(exc)) < 800  # the topic is cut, not said whole
        return
    paho.Client._raise_for_invalid_topic(topic.encode())


@pytest.mark.parametrize("given_up", ["connection lost", "timeout"])
async def test_a_command_given_up_never_reaches_its_robot_after_a_reconnect(
    broker: Any, publisher: Publisher, given_up: str
) -> None:
    """paho keeps every QoS 1 publish the broker has not acknowledged and sends it again after a
    reconnect. A command whose connection broke before the PUBACK was answered ``unreachable`` (or, no
    PUBACK in time, ``timeout``), and then reached the robot once the gateway was back: a move the
    platform was told had not happened, carried out later (and twice, when the platform tried again). A
    publish given up is now dropped from paho's queue when its connection ends."""
    relay = await Relay(broker.port).start()
    publisher.subscribe("dev/+/cmd")
    timeout = 1 if given_up == "timeout" else 30
    try:
        async with (
            running_gateway(config(f"mqtt://127.0.0.1:{relay.port}", command_timeout=timeout)) as gw,
            consumer_bus(gw) as bus,
        ):
            await both_online(gw, publisher)
            client = gw.contexts["dev"].connector.client  # type: ignore[attr-defined]
            fleet = FleetClient(bus)
            relay.delay = 3600  # the command reaches the relay, never the broker
            sent = asyncio.create_task(fleet.send("lab", "r1", Custom(name="beep"), command_id="lost"))
            await wait_until(lambda: client._acks and not client._client._out_packet, message="the command written")
            if given_up == "timeout":
                assert (await sent).status is CommandStatus.TIMEOUT
            relay.inject(b"\xf0\x00")  # a malformed packet: the connection ends
            if given_up == "connection lost":
                assert (await sent).status is CommandStatus.UNREACHABLE
            relay.delay = 0
            await wait_until(lambda: client.connected and client.connects == 2, message="reconnected")
            r = await fleet.send("lab", "r1", Custom(name="beep"), command_id="after")
            assert r.status is CommandStatus.ACCEPTED, r
            await wait_until(lambda: publisher.messages("dev/r1/cmd"), message="the command after")
            assert [json.loads(m.payload)["id"] for m in publisher.messages("dev/r1/cmd")] == ["after"]
    finally:
        await relay.close()


async def test_a_reply_topic_with_a_wildcard_of_its_own_takes_any_topic_it_matches(
    broker: Any, publisher: Publisher
) -> None:
    """A reply topic may hold a ``+`` of its own (a level the command cannot know, such as the robot's
    session): the command's reply is then matched on any topic of that filter, its ``${...}`` levels
    still the command's own."""
    async with running_gateway(config(broker.url)) as gw, consumer_bus(gw) as bus:
        await both_online(gw, publisher)
        publisher.subscribe("dev/+/cmd")
        sent = asyncio.create_task(FleetClient(bus).send("lab", "r1", Custom(name="ack"), command_id="a-1"))
        await wait_until(lambda: sent.done() or publisher.messages("dev/r1/cmd"), message="r1's command")
        publisher.publish("acks/s7/r2", {"id": "a-1"})  # another robot's level: not r1's reply
        publisher.publish("acks/s7/r1", {"id": "a-1"})
        r = await sent
        assert r.status is CommandStatus.SUCCEEDED, r


def test_an_mqtt5_reply_topic_must_be_a_topic() -> None:
    with pytest.raises(ValueError, match="response topic"):
        ReplyConfig.model_validate({"topic": "acks/+/${robot_id}", "correlate": "mqtt5"})
