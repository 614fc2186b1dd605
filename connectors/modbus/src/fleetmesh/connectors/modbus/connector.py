"""The ``modbus`` connector: polls Modbus TCP devices through profiles and writes their commands."""

from __future__ import annotations

from typing import Any

from fleetmesh.connectors.modbus.config import ModbusConfig
from fleetmesh.connectors.modbus.device import Device
from fleetmesh.connectors.modbus.errors import EncodeError
from fleetmesh.connectors.modbus.link import Link
from fleetmesh.connectors.modbus.pymodbus_log import route_pymodbus_log
from fleetmesh.gateway.sdk import (
    Connector,
    ConnectorContext,
    MappingError,
    Poller,
    RobotHandle,
    command_context,
    reply,
)
from fleetmesh.schemas import Command, CommandReply, CommandStatus
from fleetmesh.schemas.models import action_name

__all__ = ["ModbusConnector"]

_STATUS = {"succeeded": CommandStatus.SUCCEEDED, "rejected": CommandStatus.REJECTED, "failed": CommandStatus.FAILED}


class ModbusConnector(Connector[ModbusConfig]):
    """Modbus TCP devices: one poll task per device (the gateway's :class:`Poller`), one connection per
    ``host:port``.

    ``async with ModbusConnector(config) as c`` closes the connections on exit.
    """

    type_name = "modbus"
    protocol = "modbus"
    Config = ModbusConfig

    def __init__(self, config: ModbusConfig):
        super().__init__(config)
        self.links: dict[tuple[str, int], Link] = {}
        self.devices: dict[tuple[str, str], Device] = {}

    def _link(self, host: str, port: int) -> Link:
        link = self.links.get((host, port))
        if link is None:
            cfg = self.config
            link = Link(host, port, timeout=cfg.timeout, retries=cfg.retries, backoff=cfg.backoff)
            self.links[(host, port)] = link
        return link

    async def run(self, context: ConnectorContext) -> None:
        cfg = self.config
        route_pymodbus_log(context.ratelog.interval)
        await self.close()
        self.devices = {}
        for dev, profile in cfg.device_profiles():
            robot = context.robot(dev.id, dev.fleet)
            period = cfg.period if dev.period is None else dev.period
            self.devices[(robot.fleet, robot.robot_id)] = Device(
                dev, profile, self._link(dev.host, dev.port), robot, period=period, backoff=cfg.backoff
            )
        poller = Poller()
        for device in self.devices.values():
            poller.add(device.target)
        try:
            await poller.run()
        finally:
            await self.close()

    def actions_of(self, robot: RobotHandle) -> list[str] | None:
        """The plans of the device's profile."""
        device = self.devices.get((robot.fleet, robot.robot_id))
        return list(device.profile.plans) if device is not None else None

    async def handle_command(self, robot: RobotHandle, command: Command) -> CommandReply:
        device = self.devices.get((robot.fleet, robot.robot_id))
        if device is None:
            return reply(command, CommandStatus.UNREACHABLE, f"{robot.fleet}/{robot.robot_id} is not polled")
        name = action_name(command.action)
        plan = device.profile.plans.get(name)
        if plan is None:
            known = ", ".join(device.profile.plans) or "none"
            return reply(
                command,
                CommandStatus.REJECTED,
                f"{device.config.profile} does not support {name!r} (it supports: {known})",
            )
        try:
            values = plan.encode(command_context(command, robot.vars))
        except (MappingError, EncodeError) as exc:
            return reply(command, CommandStatus.REJECTED, f"{name}: {exc}")
        outcome = await plan.execute(device.link, device.unit, values)
        return reply(command, _STATUS[outcome.status], outcome.message)

    def stats(self) -> dict[str, Any]:
        """Per device: polls, and the request counters of its connection."""
        return {
            f"{fleet}/{rid}": {
                "polls": d.polls,
                "blocks": len(d.profile.blocks),
                "endpoint": f"{d.config.host}:{d.config.port}",
                "unit": d.unit,
                **d.link.stats.as_dict(),
            }
            for (fleet, rid), d in self.devices.items()
        }

    async def close(self) -> None:
        for link in self.links.values():
            await link.close()
