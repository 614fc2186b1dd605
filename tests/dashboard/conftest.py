"""The dashboard tests' parts: a real headless Chromium (Debian's, driven by Playwright), the bus messages a
site registration service and a gateway with site frames would publish, and a page helper."""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.async_api import Browser, Page

from fleetmesh.dashboard.testing import chromium
from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.bus import Bus
from fleetmesh.gateway.testing import wait_until
from fleetmesh.schemas import (
    OccupancyGrid,
    Pose,
    Presence,
    PresenceStatus,
    RegistrationSource,
    RegistrationStatus,
    RobotState,
    SiteRegistration,
    Transform2D,
)

COLORS = {
    "idle": (0x2E, 0x7D, 0x32),
    "moving": (0x15, 0x65, 0xC0),
    "paused": (0xF9, 0xA8, 0x25),
    "offline": (0x75, 0x75, 0x75),
}
"""The page's state colours (dashboard.js), as RGB."""
CANVAS = (800, 560)
"""The map canvas, CSS pixels (dashboard.css)."""


@pytest.fixture
async def browser() -> AsyncIterator[Browser]:
    """Chromium from the system packages (./run test installs it); never a downloaded one."""
    async with chromium() as b:
        yield b


async def open_page(browser: Browser, url: str) -> Page:
    """The dashboard in a fresh page, once it has polled the view; page errors fail the test."""
    page = await browser.new_page(viewport={"width": 1600, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors  # type: ignore[attr-defined]
    await page.goto(url)
    await page.wait_for_function("window.fleetmesh && window.fleetmesh.polls > 0", timeout=15_000)
    return page


async def screenshot(page: Page, tmp_path: Path, name: str) -> Path:
    """Save a screenshot under the test's tmp dir and print where."""
    path = tmp_path / f"{name}.png"
    await page.screenshot(path=str(path), full_page=True)
    print(f"screenshot: {path}")
    return path


async def pixel(page: Page, x: float, y: float) -> tuple[int, int, int]:
    """The RGB of the map canvas at CSS pixel (x, y)."""
    rgb = await page.evaluate(
        """([x, y]) => {
        const c = document.getElementById('map'), d = window.devicePixelRatio || 1;
        return Array.from(c.getContext('2d').getImageData(Math.round(x * d), Math.round(y * d), 1, 1).data).slice(0, 3);
    }""",
        [x, y],
    )
    return int(rgb[0]), int(rgb[1]), int(rgb[2])


def expected_px(extent: tuple[float, float, float, float], x: float, y: float) -> tuple[float, float]:
    """Where the page must draw site point (x, y): the extent (x0, y0, x1, y1) fitted into the canvas,
    uniform scale, centred (docs/dashboard.md)."""
    x0, y0, x1, y1 = extent
    w, h = x1 - x0, y1 - y0
    scale = min(CANVAS[0] / w, CANVAS[1] / h)
    ox, oy = (CANVAS[0] - w * scale) / 2, (CANVAS[1] - h * scale) / 2
    return ox + (x - x0) * scale, oy + (h - (y - y0)) * scale


def room(
    width_m: float,
    height_m: float,
    res: float = 0.05,
    map_id: str = "m1",
    origin: tuple[float, float] = (0, 0),
    **ids: Any,
) -> OccupancyGrid:
    """A robot's own map: free inside, occupied along its left edge (two cells); cell (0, 0) at ``origin``."""
    w, h = round(width_m / res), round(height_m / res)
    cells = np.zeros((h, w), np.int8)
    cells[:, :2] = 100
    return OccupancyGrid.from_cells(
        cells.tobytes(), map_id=map_id, resolution=res, width=w, height=h, origin=Pose(x=origin[0], y=origin[1]), **ids
    )


def registration(
    fleet: str, robot_id: str, t: Transform2D | None, site: str = "site", map_id: str | None = "m1", reason: str = ""
) -> SiteRegistration:
    """What the site registration service publishes for one robot."""
    return SiteRegistration(
        site=site,
        fleet=fleet,
        robot_id=robot_id,
        map_id=map_id,
        status=RegistrationStatus.REGISTERED if t is not None else RegistrationStatus.UNREGISTERED,
        transform=t,
        score=0.9 if t is not None else None,
        source=RegistrationSource.MERGED if t else None,
        reason=reason,
    )


def state(
    fleet: str, robot_id: str, site_xyt: tuple[float, float, float] | None, op: str = "idle", site: str = "site"
) -> RobotState:
    """A RobotState as a gateway with site frames publishes it (own pose arbitrary, site_pose given)."""
    site_pose = Pose(x=site_xyt[0], y=site_xyt[1], theta=site_xyt[2], frame_id=site) if site_xyt else None
    return RobotState(
        fleet=fleet, robot_id=robot_id, pose=Pose(x=1.0, y=1.0, theta=0.0), site_pose=site_pose, operational_state=op
    )  # type: ignore[arg-type]


def online(fleet: str, robot_id: str) -> Presence:
    return Presence(fleet=fleet, robot_id=robot_id, status=PresenceStatus.ONLINE, protocol="test")


def publish_site(
    bus: Bus,
    fleet: str,
    robot_id: str,
    grid: OccupancyGrid | None,
    t: Transform2D | None,
    site_xyt: tuple[float, float, float] | None,
    op: str = "idle",
    reason: str = "",
) -> None:
    """A robot's map, registration, presence and state on the bus."""
    if grid is not None:
        bus.publish(keys.map_(fleet, robot_id), grid)
    bus.publish(keys.registration("site", fleet, robot_id), registration(fleet, robot_id, t, reason=reason))
    bus.publish(keys.presence(fleet, robot_id), online(fleet, robot_id))
    bus.publish(keys.state(fleet, robot_id), state(fleet, robot_id, site_xyt, op))


async def drawn(page: Page, count: int) -> dict[str, dict[str, Any]]:
    """The robots the page drew (CSS pixels), once there are ``count``."""
    await page.wait_for_function(
        f"window.fleetmesh.drawn.length === {count} && window.fleetmesh.map !== null", timeout=15_000
    )
    return {d["key"]: d for d in await page.evaluate("window.fleetmesh.drawn")}


def close_to(a: tuple[float, float], b: tuple[float, float], tol: float = 0.5) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= tol


__all__ = [
    "COLORS",
    "close_to",
    "drawn",
    "expected_px",
    "online",
    "open_page",
    "pixel",
    "publish_site",
    "registration",
    "room",
    "screenshot",
    "state",
    "wait_until",
]
