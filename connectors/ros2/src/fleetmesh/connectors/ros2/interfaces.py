"""Interface definitions the connector needs beyond rosbags' stores, and rosidl's composition rules.

``.srv`` and ``.action`` text is split and composed into the message types
rosidl generates (see :func:`interface_definitions`), so a service or action
given in the config is (de)serialized and hashed like the robot's own.
"""

from __future__ import annotations

import re

__all__ = ["NAVIGATE_THROUGH_POSES", "NAVIGATE_TO_POSE", "interface_definitions", "standard_definitions"]

NAVIGATE_TO_POSE = "nav2_msgs/action/NavigateToPose"
NAVIGATE_THROUGH_POSES = "nav2_msgs/action/NavigateThroughPoses"

_SEPARATOR = re.compile(r"^---\s*$", re.MULTILINE)

_NAV2_GOAL = "geometry_msgs/PoseStamped pose\nstring behavior_tree\n"
_NAV2_ROUTE = "geometry_msgs/PoseStamped[] poses\nstring behavior_tree\n"
"""NavigateThroughPoses' goal up to Jazzy (Kilted made it a nav2_msgs/PoseStampedArray)."""
_NAV2_FEEDBACK = """geometry_msgs/PoseStamped current_pose
builtin_interfaces/Duration navigation_time
builtin_interfaces/Duration estimated_time_remaining
int16 number_of_recoveries
float32 distance_remaining
"""
_NAV2_RESULT = {
    "humble": "std_msgs/Empty result\n",
    "jazzy": "uint16 NONE=0\nuint16 UNKNOWN=9000\nuint16 error_code\nstring error_msg\n",
}
"""What Nav2's NavigateToPose and NavigateThroughPoses results hold on each distro (the hash the robot
advertises wins, see
:mod:`.graph`)."""

_CANCEL_GOAL = """action_msgs/GoalInfo goal_info
---
int8 ERROR_NONE=0
int8 ERROR_REJECTED=1
int8 ERROR_UNKNOWN_GOAL_ID=2
int8 ERROR_GOAL_TERMINATED=3
int8 return_code
action_msgs/GoalInfo[] goals_canceling
"""

_GRID_UPDATE = """std_msgs/Header header
int32 x
int32 y
uint32 width
uint32 height
int8[] data
"""


def _parts(text: str, count: int, typename: str) -> list[str]:
    parts = _SEPARATOR.split(text)
    if len(parts) != count:
        raise ValueError(f"{typename}: expected {count} sections separated by '---', got {len(parts)}")
    return [p.strip() + "\n" for p in parts]


def _service(name: str, request: str, response: str, distro: str) -> dict[str, str]:
    out = {f"{name}_Request": request, f"{name}_Response": response}
    if distro != "humble":  # the description rmw_zenoh hashes (service_msgs exists from Iron on)
        out[f"{name}_Event"] = (
            f"service_msgs/ServiceEventInfo info\n{name}_Request[<=1] request\n{name}_Response[<=1] response\n"
        )
        out[name] = f"{name}_Request request_message\n{name}_Response response_message\n{name}_Event event_message\n"
    return out


def interface_definitions(typename: str, text: str, distro: str) -> dict[str, str]:
    """Message definitions (typename -> ``.msg`` text) for a ``.msg``, ``.srv`` or ``.action`` text.

    ``pkg/srv/X`` gives ``X_Request``, ``X_Response`` (and ``X_Event`` and ``X``
    for hashing); ``pkg/action/X`` gives ``X_Goal``, ``X_Result``,
    ``X_Feedback``, ``X_FeedbackMessage`` and the services ``X_SendGoal`` and
    ``X_GetResult``, as rosidl generates them.
    """
    kind = typename.split("/")[1] if typename.count("/") == 2 else ""
    if kind == "srv":
        request, response = _parts(text, 2, typename)
        return _service(typename, request, response, distro)
    if kind == "action":
        goal, result, feedback = _parts(text, 3, typename)
        out = {
            f"{typename}_Goal": goal,
            f"{typename}_Result": result,
            f"{typename}_Feedback": feedback,
            f"{typename}_FeedbackMessage": (f"unique_identifier_msgs/UUID goal_id\n{typename}_Feedback feedback\n"),
        }
        out.update(
            _service(
                f"{typename}_SendGoal",
                f"unique_identifier_msgs/UUID goal_id\n{typename}_Goal goal\n",
                "bool accepted\nbuiltin_interfaces/Time stamp\n",
                distro,
            )
        )
        out.update(
            _service(
                f"{typename}_GetResult",
                "unique_identifier_msgs/UUID goal_id\n",
                f"int8 status\n{typename}_Result result\n",
                distro,
            )
        )
        return out
    if kind == "msg":
        return {typename: text}
    raise ValueError(f"not a ROS 2 interface name: {typename!r} (pkg/msg/X, pkg/srv/X or pkg/action/X)")


def standard_definitions(distro: str) -> dict[str, str]:
    """Nav2's NavigateToPose and NavigateThroughPoses, action_msgs' CancelGoal and map_msgs'
    OccupancyGridUpdate."""
    out: dict[str, str] = {"map_msgs/msg/OccupancyGridUpdate": _GRID_UPDATE}
    out.update(interface_definitions("action_msgs/srv/CancelGoal", _CANCEL_GOAL, distro))
    out.update(
        interface_definitions(NAVIGATE_TO_POSE, f"{_NAV2_GOAL}---\n{_NAV2_RESULT[distro]}---\n{_NAV2_FEEDBACK}", distro)
    )
    out.update(
        interface_definitions(
            NAVIGATE_THROUGH_POSES,
            f"{_NAV2_ROUTE}---\n{_NAV2_RESULT[distro]}---\n{_NAV2_FEEDBACK}int16 number_of_poses_remaining\n",
            distro,
        )
    )
    return out
