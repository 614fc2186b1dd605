"""Who the dashboard acts as: which robots it shows, which it offers commands for, and how it sends them.

Two kinds, one interface (:class:`Access`):

* :class:`BusAccess` (``fleetmesh dashboard``): a platform on the bus, by its id and secret, like
  ``fleetmesh send``; it shows every robot and offers commands unless read-only; each robot's
  gateway checks the credentials and permissions.
* :class:`PlatformAccess` (a platform's ``egress: {type: dashboard}`` in a gateway): the platform's
  configured ``read`` and ``command`` patterns decide what is shown and offered, and commands go
  through the gateway's one command path (:meth:`~fleetmesh.gateway.contracts.egress.EgressContext.command`).

Either way the gateway that serves the robot has the last word: a command it refuses comes back
``rejected`` with its reason.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from fleetmesh.gateway.sdk import Bus, FleetClient
from fleetmesh.schemas import Command, CommandReply, MoveTo, Pose

if TYPE_CHECKING:
    from fleetmesh.gateway.sdk import EgressContext

__all__ = ["Access", "BusAccess", "PlatformAccess"]


class Access(Protocol):
    """What the dashboard may do, as whom."""

    platform: str | None

    @property
    def commands(self) -> bool:
        """Whether this dashboard offers commands at all (False: a read-only page)."""
        ...

    def may_read(self, fleet: str, robot_id: str) -> bool:
        """Whether the robot is shown."""
        ...

    def may_command(self, fleet: str, robot_id: str) -> bool:
        """Whether a site ``move_to`` is offered for the robot."""
        ...

    async def send(self, command: Command) -> CommandReply:
        """Send a command and return its reply."""
        ...


class BusAccess:
    """A platform on the bus by id and secret; read-only (offers no commands) when told so, by default
    when no platform is named."""

    def __init__(
        self,
        bus: Bus,
        platform: str | None = None,
        token: str | None = None,
        read_only: bool | None = None,
        timeout: float = 60.0,
    ):
        self.platform = platform
        self.read_only = platform is None if read_only is None else read_only
        self.timeout = timeout
        self._client = FleetClient(bus, platform, token)

    @property
    def commands(self) -> bool:
        return not self.read_only

    def may_read(self, fleet: str, robot_id: str) -> bool:
        return True

    def may_command(self, fleet: str, robot_id: str) -> bool:
        return not self.read_only

    async def send(self, command: Command) -> CommandReply:
        return await self._client.send(
            command.fleet, command.robot_id, command.action, timeout=self.timeout, command_id=command.id
        )


class PlatformAccess:
    """A platform of the gateway this dashboard runs in: its own permissions, checked by the gateway."""

    def __init__(self, context: EgressContext):
        self.context = context
        self.platform: str | None = context.platform.id

    def _probe(self, fleet: str, robot_id: str) -> Command:
        return Command(id="probe", fleet=fleet, robot_id=robot_id, action=MoveTo(pose=Pose()))

    @property
    def commands(self) -> bool:
        actions = self.context.platform.actions
        return bool(self.context.platform.command) and (actions is None or "move_to" in actions)

    def may_read(self, fleet: str, robot_id: str) -> bool:
        return self.context.may_read(fleet, robot_id)

    def may_command(self, fleet: str, robot_id: str) -> bool:
        if not self.commands:
            return False
        return self.context.permitted(self._probe(fleet, robot_id)) is None

    async def send(self, command: Command) -> CommandReply:
        return await self.context.command(command)
