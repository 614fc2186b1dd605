"""The contract of a bus service (map merging is the first): a plugin's long-running task on the bus."""

from __future__ import annotations

import logging
from typing import ClassVar

from fleetmesh.gateway.bus import Bus
from fleetmesh.gateway.config import GatewaySection, ServiceConfig
from fleetmesh.gateway.counters import Counters

__all__ = ["Service", "ServiceContext"]


class ServiceContext:
    """What the runtime gives a running service."""

    def __init__(self, service: Service, bus: Bus, gateway: GatewaySection, counters: Counters):
        self.service = service
        self.bus = bus
        self.gateway = gateway
        self.counters = counters
        self.name = service.config.name or service.type_name
        self.log = logging.getLogger(f"fleetmesh.service.{self.name}")


class Service:
    """Base class of bus services; ``run`` serves until cancelled, raising is a crash (restarted with backoff)."""

    type_name: ClassVar[str] = ""
    Config: ClassVar[type[ServiceConfig]] = ServiceConfig

    def __init__(self, config: ServiceConfig):
        self.config = config
        self.name = config.name or self.type_name

    async def run(self, context: ServiceContext) -> None:
        """Serve until cancelled."""
        raise NotImplementedError

    async def close(self) -> None:
        """Release resources; called once when the gateway stops."""
