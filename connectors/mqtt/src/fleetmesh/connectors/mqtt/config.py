"""The ``type: mqtt`` connector block: broker, subscriptions, commands and the VDA 5050 profile.

Every model forbids unknown keys. Mappings are the gateway's shared mapping
language (:mod:`fleetmesh.gateway.lang.mapping`); payload templates are its
``Template``. Secrets come from the environment through ``${ENV}``.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator

from fleetmesh.connectors.mqtt.address import BrokerAddress, parse_broker_url
from fleetmesh.connectors.mqtt.topics import check_filter, literal_wildcards, template_filter
from fleetmesh.connectors.mqtt.vda5050_common import one_level
from fleetmesh.gateway.sdk import (
    ConfigFile,
    ConnectorConfig,
    FieldSpec,
    GridFormat,
    ReadingSpec,
    StateMapping,
    StrictModel,
    Template,
    keys,
)
from fleetmesh.schemas import ACTION_NAMES

__all__ = [
    "CommandConfig",
    "MQTTConfig",
    "MqttMapConfig",
    "PayloadFormat",
    "ReplyConfig",
    "SubscriptionConfig",
    "TLSConfig",
    "VDA5050Config",
]

QoS = Literal[0, 1, 2]


class TLSConfig(StrictModel):
    """TLS towards the broker (``mqtts://`` turns it on with the system CAs when this block is absent)."""

    ca_file: ConfigFile | None = Field(None, description="CA bundle (PEM) that signed the broker's certificate.")
    cert_file: ConfigFile | None = Field(None, description="Client certificate (PEM), for brokers that want one.")
    key_file: ConfigFile | None = Field(None, description="Private key of the client certificate (PEM).")
    key_password: SecretStr | None = Field(None, description="Password of the private key (use ${ENV}).")
    verify_hostname: bool = Field(True, description="Check that the broker's certificate names its host.")
    ciphers: str | None = Field(None, description="OpenSSL cipher string, when the default will not do.")

    @model_validator(mode="after")
    def _pairs(self) -> TLSConfig:
        if self.key_file is not None and self.cert_file is None:
            raise ValueError("key_file needs cert_file")
        return self


class PayloadFormat(StrictModel):
    """How a payload becomes a source document for the mapping."""

    format: Literal["json", "text", "bytes"] = Field(
        "json", description="json: the parsed document; text/bytes: the named groups of 'pattern'."
    )
    pattern: str | None = Field(
        None,
        description="Regex with named groups (text: on the decoded text; bytes: on the raw bytes, "
        "groups decoded as latin-1). Without one, text gives {value: <the text>}.",
    )
    encoding: str = Field("utf-8", description="Text encoding of text payloads.")

    @field_validator("pattern")
    @classmethod
    def _regex(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                compiled = re.compile(value)
            except re.error as exc:
                raise ValueError(f"bad regex: {exc}") from None
            if not compiled.groupindex:
                raise ValueError("the regex needs named groups, like (?P<co2>\\d+)")
        return value

    @model_validator(mode="after")
    def _pattern_fits(self) -> PayloadFormat:
        if self.format == "json" and self.pattern is not None:
            raise ValueError("'pattern' is for format text or bytes, not json")
        if self.format == "bytes" and self.pattern is None:
            raise ValueError("format bytes needs a 'pattern'")
        return self


def _robot_id_spec(value: Any) -> Any:
    """``{topic_level: 3}`` is short for ``{path: "$topic[3]"}``; other keys are FieldSpec keys."""
    if isinstance(value, dict) and "topic_level" in value:
        value = dict(value)
        level = value.pop("topic_level")
        if "path" in value or "const" in value:
            raise ValueError("give one of topic_level, path or const for robot_id")
        if not isinstance(level, int) or isinstance(level, bool):
            raise ValueError("topic_level is a level index: 0 is the first level, -1 the last")
        value["path"] = f"$topic[{level}]"
    return value


class TopicFilter(StrictModel):
    """A subscribed topic filter and where its messages' robot id is (subscriptions and the ``map:`` topic)."""

    topic: str = Field(..., description="Topic filter; '+' and '#' wildcards allowed.")
    qos: QoS = Field(1, description="Subscription QoS.")
    robot_id: FieldSpec = Field(
        ..., description="Where the robot id is: {topic_level: N} (0-based), a payload path, or {const: id}."
    )

    @field_validator("robot_id", mode="before")
    @classmethod
    def _robot_id(cls, value: Any) -> Any:
        return _robot_id_spec(value)

    @field_validator("topic")
    @classmethod
    def _filter(cls, value: str) -> str:
        return check_filter(value)


class SubscriptionConfig(TopicFilter, PayloadFormat):
    """One topic filter and what its messages map to."""

    state: StateMapping | None = Field(None, description="Mapping into RobotState.")
    telemetry: dict[str, dict[str, ReadingSpec]] | None = Field(
        None, description="Telemetry stream name -> reading name -> field spec."
    )
    presence: FieldSpec | None = Field(
        None, description="A value mapped to online/offline (or true/false) sets the robot's presence."
    )
    replace: bool = Field(False, description="Each state message replaces the previous fields instead of merging.")

    @model_validator(mode="after")
    def _does_something(self) -> SubscriptionConfig:
        if self.state is None and not self.telemetry and self.presence is None:
            raise ValueError("a subscription needs at least one of state, telemetry or presence")
        return self


class ReplyConfig(PayloadFormat):
    """Where a command's reply comes back and how it is matched to the command."""

    topic: Template = Field(
        ...,
        description="Reply topic template, e.g. robots/${robot_id}/reply; levels with ${...} are subscribed as '+'.",
    )
    correlate: Literal["payload", "mqtt5"] = Field(
        "payload",
        description="payload: compare 'correlation' in the reply with 'correlation_value'; "
        "mqtt5: MQTT 5 correlation data and response topic.",
    )
    correlation: FieldSpec = Field(
        default_factory=lambda: FieldSpec(path="id"), description="Where the reply payload carries the correlation."
    )
    correlation_value: Template = Field(
        default_factory=lambda: Template("${id}"),
        description="The correlation the command carries (rendered from the command).",
    )
    status: FieldSpec | None = Field(
        None,
        description="Reply value mapped to a CommandStatus (succeeded, failed, rejected, accepted); "
        "absent: every reply means succeeded. 'accepted' waits on for a final reply.",
    )
    message: FieldSpec | None = Field(None, description="Reply value used as the reply message.")
    timeout: float = Field(10.0, gt=0, description="Seconds to wait for the reply.")
    qos: QoS = Field(1, description="QoS of the reply subscription.")

    @property
    def filter(self) -> str:
        """The filter subscribed to for replies."""
        return template_filter(str(self.topic.source))

    @field_validator("topic")
    @classmethod
    def _topic_text(cls, value: Any) -> Any:
        if not isinstance(value.source, str):
            raise ValueError("the reply topic is a text template")
        template_filter(value.source)
        return value

    @model_validator(mode="after")
    def _response_topic(self) -> ReplyConfig:
        if self.correlate == "mqtt5" and literal_wildcards(str(self.topic.source)):
            raise ValueError("with correlate mqtt5 the reply topic is the command's response topic: no '+' or '#'")
        return self


class CommandConfig(StrictModel):
    """How one action becomes an MQTT publish."""

    topic: Template = Field(..., description="Topic template, e.g. robots/${robot_id}/cmd.")
    payload: Template = Field(..., description="Payload template: a structure is sent as JSON, a text as it renders.")
    qos: QoS = Field(1, description="Publish QoS.")
    retain: bool = Field(False, description="Publish retained.")
    reply: ReplyConfig | None = Field(
        None, description="Wait for a reply; without it the command is 'accepted' once the broker has it."
    )

    @field_validator("topic")
    @classmethod
    def _topic_text(cls, value: Any) -> Any:
        if not isinstance(value.source, str):
            raise ValueError("the command topic is a text template")
        return value


class VDA5050Config(StrictModel):
    """The built-in VDA 5050 v2 profile."""

    interface_name: str = Field("uagv", description="First topic level.")
    major_version: str = Field("v2", description="Second topic level.")
    version: Literal["2.0.0", "2.1.0"] = Field(
        "2.0.0", description="Protocol version written into every message we send (2.0.0 or 2.1.0)."
    )
    manufacturer: str | None = Field(None, description="AGV manufacturer (third level); none = any.")
    serials: list[str] = Field(
        default_factory=list, description="Serial numbers to serve; empty = every AGV seen on the topics."
    )
    qos: QoS = Field(0, description="QoS of state, order and instantActions (VDA 5050 says 0; connection is 1).")
    map_id: str | None = Field(
        None, description="mapId for move_to when the pose has no frame_id (default: the AGV's current mapId)."
    )
    allowed_deviation_xy: float | None = Field(0.5, ge=0, description="Node allowedDeviationXY, metres.")
    allowed_deviation_theta: float | None = Field(
        None, ge=0, le=math.pi, description="Node allowedDeviationTheta, rad (the schemas' range: 0 to pi)."
    )
    wait_for_completion: bool = Field(
        True, description="Reply when the order or action ends; false: reply 'accepted' once the AGV reports it."
    )
    timeout: float | None = Field(
        None, gt=0, description="Seconds before a command replies 'timeout' (default: the gateway's)."
    )
    state: StateMapping | None = Field(
        None, description="Extra or replacement fields of the built-in state mapping (same keys win)."
    )
    telemetry: dict[str, dict[str, ReadingSpec]] | None = Field(
        None, description="Telemetry streams mapped from the state message."
    )
    release_ahead: int | None = Field(
        None,
        ge=1,
        le=1000,
        description="Nodes of a route released ahead of the AGV's last node; the rest is "
        "sent as horizon and released by order updates as the AGV advances "
        "(default: the whole route released at once).",
    )
    request_factsheet: bool = Field(
        True, description="Send a factsheetRequest when an AGV comes online and no factsheet is known."
    )
    instant_actions_key: Literal["actions", "both"] = Field(
        "actions",
        description="Where instantActions carry their list: 'actions' (the schema); 'both' also "
        "writes 'instantActions' (what vda-5050-lib 1.x reads).",
    )
    visualization: bool = Field(True, description="Map the visualization topic to the 'pose' telemetry stream.")

    @field_validator("serials")
    @classmethod
    def _serials(cls, value: list[str]) -> list[str]:
        for serial in value:  # robot ids, and topic levels: '+' there would subscribe every AGV
            keys.check_segment(serial, "serial number")
        return value

    @field_validator("interface_name", "major_version", "manufacturer")
    @classmethod
    def _level(cls, value: str | None) -> str | None:
        return one_level(value)


class MqttMapConfig(TopicFilter, GridFormat):
    """A topic whose messages are robots' maps (the ``map:`` section; see :mod:`.maps`)."""

    max_payload: int = Field(16 << 20, ge=1024, description="Larger map messages are rejected, bytes.")


class MQTTConfig(ConnectorConfig):
    """Devices on an MQTT broker: JSON, text or binary payloads mapped into the schema."""

    type: Literal["mqtt"] = "mqtt"
    broker: str = Field("mqtt://127.0.0.1:1883", description="Broker URL: mqtt://host:port or mqtts://host:port.")
    client_id: str | None = Field(None, description="MQTT client id (default: fleetmesh-<name>-<random>).")
    username: str | None = Field(None, description="Username (use ${ENV}).")
    password: SecretStr | None = Field(None, description="Password (use ${ENV}; never logged).")
    tls: TLSConfig | None = Field(None, description="TLS settings (CA, client certificate).")
    protocol: Literal["3.1.1", "5"] = Field("3.1.1", description="MQTT protocol version.")
    keepalive: int = Field(30, ge=5, le=65535, description="Keepalive, seconds.")
    clean_session: bool = Field(True, description="Start a clean session on every connect.")
    connect_timeout: float = Field(
        10.0, gt=0, description="Seconds for each step of connecting: TCP connect, TLS handshake, CONNACK."
    )
    max_payload: int = Field(1_048_576, ge=1, description="Larger payloads are rejected, bytes.")
    stale_after: float | None = Field(
        None,
        gt=0,
        description="Seconds without a message before a robot counts a failure "
        "(offline after offline_after of them); none = never.",
    )
    subscriptions: list[SubscriptionConfig] = Field(default_factory=list, description="Topics to map.")
    commands: dict[str, CommandConfig] = Field(
        default_factory=dict, description="Action name (move_to, pause, ..., or a custom name) -> publish."
    )
    profile: Literal["vda5050"] | None = Field(None, description="A built-in profile: vda5050.")
    vda5050: VDA5050Config = Field(default_factory=VDA5050Config, description="Settings of the vda5050 profile.")
    map: MqttMapConfig | None = Field(None, description="A topic carrying the robots' own maps.")

    @field_validator("protocol", mode="before")
    @classmethod
    def _protocol(cls, value: Any) -> Any:
        return {5: "5", 311: "3.1.1", 3.1: "3.1.1", "311": "3.1.1"}.get(value, value)

    @field_validator("broker")
    @classmethod
    def _broker(cls, value: str) -> str:
        return parse_broker_url(value).url

    @property
    def address(self) -> BrokerAddress:
        """The parsed broker URL."""
        return parse_broker_url(self.broker)

    @model_validator(mode="after")
    def _consistent(self) -> MQTTConfig:
        if self.profile is None and not self.subscriptions and self.map is None:
            raise ValueError("give 'subscriptions' (or a profile such as vda5050, or a 'map')")
        if self.profile is None and "vda5050" in self.model_fields_set:
            raise ValueError("the 'vda5050' block needs 'profile: vda5050'")
        for name, cmd in self.commands.items():
            if cmd.reply is not None and cmd.reply.correlate == "mqtt5" and self.protocol != "5":
                raise ValueError(f"commands.{name}: correlate mqtt5 needs protocol 5")
            if name not in ACTION_NAMES and not re.fullmatch(r"[A-Za-z_][\w.-]*", name):
                raise ValueError(f"commands: bad action name {name!r}")
        if self.username is None and self.password is not None:
            raise ValueError("a password needs a username")
        return self
