"""A platform's side of the bus in Python: latest states, live updates, commands.

Nothing here is needed to use the bus (any Zenoh binding will do; see
docs/keys.md); it is the convenience the CLI and the examples use::

    async with Bus(BusConfig(mode="client", connect=["tcp/127.0.0.1:7447"])) as bus:
        client = FleetClient(bus, platform="wms", token=os.environ["WMS_TOKEN"])
        states = await client.states()
        reply = await client.send("mir", "mir-1", Pause())
"""

from __future__ import annotations

import json
import uuid
from typing import Any

from pydantic import BaseModel, TypeAdapter

from fleetmesh.gateway import keys
from fleetmesh.gateway.contracts.commands import reply, reply_of
from fleetmesh.gateway.infra.bus import Bus, QueryError, encoding_for
from fleetmesh.schemas import Action, Command, CommandReply, CommandStatus, Presence, RobotState

__all__ = ["FleetClient", "parse_action"]

_ACTION = TypeAdapter(Action)


def parse_action(name: str, params: dict[str, Any]) -> BaseModel:
    """Build an action from a name and flat parameters (``x``, ``y``, ``theta`` make a ``move_to`` pose)."""
    params = dict(params)
    if name == "move_to":
        pose = {k: params.pop(k) for k in ("x", "y", "theta", "frame_id") if k in params}
        params.setdefault("pose", pose)
    known = {"move_to", "move_to_goal", "velocity", "pause", "resume", "cancel", "dock", "custom"}
    if name not in known:
        return _ACTION.validate_python({"type": "custom", "name": name, "params": params})
    return _ACTION.validate_python({"type": name, **params})


class FleetClient:
    """Reads robots and sends commands over a :class:`Bus`."""

    def __init__(self, bus: Bus, platform: str | None = None, token: str | None = None):
        self.bus = bus
        self.platform = platform
        self.token = token

    async def states(self, selector: str = keys.ALL_STATES, timeout: float = 3.0) -> dict[str, RobotState]:
        """Latest RobotState of every robot, by key (one get on the gateways' last-value caches)."""
        out = {}
        for msg in await self.bus.get(selector, timeout=timeout):
            try:
                out[msg.key] = msg.model(RobotState)
            except ValueError:
                continue
        return out

    async def presence(self, timeout: float = 3.0) -> dict[str, Presence]:
        """Latest Presence of every robot, by key."""
        return {m.key: m.model(Presence) for m in await self.bus.get(keys.ALL_PRESENCE, timeout=timeout)}

    async def send(
        self, fleet: str, robot_id: str, action: BaseModel, *, timeout: float = 30.0, command_id: str | None = None
    ) -> CommandReply:
        """Send one command and wait for its reply; no answer at all is an ``unreachable`` reply."""
        command = Command(
            id=command_id or uuid.uuid4().hex[:12], robot_id=robot_id, fleet=fleet, action=action, issuer=self.platform
        )  # type: ignore[arg-type]
        attachment = json.dumps({"platform": self.platform, "token": self.token}) if self.platform else None
        try:
            replies = await self.bus.get(
                keys.cmd(fleet, robot_id),
                command.model_dump_json(exclude_none=True),
                timeout=timeout,
                encoding=encoding_for(Command),
                attachment=attachment,
            )
        except QueryError as exc:
            return reply(command, CommandStatus.FAILED, str(exc))
        return reply_of(command, replies)
