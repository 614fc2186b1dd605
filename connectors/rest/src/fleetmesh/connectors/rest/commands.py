"""Commands as HTTP requests: render the configured request, send it, read the robot's answer."""

from __future__ import annotations

import json
from typing import Any

from fleetmesh.connectors.rest.client import HttpReply, clip, describe_body
from fleetmesh.connectors.rest.config import CommandConfig
from fleetmesh.connectors.rest.errors import RequestError, RequestTimeout, RobotUnreachable
from fleetmesh.connectors.rest.link import RobotLink
from fleetmesh.gateway.sdk import MappingError, RobotHandle, command_context, compile_mapping, reply
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import action_name

__all__ = ["CommandRunner"]


class CommandRunner:
    """Carries out commands on robots from the ``commands`` table (action name -> request)."""

    def __init__(self, commands: dict[str, CommandConfig]):
        self.commands = commands
        self._messages = {
            name: compile_mapping({"message": c.message}) for name, c in commands.items() if c.message is not None
        }

    async def run(self, robot: RobotHandle, link: RobotLink | None, command: Command) -> CommandReply:
        """One command to ``robot`` (``link`` is None for a robot known from pushes only); every outcome
        is an explicit reply."""
        name = action_name(command.action)
        spec = self.commands.get(name)
        if spec is None:
            known = ", ".join(sorted(self.commands)) or "none"
            return reply(
                command, CommandStatus.REJECTED, f"action {name!r} is not supported here (configured: {known})"
            )
        if link is None or link.client is None:
            return reply(
                command, CommandStatus.REJECTED, f"{robot.fleet}/{robot.robot_id} has no base_url to send commands to"
            )
        ctx = command_context(command, link.vars)
        try:
            path = str(spec.path.render(ctx))
            body = spec.body.render(ctx) if spec.body is not None else None
        except (MappingError, ValueError, TypeError) as exc:
            return reply(command, CommandStatus.REJECTED, f"cannot build the {name} request: {exc}")
        try:
            answer: HttpReply = await link.request(spec.method, path, body)
        except RequestTimeout as exc:
            return reply(command, CommandStatus.TIMEOUT, str(exc))
        except RobotUnreachable as exc:
            link.failed(exc)
            return reply(command, CommandStatus.UNREACHABLE, str(exc))
        except RequestError as exc:
            return reply(command, CommandStatus.FAILED, str(exc))
        if answer.status in spec.success:
            status = CommandStatus.ACCEPTED if spec.outcome == "accepted" else CommandStatus.SUCCEEDED
            return reply(command, status, self._success_message(name, spec, answer))
        said = describe_body(answer, spec.error_message)
        text = f"{spec.method} {answer.url}: HTTP {answer.status}" + (f": {said}" if said else "")
        if 400 <= answer.status < 500:
            return reply(command, CommandStatus.REJECTED, f"robot refused: {text}")
        return reply(command, CommandStatus.FAILED, f"robot failed: {text}")

    def _success_message(self, name: str, spec: CommandConfig, answer: HttpReply) -> str:
        mapping = self._messages.get(name)
        if mapping is not None:
            doc: Any
            try:
                doc = json.loads(answer.body) if answer.body.strip() else None
            except (ValueError, UnicodeDecodeError):
                doc = None
            if doc is not None:
                try:
                    value = mapping(doc).get("message")
                except MappingError:
                    value = None
                if value not in (None, ""):
                    return clip(str(value))
        return f"{spec.method} {answer.url}: HTTP {answer.status}"
