"""A ROS 2 robot's commands: Nav2 goals, teleop on cmd_vel, cancel, and configured services, topics, actions.

``move_to`` sends a NavigateToPose goal (the custom action
``navigate_through_poses`` with ``params.poses`` a NavigateThroughPoses goal):
rejected when Nav2 refuses it;
while it runs, its feedback is published as the ``navigation`` telemetry
stream and the state says ``moving`` with the command's id as ``task_id``;
the reply is ``succeeded`` when the goal succeeds, ``failed`` when it is
aborted or canceled. ``cancel`` cancels the goals this connector started
(every goal of the action when it started none). ``velocity`` publishes
geometry_msgs/Twist on ``cmd_vel`` at ``teleop_rate`` for its duration, then a
zero Twist. A configured command renders its template from the command and
calls the service, publishes on the topic, or runs the action.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Mapping
from typing import Any

from pydantic import ValidationError

from fleetmesh.connectors.ros2.actions import ActionClient, GoalOutcome, GoalStatus
from fleetmesh.connectors.ros2.config import CommandConfig, Nav2Config, RobotConfig
from fleetmesh.connectors.ros2.endpoints import Endpoints
from fleetmesh.connectors.ros2.errors import EncodeError, ServiceError
from fleetmesh.connectors.ros2.interfaces import NAVIGATE_THROUGH_POSES, NAVIGATE_TO_POSE
from fleetmesh.gateway.sdk import MappingError, RobotHandle, command_context, compile_mapping, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus, Pose, Reading, Telemetry
from fleetmesh.schemas.models import Cancel, Custom, MoveTo, Teleop, action_name

__all__ = ["RobotCommands"]

TWIST = "geometry_msgs/msg/Twist"
ROUTE = "navigate_through_poses"
"""The custom action a nav2 robot takes for a route: ``params.poses`` through NavigateThroughPoses."""
_CALL_TIMEOUT = 10.0
_RESULT_TIMEOUT = 24 * 3600.0
"""get_result is answered when the goal ends; the command's own deadline bounds the wait."""
_ROBOT_TEXT = 500
"""Characters of a robot's own text (a service's message, a result's error_msg) kept in a reply."""


def _cut(text: str) -> str:
    """A robot's text for a reply: at most ``_ROBOT_TEXT`` characters (a response may be megabytes)."""
    return text if len(text) <= _ROBOT_TEXT else f"{text[:_ROBOT_TEXT]}... (cut)"


def _seconds(duration: Mapping[str, Any]) -> float:
    return float(duration.get("sec", 0)) + float(duration.get("nanosec", 0)) * 1e-9


class RobotCommands:
    """The commands one robot takes."""

    def __init__(self, cfg: RobotConfig, robot: RobotHandle, endpoints: Endpoints):
        self.robot = robot
        self.endpoints = endpoints
        self.custom = dict(cfg.commands or {})
        self.nav2: Nav2Config | None = cfg.nav2 if cfg.profile == "nav2" else None
        self.navigate = (
            ActionClient(endpoints, self.nav2.navigate_to_pose, NAVIGATE_TO_POSE, on_reject=robot.reject)
            if self.nav2 is not None
            else None
        )
        self.route = (
            ActionClient(endpoints, self.nav2.navigate_through_poses, NAVIGATE_THROUGH_POSES, on_reject=robot.reject)
            if self.nav2 is not None
            else None
        )
        self.actions: dict[str, ActionClient] = {
            name: ActionClient(endpoints, c.target, c.type, on_reject=robot.reject)
            for name, c in self.custom.items()
            if c.action is not None
        }
        self._checks = {
            name: (
                compile_mapping({"v": c.success}) if c.success is not None else None,
                compile_mapping({"v": c.message}) if c.message is not None else None,
            )
            for name, c in self.custom.items()
        }
        self.goals: dict[bytes, tuple[str, ActionClient]] = {}
        """Goal id -> (command id, its action), for the goals this connector sent that have not ended."""
        robot.vars.update(operational_state="idle", task_id=None)
        self._background: set[asyncio.Future[Any]] = set()

    def start(self) -> None:
        """Subscribe the actions' feedback."""
        for client in [self.navigate, self.route, *self.actions.values()]:
            if client is not None:
                client.start()

    async def handle(self, command: Command) -> CommandReply:
        """Carry out one command."""
        name = action_name(command.action)
        if name in self.custom:
            return await self._custom(name, self.custom[name], command)
        if self.nav2 is not None:
            if isinstance(command.action, MoveTo):
                return await self._move_to(command, command.action)
            if isinstance(command.action, Custom) and name == ROUTE:
                return await self._route(command, command.action)
            if isinstance(command.action, Teleop):
                return await self._teleop(command, command.action, self.nav2)
            if isinstance(command.action, Cancel):
                return await self._cancel(command)
        known = sorted({*self.custom, *(("move_to", "velocity", "cancel", ROUTE) if self.nav2 else ())})
        return reply(
            command,
            CommandStatus.REJECTED,
            f"action {name!r} is not configured (configured: {', '.join(known) or 'none'})",
        )

    # ------------------------------------------------------------------ Nav2

    def _pose_stamped(self, pose: Pose) -> dict[str, Any]:
        assert self.nav2 is not None
        sec, nsec = divmod(time.time_ns(), 1_000_000_000)
        return {
            "header": {"frame_id": pose.frame_id or self.nav2.frame_id, "stamp": {"sec": sec, "nanosec": nsec}},
            "pose": {"position": {"x": pose.x, "y": pose.y}, "orientation": {"yaw": pose.theta}},
        }

    async def _move_to(self, command: Command, action: MoveTo) -> CommandReply:
        assert self.nav2 is not None and self.navigate is not None
        goal = {"pose": self._pose_stamped(action.pose), "behavior_tree": self.nav2.behavior_tree}
        return await self._navigate(command, self.navigate, goal, "navigate_to_pose")

    async def _route(self, command: Command, action: Custom) -> CommandReply:
        """The custom action ``navigate_through_poses``: ``params.poses``, a list of poses, as one goal."""
        assert self.nav2 is not None and self.route is not None
        raw = action.params.get("poses")
        try:
            poses = [Pose.model_validate(p) for p in raw] if isinstance(raw, list) and raw else None
        except ValidationError as exc:
            return reply(command, CommandStatus.REJECTED, f"bad pose in params.poses: {exc.errors()[0]['msg']}")
        if poses is None:
            return reply(command, CommandStatus.REJECTED, "params.poses must be a non-empty list of poses")
        goal = {"poses": [self._pose_stamped(p) for p in poses], "behavior_tree": self.nav2.behavior_tree}
        return await self._navigate(command, self.route, goal, ROUTE)

    async def _navigate(self, command: Command, client: ActionClient, goal: dict[str, Any], what: str) -> CommandReply:
        assert self.nav2 is not None
        try:
            goal_id, accepted = await client.send_goal(goal, _CALL_TIMEOUT)
        except EncodeError as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build the goal: {exc}")
        except ServiceError as exc:
            return self._service_failure(command, exc)
        if not accepted:
            return reply(command, CommandStatus.REJECTED, "Nav2 rejected the goal")
        self._goal_started(goal_id, command.id, client)
        if not self.nav2.wait_for_completion:
            task = asyncio.ensure_future(self._finish(goal_id, client))
            self._background.add(task)  # held: the loop keeps only a weak reference to a task
            task.add_done_callback(self._background.discard)
            return reply(command, CommandStatus.ACCEPTED, f"Nav2 accepted goal {goal_id.hex()}")
        return self._outcome(command, await self._finish(goal_id, client), what)

    def _goal_started(self, goal_id: bytes, command_id: str, client: ActionClient) -> None:
        self.goals[goal_id] = (command_id, client)
        client.feedback[goal_id] = self._feedback
        self._activity("moving", command_id)

    async def _finish(self, goal_id: bytes, client: ActionClient) -> GoalOutcome | ServiceError:
        try:
            return await client.result(goal_id, _RESULT_TIMEOUT)
        except ServiceError as exc:
            return exc
        finally:
            client.feedback.pop(goal_id, None)
            self.goals.pop(goal_id, None)
            if not self.goals:
                self._activity("idle", None)

    def _activity(self, state: str, task_id: str | None) -> None:
        """What the robot does, as the state's ``operational_state`` and ``task_id`` (now, and in every
        state the profile maps from then on: ``$operational_state``, ``$task_id``)."""
        self.robot.vars.update(operational_state=state, task_id=task_id)
        self.robot.update({"operational_state": state, "task_id": task_id})

    def _feedback(self, feedback: dict[str, Any]) -> None:
        """Nav2's feedback as the ``navigation`` telemetry stream: the goal's progress (a NaN or infinite
        distance is a ``non_finite`` rejection)."""
        distance = float(feedback.get("distance_remaining", 0.0))
        if not math.isfinite(distance):
            self.robot.reject("non_finite", f"navigation feedback: distance_remaining is {distance}")
            return
        readings = [
            Reading(name="distance_remaining", value=distance, unit="m"),
            Reading(name="navigation_time", value=_seconds(feedback.get("navigation_time", {})), unit="s"),
            Reading(
                name="estimated_time_remaining", value=_seconds(feedback.get("estimated_time_remaining", {})), unit="s"
            ),
            Reading(name="recoveries", value=int(feedback.get("number_of_recoveries", 0))),
        ]
        self.robot.publish_telemetry(
            Telemetry(robot_id=self.robot.robot_id, fleet=self.robot.fleet, name="navigation", readings=readings)
        )

    def _outcome(
        self, command: Command, outcome: GoalOutcome | ServiceError, what: str, name: str | None = None
    ) -> CommandReply:
        if isinstance(outcome, ServiceError):
            return self._service_failure(command, outcome)
        detail = ""
        result = outcome.result
        if isinstance(result, dict) and result.get("error_code"):
            detail = f": error {result['error_code']} {_cut(str(result.get('error_msg', '')))}".rstrip()
        if outcome.status is GoalStatus.SUCCEEDED:
            if name is not None:
                return self._judge(command, name, result, f"{what} succeeded")
            return reply(command, CommandStatus.SUCCEEDED, f"{what} succeeded")
        if outcome.status is GoalStatus.CANCELED:
            return reply(command, CommandStatus.FAILED, f"{what} was canceled")
        if outcome.status is GoalStatus.ABORTED:
            return reply(command, CommandStatus.FAILED, f"{what} was aborted{detail}")
        return reply(command, CommandStatus.FAILED, f"{what} ended with status {outcome.status.name.lower()}")

    async def _cancel(self, command: Command) -> CommandReply:
        assert self.navigate is not None
        targets: list[tuple[bytes | None, ActionClient]] = [(g, c) for g, (_, c) in self.goals.items()] or [
            (None, self.navigate)
        ]
        canceling = 0
        try:
            for goal_id, client in targets:
                code, n = await client.cancel(goal_id, _CALL_TIMEOUT)
                if code not in (0, 3):  # ERROR_NONE, or ERROR_GOAL_TERMINATED: it ended meanwhile
                    return reply(command, CommandStatus.FAILED, f"cancel_goal returned {code}")
                canceling += n
        except ServiceError as exc:
            return self._service_failure(command, exc)
        return reply(command, CommandStatus.SUCCEEDED, f"canceling {canceling} goal(s)")

    async def _teleop(self, command: Command, action: Teleop, nav2: Nav2Config) -> CommandReply:
        period = 1.0 / nav2.teleop_rate
        twist = {"linear": {"x": action.linear}, "angular": {"z": action.angular}}
        end = time.monotonic() + action.duration
        sent = 0
        try:
            while time.monotonic() < end:
                self.endpoints.publish(nav2.cmd_vel, TWIST, twist)
                sent += 1
                await asyncio.sleep(min(period, max(0.0, end - time.monotonic())))
        finally:  # stop the robot whatever happened, a deadline too
            with contextlib.suppress(Exception):
                self.endpoints.publish(nav2.cmd_vel, TWIST, {})
        return reply(command, CommandStatus.SUCCEEDED, f"{sent} cmd_vel messages over {action.duration:g} s, then zero")

    # ------------------------------------------------------------------ configured commands

    async def _custom(self, name: str, cfg: CommandConfig, command: Command) -> CommandReply:
        ctx = command_context(command, self.robot.vars)
        try:
            value = cfg.request.render(ctx)
        except MappingError as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build {name!r}: {exc}")
        if not isinstance(value, Mapping):
            return reply(command, CommandStatus.REJECTED, f"cannot build {name!r}: the template is not a mapping")
        try:
            if cfg.topic is not None:
                self.endpoints.publish(cfg.topic, cfg.type, value)
                return reply(command, CommandStatus.ACCEPTED, f"published on {self.endpoints.name(cfg.topic)}")
            if cfg.service is not None:
                response = await self.endpoints.call(
                    cfg.service, cfg.type, f"{cfg.type}_Request", f"{cfg.type}_Response", value, cfg.timeout
                )
                return self._judge(command, name, response, f"{self.endpoints.name(cfg.service)} answered")
            client = self.actions[name]
            goal_id, accepted = await client.send_goal(dict(value), cfg.timeout)
        except EncodeError as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build {name!r}: {exc}")
        except ServiceError as exc:
            return self._service_failure(command, exc)
        if not accepted:
            return reply(command, CommandStatus.REJECTED, f"{cfg.target} rejected the goal")
        self._goal_started(goal_id, command.id, client)
        return self._outcome(command, await self._finish(goal_id, client), cfg.target, name)

    def _judge(self, command: Command, name: str, response: dict[str, Any], done: str) -> CommandReply:
        success, message = self._checks[name]
        try:
            text = _cut(str(message(response).get("v", ""))) if message is not None else ""
            ok = bool(success(response).get("v")) if success is not None else True
        except MappingError as exc:
            return reply(command, CommandStatus.FAILED, f"unreadable response: {exc}")
        return reply(command, CommandStatus.SUCCEEDED if ok else CommandStatus.FAILED, text or done)

    @staticmethod
    def _service_failure(command: Command, exc: ServiceError) -> CommandReply:
        status = CommandStatus.TIMEOUT if exc.no_reply else CommandStatus.FAILED
        return reply(command, status, str(exc))
