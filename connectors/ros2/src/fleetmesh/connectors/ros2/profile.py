"""``profile: nav2``: the topics, map and commands of a standard Nav2 robot, in the shared mapping language.

What the profile maps (each a plain :class:`.TopicConfig`, so a robot's own
``topics`` entry for the same topic replaces it):

- ``amcl_pose`` (or ``odom`` with ``pose_topic: odom``) -> ``pose`` (x, y,
  yaw from the quaternion, frame);
- ``odom`` -> ``velocity`` (linear, lateral, angular);
- ``battery_state`` -> ``battery`` (percentage as a fraction, voltage,
  charging from ``power_supply_status``);
- ``diagnostics`` -> ``errors`` (each status: name, message, level);
- ``map`` and ``map_updates`` -> the robot's map;
- ``move_to`` -> ``navigate_to_pose``, ``velocity`` -> ``cmd_vel``, ``cancel``
  -> the current goal's ``cancel_goal``.
"""

from __future__ import annotations

from typing import Any

from fleetmesh.connectors.ros2.config import Nav2Config, TopicConfig

__all__ = ["nav2_topics"]

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
BATTERY = "sensor_msgs/msg/BatteryState"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"

_POSE: dict[str, Any] = {
    "pose.x": "pose.pose.position.x",
    "pose.y": "pose.pose.position.y",
    "pose.theta": "pose.pose.orientation.yaw",
    "pose.frame_id": {"path": "header.frame_id", "optional": True},
}
_VELOCITY: dict[str, Any] = {
    "velocity.linear": "twist.twist.linear.x",
    "velocity.lateral": "twist.twist.linear.y",
    "velocity.angular": "twist.twist.angular.z",
    # what the connector knows of the robot's goals (moving while one runs): context variables it keeps
    "operational_state": "$operational_state",
    "task_id": {"path": "$task_id", "optional": True},
}
_BATTERY: dict[str, Any] = {
    "battery.percent": {"path": "percentage", "unit": "fraction"},
    "battery.voltage": {"path": "voltage", "optional": True},
    # POWER_SUPPLY_STATUS_CHARGING = 1; unknown, discharging, not charging and full are not charging
    "battery.charging": {"path": "power_supply_status", "map": {1: True}, "default": False},
}
_DIAGNOSTICS: dict[str, Any] = {
    "errors": {
        "path": "status",
        "each": {
            "code": {"path": "name", "type": "str"},
            "message": {"path": "message", "type": "str"},
            # diagnostic_msgs/DiagnosticStatus: OK=0 WARN=1 ERROR=2 STALE=3
            "severity": {
                "path": "level",
                "map": {0: "info", 1: "warning", 2: "fatal", 3: "warning"},
                "default": "warning",
            },
        },
    },
}


def nav2_topics(cfg: Nav2Config) -> list[TopicConfig]:
    """The profile's topic mappings."""
    odom_state = dict(_VELOCITY)
    topics: list[TopicConfig] = []
    if cfg.pose_topic == "odom":
        odom_state.update(_POSE)
    else:
        # amcl publishes amcl_pose transient local (and only when it updates): ask for the last one
        topics.append(
            TopicConfig(
                topic=cfg.amcl_pose,
                type=POSE_COV,
                state=_POSE,  # type: ignore[arg-type]
                transient_local=True,
            )
        )
    topics.append(TopicConfig(topic=cfg.odom, type=ODOMETRY, state=odom_state))  # type: ignore[arg-type]
    if cfg.battery_state:
        topics.append(TopicConfig(topic=cfg.battery_state, type=BATTERY, state=_BATTERY))  # type: ignore[arg-type]
    if cfg.diagnostics:
        topics.append(TopicConfig(topic=cfg.diagnostics, type=DIAGNOSTICS, state=_DIAGNOSTICS))  # type: ignore[arg-type]
    return topics
