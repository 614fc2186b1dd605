"""Config validation, payload decoding and topic helpers (pure functions, no broker)."""

from __future__ import annotations

from typing import Any

import pytest

from fleetmesh.connectors.mqtt.config import MQTTConfig
from fleetmesh.connectors.mqtt.errors import PayloadDecodeError, PayloadError
from fleetmesh.connectors.mqtt.payload import make_decoder
from fleetmesh.connectors.mqtt.topics import check_filter, template_filter
from fleetmesh.connectors.mqtt.vda5050 import STATE_MAPPING, derive
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.lang.mapping import compile_mapping

BASE = """
connectors:
  - type: mqtt
    broker: {broker}
{extra}
"""

SUB = """    subscriptions:
      - topic: devices/+/data
        robot_id: {topic_level: 1}
        telemetry: {t: {v: value}}
"""


def load(extra: str, broker: str = "mqtt://127.0.0.1:1883") -> MQTTConfig:
    cfg = load_config("<t>.yaml", registry(), text=BASE.format(extra=extra, broker=broker)).connectors[0]
    assert isinstance(cfg, MQTTConfig)
    return cfg


def errors(extra: str, broker: str = "mqtt://127.0.0.1:1883") -> str:
    with pytest.raises(ConfigError) as info:
        load(extra, broker)
    return str(info.value)


def test_topic_level_is_a_context_path() -> None:
    cfg = load(SUB)
    assert cfg.subscriptions[0].robot_id.path == "$topic[1]"
    assert cfg.protocol == "3.1.1" and cfg.address.port == 1883 and not cfg.address.tls


def test_errors_name_the_line_and_the_problem() -> None:
    text = errors(SUB.replace("{topic_level: 1}", "{topic_level: 1, path: id}"))
    assert "give one of topic_level, path or const" in text and "<t>.yaml:" in text
    assert "'+' must be a whole level" in errors(SUB.replace("devices/+/data", "devices/a+/data"))
    assert "unknown key" in errors(SUB + "    brokr: mqtt://x\n")
    assert "needs at least one of state, telemetry or presence" in errors(
        "    subscriptions:\n      - {topic: a/#, robot_id: {const: x}}\n"
    )
    assert "needs a 'pattern'" in errors(SUB.replace("robot_id:", "format: bytes\n        robot_id:"))
    assert "named groups" in errors(
        SUB.replace("robot_id:", "format: text\n        pattern: '\\d+'\n        robot_id:")
    )
    assert "'vda5050' block needs 'profile: vda5050'" in errors(SUB + "    vda5050: {manufacturer: acme}\n")
    assert "give 'subscriptions'" in errors("")


@pytest.mark.parametrize("serial", ["+", "a/+", "#", "", "a b", "x" * 300])
def test_a_serial_number_that_is_no_robot_id_is_an_error_at_its_line(serial: str) -> None:
    """``vda5050.serials`` went unchecked: ``validate`` said ok, and the connector then crashed at every start
    (a restart loop) on the first serial that is no key segment; one that was a valid filter (``+``,
    ``a/+``) would have subscribed every AGV's topics, not the one listed. Each is now refused at load."""
    text = errors(f"    profile: vda5050\n    vda5050: {{serials: [ok-1, {serial!r}]}}\n")
    assert "<t>.yaml:6:" in text and "not a valid key segment" in text, text


@pytest.mark.parametrize(
    ("key", "value", "why"),
    [
        ("reply_topic", "wms/+/reply", "has no wildcards"),
        ("prefix", "fleet+mesh/{platform}", "has no wildcards"),
        ("prefix", "fleetmesh/#", "has no wildcards"),
        ("command_topic", "wms/#/cmd", "'#' must be a whole level and the last one"),
    ],
)
def test_an_egress_topic_no_broker_takes_is_an_error_at_its_line(key: str, value: str, why: str) -> None:
    """The egress's prefix, reply and command topics went unchecked: with a wildcard in reply_topic, the
    first reply stalled the egress for good (paho refused the row, the buffer offered it again, every row
    behind it waited: the platform saw no robot data from then on); in the prefix, nothing was ever
    published. Each is now refused at load, at its line."""
    text = f"""
platforms:
  - id: wms
    insecure: true
    command: ["**"]
    egress:
      type: mqtt
      url: mqtt://127.0.0.1:1883
      {key}: {value!r}
"""
    with pytest.raises(ConfigError) as info:
        load_config("<t>.yaml", registry(), text=text)
    assert "<t>.yaml:9:" in str(info.value) and why in str(info.value), str(info.value)


def test_broker_urls() -> None:
    assert load(SUB, "mqtts://broker.example").address == ("broker.example", 8883, True)
    assert "scheme must be mqtt:// or mqtts://" in errors(SUB, "tcp://h:1")
    assert "no credentials in the broker URL" in errors(SUB, "mqtt://u:p@h:1")


def test_password_comes_from_the_environment_and_stays_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MQTT_TEST_PASSWORD", "s3cret-value")
    cfg = load(SUB + "    username: gw\n    password: ${MQTT_TEST_PASSWORD}\n")
    assert cfg.password is not None and cfg.password.get_secret_value() == "s3cret-value"
    assert "s3cret-value" not in repr(cfg) and "s3cret-value" not in cfg.model_dump_json()
    monkeypatch.delenv("MQTT_TEST_PASSWORD")
    assert "MQTT_TEST_PASSWORD is not set" in errors(SUB + "    username: gw\n    password: ${MQTT_TEST_PASSWORD}\n")


def test_mqtt5_correlation_needs_protocol_5() -> None:
    cmd = """    commands:
      calibrate:
        topic: d/${robot_id}/cmd
        payload: {op: calibrate}
        reply:
          topic: d/${robot_id}/reply
          correlate: mqtt5
"""
    assert "correlate mqtt5 needs protocol 5" in errors(SUB + cmd)
    cfg = load(SUB + cmd + "    protocol: 5\n")
    assert cfg.commands["calibrate"].reply is not None
    assert cfg.commands["calibrate"].reply.filter == "d/+/reply"


def test_vda5050_profile_defaults() -> None:
    cfg = load("    profile: vda5050\n")
    assert cfg.vda5050.interface_name == "uagv" and cfg.vda5050.manufacturer is None and cfg.vda5050.serials == []


def test_an_allowed_deviation_theta_beyond_the_schemas_is_a_config_error() -> None:
    """allowedDeviationTheta above pi was accepted and put into every order node, which both official schemas
    refuse (2.0.0: 0 to 3.141592654): every order to every AGV of the block was invalid."""
    assert load("    profile: vda5050\n    vda5050: {allowed_deviation_theta: 3.14}\n").vda5050.allowed_deviation_theta
    text = errors("    profile: vda5050\n    vda5050: {allowed_deviation_theta: 4.0}\n")
    assert "<t>.yaml:6" in text and "allowed_deviation_theta" in text and "less than or equal to 3.14159" in text


def test_decoders() -> None:
    from fleetmesh.connectors.mqtt.config import PayloadFormat

    decode = make_decoder(PayloadFormat(), 100)
    assert decode(b'{"a": 1}') == {"a": 1}
    with pytest.raises(PayloadDecodeError) as info:
        decode(b"{nope")
    assert info.value.category == "bad_json"
    with pytest.raises(PayloadError) as too_large:
        decode(b"[" + b"1," * 100 + b"1]")
    assert too_large.value.category == "too_large"
    text = make_decoder(PayloadFormat(format="text", pattern=r"co2=(?P<co2>\d+)"), 100)
    assert text(b"t=21 co2=612\n") == {"co2": "612"}
    with pytest.raises(PayloadDecodeError) as info:
        text(b"t=21")
    assert info.value.category == "no_match"
    with pytest.raises(PayloadDecodeError) as info:
        text(b"\xff\xfe")
    assert info.value.category == "bad_text"
    assert make_decoder(PayloadFormat(format="text"), 100)(b" online ") == {"value": "online"}
    raw = make_decoder(PayloadFormat(format="bytes", pattern=r"\x02(?P<id>..)(?P<v>.)\x03"), 100)
    assert raw(b"\x00\x02A7\xff\x03") == {"id": "A7", "v": "\xff"}


def test_topic_helpers() -> None:
    assert template_filter("site/${site}/air/${robot_id}/cmd/reply") == "site/+/air/+/cmd/reply"
    assert check_filter("a/+/#") == "a/+/#"
    for bad in ("a/#/b", "a/b#", ""):
        with pytest.raises(ValueError):
            check_filter(bad)


def test_vda5050_operational_state_precedence() -> None:
    mapping = compile_mapping(STATE_MAPPING)
    base = {
        "driving": True,
        "paused": False,
        "operatingMode": "AUTOMATIC",
        "batteryState": {"charging": False, "batteryCharge": 80},
        "errors": [],
        "safetyState": {"eStop": "NONE"},
        "nodeStates": [{"nodeId": "n"}],
        "orderId": "o1",
    }

    def state(**changes: Any) -> dict[str, Any]:
        doc = {**base, **changes}
        return mapping(doc, derive(doc))

    assert state()["operational_state"] == "moving" and state()["task_id"] == "o1"
    assert state()["extra"]["nodes_left"] == 1
    assert state(driving=False)["operational_state"] == "waiting"
    assert state(driving=False, batteryState={"charging": True, "batteryCharge": 80})["operational_state"] == "charging"
    assert state(paused=True)["operational_state"] == "paused"
    assert state(operatingMode="MANUAL", paused=True)["operational_state"] == "manual"
    assert state(errors=[{"errorLevel": "FATAL"}], operatingMode="MANUAL")["operational_state"] == "error"
    assert (
        state(safetyState={"eStop": "MANUAL"}, errors=[{"errorLevel": "FATAL"}])["operational_state"]
        == "emergency_stop"
    )
    idle = state(driving=False, nodeStates=[], orderId="")
    assert idle["operational_state"] == "idle" and "task_id" not in idle and idle["extra"]["nodes_left"] == 0
    assert derive("not a dict") == {"vda": {"nodes_left": 0}}


def test_the_example_configs_load() -> None:
    from pathlib import Path

    examples = Path(__file__).resolve().parents[3] / "examples" / "configs"
    vda = load_config(examples / "vda5050.yaml", registry()).connectors[0]
    assert isinstance(vda, MQTTConfig) and vda.profile == "vda5050" and vda.vda5050.manufacturer == "acme"
    air = load_config(examples / "air_sensor.yaml", registry()).connectors[0]
    assert isinstance(air, MQTTConfig) and [s.format for s in air.subscriptions] == ["json", "text", "text"]
