"""A ROS 2 action client over Zenoh: the services and topic an action is made of.

An action ``A`` of type ``pkg/action/X`` is ``A/_action/send_goal``
(``X_SendGoal``), ``A/_action/get_result`` (``X_GetResult``, answered when the
goal ends), ``A/_action/cancel_goal`` (``action_msgs/srv/CancelGoal``) and the
topics ``A/_action/feedback`` (``X_FeedbackMessage``) and ``A/_action/status``;
rmw_zenoh and the bridge expose them under the same names, each with its own
key layout (:class:`.Endpoints`).
"""

from __future__ import annotations

import enum
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleetmesh.connectors.ros2.endpoints import Endpoints
from fleetmesh.connectors.ros2.errors import DecodeError
from fleetmesh.connectors.ros2.link import Sample

__all__ = ["ActionClient", "GoalOutcome", "GoalStatus"]

CANCEL_GOAL = "action_msgs/srv/CancelGoal"


class GoalStatus(enum.IntEnum):
    """action_msgs/msg/GoalStatus values."""

    UNKNOWN = 0
    ACCEPTED = 1
    EXECUTING = 2
    CANCELING = 3
    SUCCEEDED = 4
    CANCELED = 5
    ABORTED = 6


@dataclass(frozen=True, slots=True)
class GoalOutcome:
    """How a goal ended: its final status and the decoded result."""

    status: GoalStatus
    result: dict[str, Any]


FeedbackHandler = Callable[[dict[str, Any]], None]


def _uuid(goal_id: bytes) -> dict[str, Any]:
    return {"uuid": list(goal_id)}


class ActionClient:
    """Goals to one action of one robot."""

    def __init__(self, endpoints: Endpoints, name: str, action_type: str, *, on_reject: Callable[[str, str], None]):
        self.endpoints = endpoints
        self.name = name
        self.type = action_type
        self.on_reject = on_reject
        self.feedback: dict[bytes, FeedbackHandler] = {}
        self._decode_feedback = endpoints.types.decoder(f"{action_type}_FeedbackMessage")
        self._sub: Any = None

    def start(self) -> None:
        """Subscribe the feedback topic."""
        ep = self.endpoints
        self._sub = ep.link.subscribe(
            ep.key(f"{self.name}/_action/feedback", f"{self.type}_FeedbackMessage", subscribe=True), self._on_feedback
        )

    def _on_feedback(self, sample: Sample) -> None:
        """A feedback message: to its goal's handler; over ``max_payload`` (``too_large``, before decoding) or
        not CDR of the type (``bad_cdr``), told to ``on_reject(category, detail)``."""
        if not self.feedback:
            return
        limit = self.endpoints.max_payload
        if len(sample.payload) > limit:
            self.on_reject("too_large", f"{self.name} feedback: {len(sample.payload)} bytes (max_payload {limit})")
            return
        try:
            msg = self._decode_feedback(sample.payload)
        except DecodeError as exc:
            self.on_reject("bad_cdr", f"{self.name} feedback: {exc}")
            return
        handler = self.feedback.get(bytes(msg["goal_id"]["uuid"]))
        if handler is not None:
            handler(msg["feedback"])

    async def send_goal(self, goal: dict[str, Any], timeout: float) -> tuple[bytes, bool]:
        """Send a goal; returns its id and whether the server accepted it."""
        goal_id = secrets.token_bytes(16)
        t = self.type
        response = await self.endpoints.call(
            f"{self.name}/_action/send_goal",
            f"{t}_SendGoal",
            f"{t}_SendGoal_Request",
            f"{t}_SendGoal_Response",
            {"goal_id": _uuid(goal_id), "goal": goal},
            timeout,
        )
        return goal_id, bool(response["accepted"])

    async def result(self, goal_id: bytes, timeout: float) -> GoalOutcome:
        """Wait for the goal's end (the server answers get_result then)."""
        t = self.type
        response = await self.endpoints.call(
            f"{self.name}/_action/get_result",
            f"{t}_GetResult",
            f"{t}_GetResult_Request",
            f"{t}_GetResult_Response",
            {"goal_id": _uuid(goal_id)},
            timeout,
        )
        try:
            status = GoalStatus(int(response["status"]))
        except ValueError:
            status = GoalStatus.UNKNOWN
        return GoalOutcome(status, response["result"])

    async def cancel(self, goal_id: bytes | None, timeout: float) -> tuple[int, int]:
        """Cancel one goal (or, with None, every goal of the action); returns (return_code, goals canceling)."""
        # a zero id with a zero stamp cancels every goal; an id with a zero stamp exactly that goal
        info = {"goal_id": _uuid(goal_id or bytes(16)), "stamp": {"sec": 0, "nanosec": 0}}
        response = await self.endpoints.call(
            f"{self.name}/_action/cancel_goal",
            CANCEL_GOAL,
            f"{CANCEL_GOAL}_Request",
            f"{CANCEL_GOAL}_Response",
            {"goal_info": info},
            timeout,
        )
        return int(response["return_code"]), len(response["goals_canceling"])
