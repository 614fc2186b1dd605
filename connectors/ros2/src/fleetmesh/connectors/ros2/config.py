"""The ``type: ros2`` connector block: the Zenoh side, the type store, and each robot.

Every model forbids unknown keys. Topic mappings are the gateway's shared
mapping language over the decoded message (a dict of its fields, see
:mod:`.types`); request and goal templates are its ``Template``.
Settings given at the connector level (``transport``, ``profile``,
``topics``, ``commands``...) apply to every robot that does not set its own.
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator, model_validator

from fleetmesh.gateway.sdk import (
    BusConfig,
    ConfigFile,
    ConnectorConfig,
    FieldSpec,
    ReadingSpec,
    StateMapping,
    StrictModel,
    Template,
    keys,
)
from fleetmesh.schemas import ACTION_NAMES

__all__ = [
    "CommandConfig",
    "MapConfig",
    "Nav2Config",
    "RobotConfig",
    "Ros2Config",
    "TopicConfig",
    "Transport",
]

Transport = Literal["rmw_zenoh", "bridge"]

_ROS_NAME = re.compile(r"^/?[A-Za-z_~{][\w/{}~]*$")
_TYPE_NAME = re.compile(r"^\w+/(msg|srv|action)/\w+$")


def _ros_name(value: str) -> str:
    if not _ROS_NAME.match(value) or "//" in value or (value.endswith("/") and value != "/"):
        raise ValueError(f"{value!r} is not a ROS name (like odom, /robot1/odom)")
    return value


def _type_name(value: str, kind: str) -> str:
    m = _TYPE_NAME.match(value)
    if m is None or m.group(1) != kind:
        raise ValueError(f"{value!r} is not a ROS 2 {kind} type (like pkg/{kind}/Name)")
    return value


class TopicConfig(StrictModel):
    """One topic of a robot and what its messages map to."""

    topic: str = Field(..., description="Topic name, relative to the robot's namespace (odom) or absolute (/tf).")
    type: str = Field(..., description="Message type, e.g. nav_msgs/msg/Odometry.")
    state: StateMapping | None = Field(None, description="Mapping of the decoded message into RobotState.")
    telemetry: dict[str, dict[str, ReadingSpec]] | None = Field(
        None, description="Telemetry stream name -> reading name -> field spec."
    )
    transient_local: bool = Field(
        False, description="The publisher is transient local: ask for what it cached when the connector starts."
    )

    @field_validator("topic")
    @classmethod
    def _topic(cls, value: str) -> str:
        return _ros_name(value)

    @field_validator("type")
    @classmethod
    def _type(cls, value: str) -> str:
        return _type_name(value, "msg")

    @model_validator(mode="after")
    def _does_something(self) -> TopicConfig:
        if self.state is None and not self.telemetry:
            raise ValueError("a topic needs state or telemetry")
        return self


class MapConfig(StrictModel):
    """The robot's occupancy grid: nav_msgs/OccupancyGrid, published on the bus as its map."""

    topic: str = Field("map", description="The map topic (transient local: queried when the connector starts).")
    updates: str | None = Field(
        "map_updates", description="map_msgs/OccupancyGridUpdate patches of that map; none to ignore them."
    )
    map_id: str | None = Field(None, description="Map id on the bus (default: <fleet>-<robot id>).")
    max_cells: int = Field(16_000_000, ge=1, description="Larger grids are rejected.")

    @field_validator("topic", "updates")
    @classmethod
    def _names(cls, value: str | None) -> str | None:
        return None if value is None else _ros_name(value)


class CommandConfig(StrictModel):
    """A custom action (or a replacement for a built-in one): a service call, a topic message or an action goal."""

    service: str | None = Field(None, description="Service to call (relative to the namespace).")
    topic: str | None = Field(None, description="Topic to publish one message on.")
    action: str | None = Field(None, description="Action to send a goal to (its result is the reply).")
    type: str = Field(..., description="Type: pkg/srv/X for a service, pkg/msg/X for a topic, pkg/action/X.")
    request: Template = Field(
        default_factory=lambda: Template({}), description="Request, message or goal template (${...} from the command)."
    )
    success: FieldSpec | None = Field(
        None, description="Field of the service response or action result that says it worked (falsy: failed)."
    )
    message: FieldSpec | None = Field(None, description="Field of the response used as the reply message.")
    timeout: float = Field(10.0, gt=0, description="Seconds to wait for the service response.")

    @model_validator(mode="after")
    def _one_target(self) -> CommandConfig:
        given = [k for k in ("service", "topic", "action") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of service, topic or action")
        kind = {"service": "srv", "topic": "msg", "action": "action"}[given[0]]
        _type_name(self.type, kind)
        _ros_name(getattr(self, given[0]))
        return self

    @property
    def target(self) -> str:
        """The service, topic or action name."""
        return self.service or self.topic or self.action or ""


class Nav2Config(StrictModel):
    """Settings of ``profile: nav2``: what a standard Nav2 robot has."""

    pose_topic: Literal["amcl_pose", "odom"] = Field(
        "amcl_pose", description="Where the pose comes from: amcl_pose (map frame) or odom (odom frame)."
    )
    odom: str = Field("odom", description="nav_msgs/Odometry topic (velocity; pose with pose_topic: odom).")
    amcl_pose: str = Field("amcl_pose", description="geometry_msgs/PoseWithCovarianceStamped topic.")
    battery_state: str | None = Field("battery_state", description="sensor_msgs/BatteryState topic; none: no battery.")
    diagnostics: str | None = Field("diagnostics", description="diagnostic_msgs/DiagnosticArray topic (errors).")
    map: MapConfig | None = Field(default_factory=MapConfig, description="The map; none: no map.")
    navigate_to_pose: str = Field("navigate_to_pose", description="The NavigateToPose action.")
    navigate_through_poses: str = Field(
        "navigate_through_poses",
        description="The NavigateThroughPoses action (the custom action "
        "navigate_through_poses, params {poses: [{x, y, theta}, ...]}).",
    )
    cmd_vel: str = Field("cmd_vel", description="geometry_msgs/Twist topic for teleop.")
    frame_id: str = Field("map", description="Frame of move_to goals when the pose names none.")
    behavior_tree: str = Field("", description="Behavior tree for goals (empty: bt_navigator's default).")
    wait_for_completion: bool = Field(
        True, description="move_to replies when the goal ends; false: 'accepted' once Nav2 accepts it."
    )
    teleop_rate: float = Field(10.0, gt=0, le=100, description="cmd_vel messages a second during teleop.")


class RobotSettings(StrictModel):
    """What a robot and the connector block can both set (the robot's own win)."""

    transport: Transport | None = Field(
        None, description="rmw_zenoh (ROS 2 on Zenoh) or bridge (zenoh-bridge-ros2dds)."
    )
    profile: Literal["nav2"] | None = Field(None, description="A built-in profile: nav2.")
    nav2: Nav2Config | None = Field(None, description="Settings of the nav2 profile.")
    bridge_prefix: str | None = Field(
        None, description="Bridge only: the bridge's own namespace, prepended to every key (its 'namespace' option)."
    )
    topics: list[TopicConfig] | None = Field(None, description="Topics to map (besides the profile's).")
    map: MapConfig | None = Field(None, description="The map topic (replaces the profile's).")
    commands: dict[str, CommandConfig] | None = Field(
        None, description="Action name (move_to, velocity, ..., or a custom name) -> service, topic or action."
    )
    presence: Literal["liveliness", "messages"] | None = Field(
        None,
        description="liveliness: online while a node in the namespace holds its token (rmw_zenoh only); "
        "messages: online while messages arrive (default for the bridge).",
    )
    presence_nodes: list[str] | None = Field(
        None, description="With liveliness presence: only these node names count (default: any node)."
    )
    stale_after: float | None = Field(
        None, gt=0, description="With messages presence: seconds without a message before the robot is offline."
    )

    @field_validator("commands")
    @classmethod
    def _names(cls, value: dict[str, CommandConfig] | None) -> dict[str, CommandConfig] | None:
        for name in value or {}:
            if name not in ACTION_NAMES and not re.fullmatch(r"[A-Za-z_][\w.-]*", name):
                raise ValueError(f"bad action name {name!r}")
        return value


class RobotConfig(RobotSettings):
    """One ROS 2 robot: its id on the bus and its namespace on the ROS side."""

    id: str = Field(..., description="Robot id on the bus.")
    namespace: str = Field("/", description="The robot's ROS namespace, e.g. /robot1.")

    @field_validator("id")
    @classmethod
    def _id(cls, value: str) -> str:
        return keys.check_segment(value, "robot id")

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        value = "/" + value.strip("/")
        return _ros_name(value)


class Ros2Config(RobotSettings, ConnectorConfig):
    """ROS 2 robots over Zenoh (rmw_zenoh or zenoh-bridge-ros2dds): topics mapped, Nav2 commanded."""

    type: Literal["ros2"] = "ros2"
    zenoh: BusConfig = Field(
        default_factory=lambda: BusConfig(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]),
        description="The Zenoh session towards the robots (the ROS side's router or bridge, not the fleet bus).",
    )
    distro: Literal["humble", "jazzy"] = Field("jazzy", description="ROS 2 distribution: its type store and hashes.")
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID of the robots (rmw_zenoh keys).")
    messages: dict[str, str] = Field(
        default_factory=dict, description="Extra interfaces: type name -> .msg/.srv/.action text."
    )
    message_files: dict[str, ConfigFile] = Field(
        default_factory=dict,
        description="Extra interfaces: type name -> its .msg/.srv/.action file (relative to the config's folder).",
    )
    max_payload: int = Field(
        64 * 1024 * 1024, ge=1, description="Larger samples and service or action responses are rejected, bytes."
    )
    robots: list[RobotConfig] = Field(..., min_length=1, description="The robots.")

    @model_validator(mode="after")
    def _consistent(self) -> Ros2Config:
        seen: set[str] = set()
        for robot in self.robots:
            if robot.id in seen:
                raise ValueError(f"robot {robot.id!r} is listed twice")
            seen.add(robot.id)
            r = self.settings(robot)
            if r.profile is None and not r.topics and r.map is None:
                raise ValueError(f"robot {robot.id!r}: give topics (or profile: nav2)")
            if r.presence == "liveliness" and r.transport == "bridge":
                raise ValueError(f"robot {robot.id!r}: liveliness presence needs transport rmw_zenoh")
        return self

    def settings(self, robot: RobotConfig) -> RobotConfig:
        """The robot's settings, with the connector's where the robot sets none."""
        inherited = {
            name: getattr(self, name)
            for name in RobotSettings.model_fields
            if getattr(robot, name) is None and getattr(self, name) is not None
        }
        merged = robot.model_copy(update=inherited)
        if merged.transport is None:
            merged = merged.model_copy(update={"transport": "rmw_zenoh"})
        if merged.presence is None:
            merged = merged.model_copy(
                update={"presence": "liveliness" if merged.transport == "rmw_zenoh" else "messages"}
            )
        if merged.presence == "messages" and merged.stale_after is None:
            merged = merged.model_copy(update={"stale_after": 5.0})
        if merged.profile == "nav2" and merged.nav2 is None:
            merged = merged.model_copy(update={"nav2": Nav2Config()})
        return merged

    def definitions(self) -> dict[str, str]:
        """Every extra interface definition, files read."""
        out = dict(self.messages)
        for name, path in self.message_files.items():
            out[name] = path.read_text()
        return out
