"""One polled device: read its blocks, decode the fields, feed the mapping (the gateway's poller keeps
its period and tracks its reachability)."""

from __future__ import annotations

from typing import Any

from fleetmesh.connectors.modbus.config import DeviceConfig
from fleetmesh.connectors.modbus.errors import ModbusBadResponse, ModbusExceptionResponse
from fleetmesh.connectors.modbus.link import Link
from fleetmesh.connectors.modbus.profile import Profile
from fleetmesh.gateway.sdk import BackoffConfig, PollTarget, Reachability, RobotHandle

__all__ = ["Device"]


class Device:
    """A device on a :class:`Link`, polled every ``period`` seconds through its profile (:attr:`target`,
    run by the connector's :class:`Poller`)."""

    def __init__(
        self,
        config: DeviceConfig,
        profile: Profile,
        link: Link,
        robot: RobotHandle,
        *,
        period: float,
        backoff: BackoffConfig,
    ):
        self.config = config
        self.profile = profile
        self.link = link
        self.robot = robot
        self.unit = config.unit
        self.period = period
        self.polls = 0
        self._blocks = profile.blocks
        self._state = profile.state_normalizer
        self._telemetry = profile.telemetry_normalizer
        self.where = f"modbus {config.host}:{config.port} unit {config.unit}"
        self.target = PollTarget(
            Reachability(robot, backoff), self.poll_once, period, name=f"modbus {robot.prefix}", label=self.where
        )

    async def poll(self) -> dict[str, Any]:
        """Read every block once: the decoded fields by name.

        A block answered with a request-level exception (illegal address...) or
        not to its request (:class:`ModbusBadResponse`: another function code or
        number of values) is counted as a reject and its fields are left out; the other blocks still
        count. Raises :class:`ModbusUnreachable` (or a device-level
        :class:`ModbusExceptionResponse`) when the device cannot serve.
        """
        doc: dict[str, Any] = {}
        link, unit = self.link, self.unit
        for block in self._blocks:
            try:
                data = await link.read(block.table, block.address, block.count, unit)
            except ModbusExceptionResponse as exc:
                if exc.device_down:
                    raise
                self.robot.reject(exc.name, f"{exc}; fields {', '.join(block.names)} left out", counted=True)
                continue
            except ModbusBadResponse as exc:
                self.robot.reject(exc.category, f"{exc}; fields {', '.join(block.names)} left out", counted=True)
                continue
            for name, offset, decode in block.fields:
                doc[name] = decode(data, offset)
        return doc

    async def poll_once(self) -> None:
        """One poll: online and its map ingested when it answers; raises (for the poller to count a
        failure) when it does not."""
        doc = await self.poll()
        self.polls += 1
        robot = self.robot
        robot.set_online(self.where)
        if doc:
            # each poll reads the whole map: its state replaces the last one, nothing stale survives
            robot.ingest(doc, state=self._state, telemetry=self._telemetry, replace=True)
