"""The dashboard served by a gateway, as one of its platforms: ``egress: {type: dashboard}`` on the platform.

::

    platforms:
      - id: ops
        token_env: OPS_TOKEN
        read: ["**"]
        command: ["mir/*"]
        egress: {type: dashboard, listen: 127.0.0.1:8080, site: site}

The page shows the robots the platform may ``read`` and offers a site ``move_to`` for the ones it may
``command`` (none for a read-only platform); each command goes through the gateway's own permission
check, as the platform. The dashboard reads the whole bus (every gateway's robots); it keeps no disk
buffer, so the egress block's ``buffer``, ``backoff`` and ``streams`` do not apply to it.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from fleetmesh.dashboard.access import PlatformAccess
from fleetmesh.dashboard.server import Dashboard, parse_listen
from fleetmesh.gateway.sdk import (
    BackoffConfig,
    BufferConfig,
    Egress,
    EgressConfig,
    EgressContext,
    PlatformConfig,
    ServerTls,
    Stream,
)

__all__ = ["DashboardConfig", "DashboardEgress"]


class DashboardConfig(EgressConfig):
    """A platform's web dashboard."""

    type: Literal["dashboard"] = "dashboard"
    source: Literal["bus"] = Field("bus", description="The dashboard always shows the whole bus.")
    streams: list[Stream] = Field(default_factory=list, description="Not used: the page shows every stream.")
    buffer: BufferConfig = Field(default_factory=BufferConfig, description="Not used: the dashboard keeps no buffer.")
    backoff: BackoffConfig = Field(default_factory=BackoffConfig, description="Not used.")
    listen: str = Field("127.0.0.1:8080", description="host:port of the page (loopback by default; port 0: any).")
    site: str = Field(
        "site",
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$",
        description="The site frame drawn: robots appear at their site_pose in it.",
    )
    map_key: str | None = Field(
        None,
        description="An OccupancyGrid key in the site frame to draw (e.g. a floor plan, or "
        "fleetmesh/service/mapmerge/map when that is the site frame); default: every "
        "registered robot's own map, placed by its registration.",
    )
    title: str = Field("fleetmesh dashboard", max_length=200, description="The page's title.")
    tls: ServerTls | None = Field(
        None,
        description="Serve the page over HTTPS (certificate, key, optional "
        "client certificates), as the gateway's other endpoints.",
    )

    @field_validator("listen")
    @classmethod
    def _listen(cls, value: str) -> str:
        parse_listen(value)
        return value


class DashboardEgress(Egress):
    """Serves the platform's dashboard while the gateway runs (no buffer, no delivery loop)."""

    type_name = "dashboard"
    Config: ClassVar[type[EgressConfig]] = DashboardConfig

    def __init__(self, platform: PlatformConfig, config: EgressConfig, context: EgressContext):
        super().__init__(platform, config, context)
        cfg: DashboardConfig = config  # type: ignore[assignment]
        self.dashboard = Dashboard(
            context.bus,
            PlatformAccess(context),
            site=cfg.site,
            map_key=cfg.map_key,
            listen=cfg.listen,
            title=cfg.title,
            log_interval=context.log_interval,
            tls=cfg.tls.context() if cfg.tls else None,
        )

    async def start(self) -> None:
        url = await self.dashboard.start()
        self.up(True, url)

    async def close(self) -> None:
        await self.dashboard.close()

    def stats(self) -> dict[str, Any]:
        return {
            "type": self.type_name,
            "connected": self.connected,
            "url": self.dashboard.url,
            **self.dashboard.stats(),
        }
