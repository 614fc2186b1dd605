"""One polled device: read its blocks, decode the fields, feed the mapping, track reachability."""

from __future__ import annotations

import asyncio
from typing import Any

from fleetmesh.connectors.modbus.config import DeviceConfig
from fleetmesh.connectors.modbus.errors import ModbusExceptionResponse, ModbusUnreachable
from fleetmesh.connectors.modbus.link import Link
from fleetmesh.connectors.modbus.profile import Profile
from fleetmesh.gateway.sdk import Backoff, BackoffConfig, RobotHandle

__all__ = ["Device"]


class Device:
    """A device on a :class:`Link`, polled every ``period`` seconds through its profile."""

    def __init__(self, config: DeviceConfig, profile: Profile, link: Link, robot: RobotHandle, *,
                 period: float, backoff: BackoffConfig):
        self.config = config
        self.profile = profile
        self.link = link
        self.robot = robot
        self.unit = config.unit
        self.period = period
        self.polls = 0
        self._blocks = profile.blocks
        self._backoff = Backoff(backoff)
        self._state = profile.state_normalizer
        self._telemetry = profile.telemetry_normalizer
        self._where = f"modbus {config.host}:{config.port} unit {config.unit}"

    async def poll(self) -> dict[str, Any]:
        """Read every block once: the decoded fields by name.

        A block answered with a request-level exception (illegal address...) is
        counted as a reject and its fields are left out; the other blocks still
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
            if len(data) < block.count:
                self.robot.reject("short_response", f"{block.describe()}: {len(data)} of {block.count} values",
                                  counted=True)
                continue
            for name, offset, decode in block.fields:
                doc[name] = decode(data, offset)
        return doc

    async def run(self) -> None:
        """Poll until cancelled: online while it answers, offline after ``offline_after`` failures in a row."""
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        robot = self.robot
        next_at = loop.time()
        while True:
            if task is not None and task.cancelling():
                # asyncio.wait_for (inside pymodbus) can swallow a cancel that lands as the response
                # arrives (Python < 3.12); without this check a back-to-back poll loop never stops
                raise asyncio.CancelledError
            try:
                doc = await self.poll()
            except (ModbusUnreachable, ModbusExceptionResponse) as exc:
                category = exc.category if isinstance(exc, ModbusUnreachable) else exc.name
                robot.failure(f"{self._where}: {exc}", category=category)
                await self._backoff.wait()
                next_at = loop.time()
                continue
            if self._backoff.failures:
                robot.counters.reconnect()
                self._backoff.reset()
            self.polls += 1
            robot.set_online(self._where)
            if doc:
                # each poll reads the whole map: its state replaces the last one, nothing stale survives
                robot.ingest(doc, state=self._state, telemetry=self._telemetry, replace=True)
            next_at += self.period
            now = loop.time()
            if next_at > now:
                await asyncio.sleep(next_at - now)
            else:
                next_at = now  # behind (or period 0): poll again at once; the reads themselves yield
