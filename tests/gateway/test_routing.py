"""Many-to-many routing: platform config, permissions, the disk buffer, the MQTT and webhook egresses,
bus recovery from the advanced publishers' caches, and Zenoh authentication and access control."""

from __future__ import annotations

import asyncio
import json
import threading
from collections import defaultdict
from pathlib import Path
from typing import Any, cast

import paho.mqtt.client as paho
import pytest
import requests
import zenoh
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.configmodels import BusConfig, PlatformConfig
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.engine.sim import SimConnector
from fleetmesh.gateway.infra.buffer import DiskBuffer
from fleetmesh.gateway.infra.bus import Bus, Message
from fleetmesh.gateway.testing import (
    WebhookPlatform,
    consumer_bus,
    free_port,
    registry_with,
    running_gateway,
    wait_until,
)
from fleetmesh.schemas import Command, CommandReply, CommandStatus, Pause, RobotState

from .conftest import zenoh_client
from .test_command_path import GateConnector

broker_mod = pytest.importorskip("fleetmesh.connectors.mqtt.broker")


# ---------------------------------------------------------------------- helpers


class MQTTConsumer:
    """A platform on the MQTT side: a real paho client collecting messages by topic."""

    def __init__(self, port: int, *topics: str, protocol: paho.MQTTProtocolVersion = paho.MQTTv311):
        self.messages: defaultdict[str, list[bytes | bytearray]] = defaultdict(list)
        self.retained: set[str] = set()
        self.lock = threading.Lock()
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"consumer-{free_port()}", protocol=protocol)
        self.client.on_message = self._on_message
        self.client.on_connect = lambda c, u, f, rc, p: c.subscribe([(t, 1) for t in topics])
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()

    def _on_message(self, client: Any, userdata: Any, msg: paho.MQTTMessage) -> None:
        with self.lock:
            self.messages[msg.topic].append(msg.payload)
            if msg.retain:
                self.retained.add(msg.topic)

    def json(self, topic: str) -> list[Any]:
        with self.lock:
            return [json.loads(p) for p in self.messages.get(topic, [])]

    def publish(self, topic: str, doc: Any, response_topic: str | None = None) -> None:
        props = None
        if response_topic is not None:  # MQTT 5 only
            props = Properties(PacketTypes.PUBLISH)
            props.ResponseTopic = response_topic
        self.client.publish(topic, json.dumps(doc), qos=1, properties=props).wait_for_publish(5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def broker():  # type: ignore[no-untyped-def]
    b = broker_mod.start_broker()
    try:
        yield b
    finally:
        b.close()


def _command(fleet: str, robot: str, action: dict[str, Any], cid: str) -> dict[str, Any]:
    return {"id": cid, "fleet": fleet, "robot_id": robot, "action": action}


# ---------------------------------------------------------------------- config


def test_egress_block_is_validated_by_its_plugin_with_positions(tmp_path: Path) -> None:
    cfg = tmp_path / "p.yaml"
    cfg.write_text(
        "platforms:\n"
        "  - id: wms\n"
        "    egress:\n"
        "      type: mqtt\n"
        "      url: mqtt://127.0.0.1:1883\n"
        "      format: vda5051\n"
        "      buffer: {max_rows: 0}\n"
        "  - id: dash\n"
        "    egress: {type: carrier-pigeon}\n"
        "  - id: wms\n"
    )
    with pytest.raises(ConfigError) as err:
        load_config(cfg, registry())
    text = str(err.value)
    assert f"{cfg}:6:15" in text and "platforms[0].egress.format" in text
    assert f"{cfg}:7:" in text and "platforms[0].egress.buffer.max_rows" in text
    assert "platforms[1].egress.type" in text and "no egress plugin 'carrier-pigeon'" in text
    assert "mqtt" in text and "webhook" in text  # the installed ones are listed
    assert "platforms[2].id" in text and "already defined" in text


def test_valid_platforms_load_typed(repo: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEETMESH_ROUTER_PASSWORD", "x")
    monkeypatch.setenv("FLEETMESH_USERS_FILE", "/dev/null")
    monkeypatch.setenv("FM_TOKEN", "fm-token")
    from fleetmesh.connectors.mqtt.egress import MQTTEgressConfig

    cfg = load_config(repo / "examples/configs/platforms.yaml", registry())
    by_id = {p.id: p for p in cfg.platforms}
    assert isinstance(by_id["wms"].egress, MQTTEgressConfig) and by_id["wms"].egress.format == "vda5050"
    assert by_id["dashboard"].command == []
    load_config(repo / "examples/configs/secure.yaml", registry())


def test_a_platforms_egress_is_its_plugins_config_dumped_whole(tmp_path: Path) -> None:
    from fleetmesh.connectors.mqtt.egress import MQTTEgressConfig

    text = (
        "platforms:\n  - id: wms\n    egress: {type: mqtt, url: 'mqtt://127.0.0.1:1883', format: vda5050,"
        " buffer: {path: %s}}\n" % (tmp_path / "b.sqlite")
    )
    [wms] = load_config(tmp_path / "p.yaml", registry(), text=text).platforms
    assert type(wms.egress) is MQTTEgressConfig
    # a reload compares platforms by their dump: the plugin's own fields are in it, not only the base's
    dumped = wms.model_dump(mode="json")["egress"]
    assert dumped["url"] == "mqtt://127.0.0.1:1883" and dumped["format"] == "vda5050"
    # a plain mapping would become a bare EgressConfig no plugin runs: refused, pointing at load_config
    with pytest.raises(ValidationError, match="validated by its plugin's Config"):
        PlatformConfig(id="p", egress={"type": "mqtt"})
    assert PlatformConfig(id="p", egress=wms.egress).egress is wms.egress


def test_load_config_uses_the_registry_it_is_given(tmp_path: Path) -> None:
    from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager

    text = (
        "connectors: [{type: sim, robots: 1}]\n"
        "platforms: [{id: p, egress: {type: mqtt, url: 'mqtt://127.0.0.1:1883', buffer: {path: %s}}}]\n"
        % (tmp_path / "b.sqlite")
    )
    loaded = load_config(tmp_path / "gw.yaml", registry(), text=text)
    assert loaded.connectors[0].type == "sim" and loaded.platforms[0].egress is not None
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path / "gw.yaml", Registry(get_plugin_manager(load_entry_points=False)), text=text)
    assert "no connector plugin 'sim'; installed: none" in str(err.value)
    assert "no egress plugin 'mqtt'; installed: none" in str(err.value)


# ---------------------------------------------------------------------- disk buffer


def test_buffer_keeps_order_bounds_and_counts_overflow(tmp_path: Path) -> None:
    buf = DiskBuffer(tmp_path / "b.sqlite", max_rows=5, max_bytes=10_000).open()
    buf.append([(f"t{i}", f"{i}".encode()) for i in range(8)])
    assert len(buf) == 5 and buf.stats.dropped == 3
    assert [t for _, t, _ in buf.peek(10)] == ["t3", "t4", "t5", "t6", "t7"]
    buf.ack(buf.peek(2))
    buf.close()
    again = DiskBuffer(tmp_path / "b.sqlite", max_rows=5, max_bytes=10_000).open()  # survives a restart
    assert [t for _, t, _ in again.peek(10)] == ["t5", "t6", "t7"]
    again.close()
    refuse = DiskBuffer(tmp_path / "r.sqlite", max_rows=100, max_bytes=1024, overflow="refuse_newest").open()
    refuse.append([("a", b"x" * 600), ("b", b"y" * 600), ("c", b"z" * 10)])
    assert [t for _, t, _ in refuse.peek(10)] == ["a"] and refuse.stats.refused == 2
    bytes_bound = DiskBuffer(tmp_path / "s.sqlite", max_rows=100, max_bytes=1024).open()
    bytes_bound.append([("a", b"x" * 600), ("b", b"y" * 600)])
    assert [t for _, t, _ in bytes_bound.peek(10)] == ["b"] and bytes_bound.stats.dropped == 1
    assert bytes_bound.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


# ---------------------------------------------------------------------- permissions on the bus


async def test_commands_carry_the_issuer_and_refusals_are_rejected(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("FM_TOKEN", "s3cret")
    config = """
        connectors:
          - {type: sim, name: sim, fleet: a, robots: 2, rate: 20}
          - {type: sim, name: simb, fleet: b, robots: 1, rate: 20}
        platforms:
          - {id: fm, token_env: FM_TOKEN, command: ["a/*"], actions: [pause, resume]}
          - {id: dash, read: ["**"]}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        await wait_until(
            lambda: len(gw.contexts["sim"].robots) == 2 and all(r.online for r in gw.contexts["sim"].robots.values()),
            message="robots online",
        )
        fm = FleetClient(bus, "fm", "s3cret")
        ok = await fm.send("a", "sim-0", Pause())
        assert ok.status == CommandStatus.SUCCEEDED
        other_fleet = await fm.send("b", "sim-0", Pause())
        assert other_fleet.status == CommandStatus.REJECTED and "not permitted" in other_fleet.message
        dash = await FleetClient(bus, "dash").send("a", "sim-1", Pause())
        assert dash.status == CommandStatus.REJECTED and "may not command" in dash.message
        forged = await FleetClient(bus, "fm", "wrong").send("a", "sim-1", Pause())
        assert forged.status == CommandStatus.REJECTED and "bad credentials" in forged.message
        anonymous = await FleetClient(bus).send("a", "sim-1", Pause())
        assert anonymous.status == CommandStatus.REJECTED
        assert cast(SimConnector, gw.contexts["sim"].connector).sims["sim-1"].paused is False
        assert "refused command" in caplog.text


# ---------------------------------------------------------------------- MQTT egress


async def test_mqtt_egress_publishes_readable_robots_and_takes_commands(
    broker: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WMS_TOKEN", "wms-secret")
    config = f"""
        connectors:
          - {{type: sim, name: sim, fleet: a, robots: 2, rate: 10}}
          - {{type: sim, name: simb, fleet: b, robots: 1, rate: 10}}
        platforms:
          - id: wms
            token_env: WMS_TOKEN
            read: ["a/*"]
            command: ["a/sim-0"]
            egress:
              type: mqtt
              url: {broker.url}
              buffer: {{path: {tmp_path}/wms.sqlite}}
    """
    wms = MQTTConsumer(broker.port, "fleetmesh/wms/#")
    try:
        async with running_gateway(config) as gw:
            await wait_until(lambda: wms.json("fleetmesh/wms/a/sim-1/state"), message="states over MQTT")
            assert wms.json("fleetmesh/wms/a/sim-0/presence")[-1]["status"] == "online"
            assert not [t for t in wms.messages if "/b/" in t]  # fleet b is not readable by wms
            wms.publish("fleetmesh/wms/cmd", _command("a", "sim-0", {"type": "pause"}, "c1"))
            wms.publish("fleetmesh/wms/cmd", _command("a", "sim-1", {"type": "pause"}, "c2"))
            wms.publish("fleetmesh/wms/cmd", {"id": "c3", "nonsense": True})
            replies = await wait_until(
                lambda: (
                    len(wms.json("fleetmesh/wms/reply")) >= 3 and {r["id"]: r for r in wms.json("fleetmesh/wms/reply")}
                ),
                message="replies",
            )
            assert replies["c1"]["status"] == "succeeded"
            assert replies["c2"]["status"] == "rejected" and "not permitted" in replies["c2"]["message"]
            assert replies["?"]["status"] == "rejected" and "malformed" in replies["?"]["message"]
            assert (
                cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"].paused
                and not cast(SimConnector, gw.contexts["sim"].connector).sims["sim-1"].paused
            )
            stats = gw.stats_dict()["egress"]["wms"]
            assert stats["connected"] and stats["commands"] == {"succeeded": 1, "rejected": 2}
    finally:
        wms.close()


async def test_a_flood_of_mqtt_commands_to_a_slow_robot_is_answered_busy_on_the_reply_topic(
    broker: Any, tmp_path: Path
) -> None:
    """The MQTT egress started a task for every command message, without bound: a platform publishing commands
    faster than its robot answers them grew the gateway's memory without end. The command path now answers the
    command past ``max_commands_per_robot`` ``busy`` at once, on the platform's reply topic; the commands in
    flight are carried out as before."""
    GateConnector.held, GateConnector.gate = [], asyncio.Event()
    config = f"""
        gateway: {{max_commands_per_robot: 2}}
        connectors: [{{type: gate, fleet: f}}]
        platforms:
          - id: wms
            insecure: true
            command: ["f/*"]
            egress: {{type: mqtt, url: {broker.url}, buffer: {{path: {tmp_path}/wms.sqlite}}}}
    """
    wms = MQTTConsumer(broker.port, "fleetmesh/wms/#")
    try:
        async with running_gateway(config, plugins=registry_with(GateConnector)) as gw:
            await wait_until(lambda: wms.json("fleetmesh/wms/f/g0/state"), message="states over MQTT")
            for i in range(12):
                wms.publish("fleetmesh/wms/cmd", _command("f", "g0", {"type": "pause"}, f"m{i}"))
            busy = await wait_until(
                lambda: len(replies := wms.json("fleetmesh/wms/reply")) >= 10 and replies, message="busy replies"
            )
            assert [(r["id"], r["status"]) for r in busy] == [(f"m{i}", "rejected") for i in range(2, 12)]
            assert {r["message"] for r in busy} == {
                "busy: 2 commands in flight from platform 'wms' to f/g0 (gateway.max_commands_per_robot); retry later"
            }
            assert [c.id for c in GateConnector.held] == ["m0", "m1"]
            GateConnector.gate.set()
            done = await wait_until(
                lambda: len(replies := wms.json("fleetmesh/wms/reply")) >= 12 and replies[10:], message="the held two"
            )
            assert sorted((r["id"], r["status"]) for r in done) == [("m0", "succeeded"), ("m1", "succeeded")]
            assert gw.stats_dict()["egress"]["wms"]["commands"] == {"rejected": 10, "succeeded": 2}
    finally:
        wms.close()


async def test_an_mqtt5_response_topic_cannot_wedge_the_feed_or_overwrite_robot_data(
    broker: Any, tmp_path: Path
) -> None:
    """A command's MQTT 5 ResponseTopic was taken as it came: one with a wildcard made the reply unpublishable
    (paho raises), and the reply, first in the disk buffer, was retried forever ahead of every later state: the
    platform got nothing more, even after a restart. One under the egress's prefix published the reply there
    (retained, over a robot's presence). Such a reply now goes to the reply topic, counted; a sound
    ResponseTopic is still used."""
    config = f"""
        connectors:
          - {{type: sim, name: sim, fleet: a, robots: 2, rate: 10}}
        platforms:
          - id: wms
            insecure: true
            read: ["a/*"]
            command: ["a/sim-0"]
            egress:
              type: mqtt
              url: {broker.url}
              protocol: "5"
              backoff: {{initial: 0.1, maximum: 0.2}}
              buffer: {{path: {tmp_path}/wms.sqlite, flush_interval: 0.05}}
    """
    wms = MQTTConsumer(broker.port, "fleetmesh/wms/#", "replies/#", protocol=paho.MQTTv5)
    try:
        async with running_gateway(config) as gw:
            await wait_until(lambda: wms.json("fleetmesh/wms/a/sim-1/state"), message="states over MQTT")
            presence = "fleetmesh/wms/a/sim-1/presence"
            wms.publish("fleetmesh/wms/cmd", _command("a", "sim-0", {"type": "pause"}, "c1"), "replies/#")
            wms.publish("fleetmesh/wms/cmd", _command("a", "sim-0", {"type": "resume"}, "c2"), presence)
            wms.publish("fleetmesh/wms/cmd", _command("a", "sim-0", {"type": "pause"}, "c3"), "replies/me")
            replies = await wait_until(
                lambda: (
                    len(wms.json("fleetmesh/wms/reply")) >= 2 and {r["id"]: r for r in wms.json("fleetmesh/wms/reply")}
                ),
                timeout=20,
                message="the replies on the reply topic",
            )
            assert replies["c1"]["status"] == replies["c2"]["status"] == "succeeded"
            [own] = await wait_until(lambda: wms.json("replies/me"), timeout=20, message="the reply on replies/me")
            assert own["id"] == "c3" and own["status"] == "succeeded"
            assert all("status" in p and p["status"] in ("online", "offline") for p in wms.json(presence))
            # the feed goes on: later states arrive and the buffer drains
            seen = len(wms.json("fleetmesh/wms/a/sim-1/state"))
            await wait_until(lambda: len(wms.json("fleetmesh/wms/a/sim-1/state")) > seen + 5, message="more states")
            egress = gw.extensions[0]
            assert egress.stats()["bad_response_topics"] == 2
    finally:
        wms.close()


async def test_mqtt_egress_buffers_on_disk_while_the_broker_is_down(broker: Any, tmp_path: Path) -> None:
    config = f"""
        connectors:
          - {{type: sim, fleet: a, robots: 3, rate: 20}}
        platforms:
          - id: wms
            egress:
              type: mqtt
              url: {broker.url}
              backoff: {{initial: 1.0, maximum: 1.0, jitter: 0}}
              buffer: {{path: {tmp_path}/wms.sqlite}}
    """
    published: defaultdict[str, list[str]] = defaultdict(list)
    async with running_gateway(config) as gw:
        gw.contexts["sim"].on_publish.append(
            lambda key, model, data: (
                published[key].append(cast(RobotState, model).timestamp.isoformat()) if key.endswith("/state") else None
            )
        )
        wms = MQTTConsumer(broker.port, "fleetmesh/wms/#")
        await wait_until(lambda: wms.json("fleetmesh/wms/a/sim-2/state"), message="first states")
        broker.stop()
        wms.close()
        last_before = {
            r: RobotState.model_validate(wms.json(f"fleetmesh/wms/a/{r}/state")[-1]).timestamp.isoformat()
            for r in ("sim-0", "sim-1", "sim-2")
        }
        egress = gw.extensions[0]
        await wait_until(lambda: not egress.connected and len(egress.buffer) > 40, message="rows buffered")
        broker.start()
        wms = MQTTConsumer(broker.port, "fleetmesh/wms/#")  # subscribed before the egress's backoff ends
        try:
            await wait_until(lambda: egress.connected and len(egress.buffer) == 0, message="buffer drained")
            await asyncio.sleep(0.3)
            for robot in ("sim-0", "sim-1", "sim-2"):
                topic = f"fleetmesh/wms/a/{robot}/state"
                got = [RobotState.model_validate(d).timestamp.isoformat() for d in wms.json(topic)]
                assert got, topic
                sent = published[keys.state("a", robot)]
                start = sent.index(got[0])
                expected = sent[start : start + len(got)]
                assert got == expected  # in order, nothing missing since the reconnect
                # and what was published while the broker was down was replayed: the new consumer's first
                # state is (nearly) the one after the last the old consumer saw; the few between were
                # acknowledged by the broker just before it died.
                assert start <= sent.index(last_before[robot]) + 3
                assert len(got) > 10
            stats = gw.stats_dict()["egress"]["wms"]["buffer"]
            assert stats["dropped"] == 0 and stats["refused"] == 0
            assert stats["delivered"] + stats["rows"] == stats["appended"]
        finally:
            wms.close()


async def test_mqtt_egress_vda5050_state_and_instant_actions(
    broker: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FM_TOKEN", "fm-vda-token")
    config = f"""
        connectors:
          - {{type: sim, fleet: acme, robots: 1, rate: 10}}
        platforms:
          - id: fm
            token_env: FM_TOKEN
            command: ["**"]
            egress:
              type: mqtt
              url: {broker.url}
              format: vda5050
              buffer: {{path: {tmp_path}/fm.sqlite}}
    """
    fm = MQTTConsumer(broker.port, "uagv/v2/#", "fleetmesh/fm/reply")
    try:
        async with running_gateway(config) as gw:
            states = await wait_until(lambda: fm.json("uagv/v2/acme/sim-0/state"), message="VDA state")
            s = states[-1]
            assert s["serialNumber"] == "sim-0" and s["manufacturer"] == "acme" and s["driving"] is True
            assert {"x", "y", "theta", "mapId"} <= set(s["agvPosition"]) and 0 < s["batteryState"][
                "batteryCharge"
            ] <= 100
            assert [h["headerId"] for h in states] == sorted(h["headerId"] for h in states)
            assert fm.json("uagv/v2/acme/sim-0/connection")[-1]["connectionState"] == "ONLINE"
            fm.publish(
                "uagv/v2/acme/sim-0/instantActions",
                {
                    "headerId": 0,
                    "timestamp": "2024-01-01T00:00:00Z",
                    "version": "2.0.0",
                    "manufacturer": "acme",
                    "serialNumber": "sim-0",
                    "actions": [
                        {"actionType": "startPause", "actionId": "a-1", "blockingType": "HARD"},
                        {"actionType": "liftFork", "actionId": "a-2", "blockingType": "NONE"},
                    ],
                },
            )

            def action_states() -> dict[str, str]:
                return {
                    a["actionId"]: a["actionStatus"] for a in fm.json("uagv/v2/acme/sim-0/state")[-1]["actionStates"]
                }

            done = await wait_until(lambda: len(action_states()) == 2 and action_states(), message="actionStates")
            assert done == {"a-1": "FINISHED", "a-2": "FAILED"}  # the sim refuses custom actions
            assert cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"].paused
            assert {r["id"] for r in fm.json("fleetmesh/fm/reply")} == {"a-1", "a-2"}
            # the robot's next state says so (the one sent with the actionState may precede it)
            await wait_until(lambda: fm.json("uagv/v2/acme/sim-0/state")[-1]["paused"] is True, message="paused")
    finally:
        fm.close()


# ---------------------------------------------------------------------- webhook egress


async def test_webhook_egress_posts_batches_and_serves_commands(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DASH_TOKEN", "dash-webhook-token")
    hook = WebhookPlatform(status=503)  # away until the test brings it back
    cmd_port = free_port()
    config = f"""
        connectors:
          - {{type: sim, fleet: a, robots: 1, rate: 20}}
        platforms:
          - id: dash
            token_env: DASH_TOKEN
            command: ["a/*"]
            egress:
              type: webhook
              url: {hook.url}
              listen: 127.0.0.1:{cmd_port}
              backoff: {{initial: 0.1, maximum: 0.2}}
              buffer: {{path: {tmp_path}/dash.sqlite}}
    """
    try:
        async with running_gateway(config) as gw:
            egress = gw.extensions[0]
            await wait_until(lambda: len(egress.buffer) > 10, message="buffered while the hook fails")
            hook.status = 204
            await wait_until(lambda: len(hook.batches) > 1 and len(egress.buffer) == 0, message="replayed")
            stamps = [m["data"]["timestamp"] for m in hook.messages if m["key"].endswith("/state")]
            assert stamps == sorted(stamps) and json.loads(hook.batches[0])["platform"] == "dash"
            url = f"http://127.0.0.1:{cmd_port}/commands"
            body = json.dumps(_command("a", "sim-0", {"type": "pause"}, "w1"))
            loop = asyncio.get_running_loop()
            denied = await loop.run_in_executor(None, lambda: requests.post(url, data=body, timeout=5))
            assert denied.status_code == 401
            ok = await loop.run_in_executor(
                None,
                lambda: requests.post(
                    url, data=body, timeout=5, headers={"Authorization": "Bearer dash-webhook-token"}
                ),
            )
            assert ok.status_code == 200 and ok.json()["status"] == "succeeded"
            assert cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"].paused
    finally:
        hook.close()


# ---------------------------------------------------------------------- bus recovery


async def test_advanced_subscriber_recovers_what_it_missed(tmp_path: Path) -> None:
    config = """
        bus: {history: 64}
        connectors:
          - {type: sim, fleet: a, robots: 2, rate: 20}
    """
    async with running_gateway(config) as gw:
        control: defaultdict[str, list[str]] = defaultdict(list)

        def record(into: defaultdict[str, list[str]]) -> Any:
            def on(msg: Message) -> None:
                into[msg.key].append(msg.json()["timestamp"])

            return on

        async with consumer_bus(gw) as always:
            always.subscribe(keys.ALL_STATES, record(control))
            await wait_until(lambda: len(control) == 2, message="control consumer fed")
            platform: defaultdict[str, list[str]] = defaultdict(list)
            async with consumer_bus(gw) as first:
                first.subscribe_advanced(keys.ALL_STATES, record(platform))
                await wait_until(lambda: len(platform) == 2, message="platform fed")
            down_from = {k: len(v) for k, v in control.items()}
            await asyncio.sleep(1.0)  # the platform is away: ~20 states per robot go by
            missed = {k: control[k][down_from[k] :] for k in control}
            assert all(len(v) >= 10 for v in missed.values())
            async with consumer_bus(gw) as back:
                back.subscribe_advanced(keys.ALL_STATES, record(platform))
                await wait_until(
                    lambda: all(set(missed[k]) <= set(platform[k]) for k in missed),
                    message="missed states recovered from the publishers' caches",
                )
            for k, got in platform.items():
                assert got == sorted(got) or set(got) >= set(missed[k])


# ---------------------------------------------------------------------- Zenoh authentication and ACL


async def test_zenoh_usrpwd_and_access_control_from_our_config(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "users.txt").write_text("fm:fm-pass\ndash:dash-pass\n")
    monkeypatch.setenv("FLEETMESH_USERS_FILE", str(tmp_path / "users.txt"))
    monkeypatch.setenv("FLEETMESH_ROUTER_PASSWORD", "gw-pass")
    monkeypatch.setenv("FM_TOKEN", "fm-token")
    port = free_port()
    text = (repo / "examples/configs/secure.yaml").read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    async with running_gateway(text, path=repo / "examples/configs/secure.yaml") as gw:
        endpoint = f"tcp/127.0.0.1:{port}"
        await wait_until(
            lambda: all(r.online for r in gw.contexts["sim"].robots.values()) and gw.contexts["sim"].robots,
            message="robots online",
        )
        loop = asyncio.get_running_loop()
        with pytest.raises(zenoh.ZError):  # no credentials: the session is refused
            await loop.run_in_executor(None, zenoh_client, endpoint)
        with pytest.raises(zenoh.ZError):
            await loop.run_in_executor(None, zenoh_client, endpoint, "dash", "wrong")
        cmd = Command(id="z1", fleet="sim", robot_id="sim-0", action=Pause()).model_dump_json()

        def ask(user: str, password: str) -> list[str]:
            s = zenoh_client(endpoint, user, password)
            try:
                att = json.dumps({"platform": user, "token": "fm-token"})
                return [
                    r.ok.payload.to_string()
                    for r in s.get(keys.cmd("sim", "sim-0"), payload=cmd, attachment=att, timeout=3)
                    if r.ok
                ]
            finally:
                s.close()

        dash = await loop.run_in_executor(None, ask, "dash", "dash-pass")
        assert dash == []  # the router never lets the dashboard's command through
        assert cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"].paused is False
        [fm] = await loop.run_in_executor(None, ask, "fm", "fm-pass")
        assert CommandReply.model_validate_json(fm).status == CommandStatus.SUCCEEDED
        assert cast(SimConnector, gw.contexts["sim"].connector).sims["sim-0"].paused is True


def test_bus_history_config_is_optional() -> None:
    assert BusConfig().history > 0 and BusConfig(history=0).history == 0
    assert Bus(BusConfig(history=0))._history == 0


def test_fleetmesh_egresses_hook_provides_mqtt_and_webhook() -> None:
    from fleetmesh.gateway.contracts.egress import Egress, EgressConfig
    from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager

    pm = get_plugin_manager()
    provided = {cls.type_name: cls for classes in pm.hook.fleetmesh_egresses() for cls in classes}  # fleetmesh_egresses
    assert set(provided) >= {"mqtt", "webhook"}
    assert all(issubclass(c, Egress) and issubclass(c.Config, EgressConfig) for c in provided.values())
    assert set(Registry(pm).egresses) >= {"mqtt", "webhook"}
