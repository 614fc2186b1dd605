"""A custom config: the air-quality sensor's JSON, its regex-matched text line, presence and commands."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import pytest
import yaml

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import CommandStatus, Telemetry
from fleetmesh.schemas.models import Custom, Pause

from .conftest import MQTT5_BROKERS

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "configs" / "air_sensor.yaml"


def example_config(broker_url: str, **over: Any) -> str:
    """The shipped example config, pointed at the test broker, bus on loopback."""
    doc = yaml.safe_load(EXAMPLE.read_text())
    doc.pop("bus")
    block = doc["connectors"][0]
    block.update(broker=broker_url, offline_after=1, backoff={"initial": 0.1, "maximum": 0.5}, **over)
    return yaml.safe_dump(doc)


def readings(t: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    return {r["name"]: (r["value"], r.get("unit")) for r in t["readings"]}


async def test_json_and_regex_telemetry_presence_and_commands(broker: Any, spawn: Any, record: Any) -> None:
    async with running_gateway(example_config(broker.url)) as gw, consumer_bus(gw) as bus:
        telemetry = record(bus, "fleetmesh/robot/sensors/*/telemetry/*")
        presence = record(bus, "fleetmesh/robot/sensors/*/presence")
        sensor = spawn("air_sensor.py", "--broker", broker.url, "--count", "2", "--rate", "10")

        air = await wait_until(lambda: telemetry.last("/air-2/telemetry/air"), message="air telemetry")
        Telemetry.model_validate(air)
        values = readings(air)
        assert set(values) == {"pm2_5", "pm10", "co2", "temperature", "humidity", "voc"}
        assert values["pm2_5"][1] == "ug/m3" and values["co2"][1] == "ppm" and values["temperature"][1] == "degC"
        assert 0 < values["pm2_5"][0] < 20 and 400 < values["co2"][0] < 800 and 15 < values["temperature"][0] < 25

        legacy = await wait_until(
            lambda: telemetry.last("/air-1/telemetry/air_legacy"), timeout=60, message="text telemetry"
        )
        values = readings(legacy)
        assert set(values) == {"pm2_5", "co2", "temperature"}
        assert isinstance(values["co2"][0], int) and isinstance(values["pm2_5"][0], float)

        await wait_until(
            lambda: (presence.last("/air-1/presence") or {}).get("status") == "online",
            timeout=60,
            message="air-1 online",
        )

        client = FleetClient(bus)
        r = await client.send("sensors", "air-1", Custom(name="calibrate"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "calibrated")
        r = await client.send("sensors", "air-2", Custom(name="set_rate", params={"rate": 5}))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "rate 5 Hz")
        r = await client.send("sensors", "air-2", Custom(name="set_rate", params={"rate": -1}))
        assert (r.status, r.message) == (CommandStatus.FAILED, "unknown op 'set_rate'")
        r = await client.send("sensors", "air-2", Custom(name="set_rate"))
        assert r.status is CommandStatus.REJECTED and "'rate'" in r.message
        r = await client.send("sensors", "air-1", Pause())
        assert r.status is CommandStatus.REJECTED and "not configured" in r.message

        sensor.send_signal(signal.SIGKILL)
        sensor.wait()
        await wait_until(
            lambda: (presence.last("/air-1/presence") or {}).get("status") == "offline",
            timeout=60,
            message="air-1 offline by its last will",
        )
        assert presence.last("/air-1/presence")["reason"].endswith("offline")
        r = await client.send("sensors", "air-1", Custom(name="calibrate"))
        assert r.status is CommandStatus.UNREACHABLE


async def test_a_custom_param_cannot_retarget_a_command_at_another_robot(
    broker: Any, spawn: Any, record: Any, publisher: Any
) -> None:
    """A custom action's params were laid over the command's own fields in what templates read: ``{"robot_id":
    "air-2"}`` in a command to air-1 rendered air-2's topic, so a platform that may command air-1 only
    calibrated air-2. The command's id, robot and fleet now win over any param of the same name."""
    doc = yaml.safe_load(example_config(broker.url))
    doc["platforms"] = [{"id": "wms", "insecure": True, "command": ["sensors/air-1"]}]
    publisher.subscribe("site/wh1/air/+/cmd")
    async with running_gateway(yaml.safe_dump(doc)) as gw, consumer_bus(gw) as bus:
        presence = record(bus, "fleetmesh/robot/sensors/*/presence")
        spawn("air_sensor.py", "--broker", broker.url, "--count", "2", "--rate", "10")

        def online(rid: str) -> bool:
            return bool((presence.last(f"/{rid}/presence") or {}).get("status") == "online")

        await wait_until(lambda: online("air-1") and online("air-2"), timeout=60, message="both sensors online")
        wms = FleetClient(bus, "wms")
        refused = await wms.send("sensors", "air-2", Custom(name="calibrate"))
        assert refused.status is CommandStatus.REJECTED and "may not command sensors/air-2" in refused.message
        params = {"robot_id": "air-2", "fleet": "other", "id": "forged"}
        r = await wms.send("sensors", "air-1", Custom(name="calibrate", params=params), command_id="c-1")
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "calibrated")
    sent = [(m.topic, json.loads(m.payload)) for m in publisher.messages("site/wh1/air/")]
    assert sent == [("site/wh1/air/air-1/cmd", {"id": "c-1", "op": "calibrate"})]


@pytest.mark.brokers(*MQTT5_BROKERS)
async def test_mqtt5_correlation_data_and_reply_timeout(broker: Any, spawn: Any) -> None:
    assert broker.supports_mqtt5
    commands = {
        "calibrate": {
            "topic": "site/wh1/air/${robot_id}/cmd",
            "payload": {"op": "calibrate"},
            "reply": {
                "topic": "fleetmesh/replies/${robot_id}",
                "correlate": "mqtt5",
                "status": {"path": "result", "map": {"ok": "succeeded", "error": "failed"}},
                "message": {"path": "message"},
            },
        },
        "reboot": {
            "topic": "site/wh1/air/${robot_id}/nobody-listens",
            "payload": "reboot now",
            "reply": {"topic": "site/wh1/air/${robot_id}/reboot/reply", "timeout": 0.5},
        },
        "beep": {"topic": "site/wh1/air/${robot_id}/beep", "payload": "${robot_id}", "qos": 1},
    }
    text = example_config(broker.url, protocol="5", commands=commands)
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        spawn("air_sensor.py", "--broker", broker.url, "--protocol", "5", "--rate", "5")
        await wait_until(
            lambda: (h := gw.contexts["air"].robots.get(("sensors", "air-1"))) and h.online,
            timeout=60,
            message="air-1 online",
        )
        client = FleetClient(bus)
        # The payload has no id: only MQTT 5 correlation data ties the reply to the command.
        r = await client.send("sensors", "air-1", Custom(name="calibrate"))
        assert (r.status, r.message) == (CommandStatus.SUCCEEDED, "calibrated")
        r = await client.send("sensors", "air-1", Custom(name="reboot"))
        assert r.status is CommandStatus.TIMEOUT and "site/wh1/air/+/reboot/reply" in r.message
        r = await client.send("sensors", "air-1", Custom(name="beep"))
        assert (r.status, r.message) == (CommandStatus.ACCEPTED, "published to site/wh1/air/air-1/beep")
