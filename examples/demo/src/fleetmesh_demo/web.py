"""The demo's web view: the fleetmesh dashboard (:mod:`fleetmesh.dashboard`) on the demo's bus.

The page is the product's dashboard (see docs/dashboard.md): the site map with every robot that has a
site pose, the robot table, telemetry, command replies, the gateway's counters, and a click on the map
sends a site ``move_to``. The demo adds two panels: its own scripted commands, and the map merging's
progress. The site map (``fleetmesh/site/site/map``, the robots' maps fused in the site frame) is drawn
under the robots, each at its site pose.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fleetmesh.dashboard.access import BusAccess
from fleetmesh.dashboard.server import Dashboard
from fleetmesh.gateway.sdk import Bus, keys

__all__ = ["MERGED_MAP", "WebView"]

SITE = "site"
"""The demo's site frame (examples/configs/demo.yaml)."""
MERGED_MAP = keys.site_map(SITE)
"""The map the demo's page draws: the site registration service's fused site map."""


class WebView:
    """The dashboard for the demo: every robot on its bus, commands allowed (the demo's bus has no platforms)."""

    def __init__(self, bus: Bus, status: Any, progress: Callable[[], float]):
        self.status = status
        self.progress = progress
        self.dashboard: Dashboard | None = None
        self.bus = bus
        self.url = ""

    def notes(self) -> dict[str, list[str]]:
        """The demo's panels: its scripted commands, and the merging's progress."""
        status = self.status
        merging = f"exploration {self.progress():.0%}"
        if status.merged is not None:
            rep = status.report
            merged = int(rep.get("inputs", 0)) - len(rep.get("left_out", []))
            merging = (
                f"{status.merged.width}x{status.merged.height} cells at {status.merged.resolution:.2f} m, "
                f"{merged} robot maps merged, {status.merges} merges, {merging}"
            )
        return {"Demo script": list(status.events), "Map merging": [merging]}

    async def start(self, port: int) -> str:
        """Serve on 127.0.0.1:``port`` (0: any free port); returns the page's URL."""
        self.dashboard = Dashboard(
            self.bus,
            BusAccess(self.bus, read_only=False),
            site=SITE,
            map_key=MERGED_MAP,
            listen=f"127.0.0.1:{port}",
            title="fleetmesh demo",
            notes=self.notes,
        )
        try:
            self.url = await self.dashboard.start()
        except BaseException:
            await self.dashboard.close()
            raise
        return self.url

    async def close(self) -> None:
        if self.dashboard is not None:
            await self.dashboard.close()
            self.dashboard = None
