"""The contract of a bus service (map merging is the first): a plugin's long-running task on the bus."""

from __future__ import annotations

import logging
from typing import Any, ClassVar, Generic, TypeVar, cast

from fleetmesh.gateway.configmodels import GatewaySection, ServiceConfig
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.infra.counters import Counters

__all__ = ["Service", "ServiceContext"]


class ServiceContext:
    """What the runtime gives a running service."""

    def __init__(self, service: Service[Any], bus: Bus, gateway: GatewaySection, counters: Counters):
        self.service = service
        self.bus = bus
        self.gateway = gateway
        self.counters = counters
        self.name = service.config.name or service.type_name
        self.log = logging.getLogger(f"fleetmesh.service.{self.name}")


ServiceConfigT = TypeVar("ServiceConfigT", bound=ServiceConfig)
"""The config model of a service plugin (its ``Config``)."""


class Service(Generic[ServiceConfigT]):
    """Base class of bus services; ``run`` serves until cancelled, raising is a crash (restarted with backoff).

    Parametrised by its config model, ``class MyService(Service[MyConfig])`` with ``Config = MyConfig``:
    ``self.config`` is that model. A block validated by another model (a bare :class:`ServiceConfig`, as a
    test may pass) is validated again by ``Config``, so its checks always ran.
    """

    type_name: ClassVar[str] = ""
    Config: ClassVar[type[ServiceConfig]] = ServiceConfig

    def __init__(self, config: ServiceConfig):
        model = type(self).Config
        valid = config if isinstance(config, model) else model.model_validate(config.model_dump())
        self.config = cast(ServiceConfigT, valid)  # Config is the model ServiceConfigT names
        self.name = valid.name or self.type_name

    async def run(self, context: ServiceContext) -> None:
        """Serve until cancelled."""
        raise NotImplementedError

    async def close(self) -> None:
        """Release resources; called once when the gateway stops."""
