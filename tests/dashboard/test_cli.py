"""``fleetmesh dashboard -e ENDPOINT``: a process of its own on the bus, reading the gateway's last-value cache at
start; its commands carry the platform's credentials and the gateway has the last word on them."""

from __future__ import annotations

import asyncio
import os
import re
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
from playwright.async_api import Browser

from fleetmesh.gateway.testing import free_port, running_gateway

from .conftest import expected_px, open_page, screenshot
from .test_commands import SIM_GATEWAY, TOKEN, extent, publish_registrations

CLI = [sys.executable, "-m", "fleetmesh.gateway.cli", "dashboard"]


@asynccontextmanager
async def dashboard_process(*args: str, env: dict[str, str] | None = None) -> AsyncIterator[str]:
    """Run ``fleetmesh dashboard ARGS``; yields the URL it prints."""
    proc = await asyncio.create_subprocess_exec(
        *CLI, *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, env={**os.environ, **(env or {})}
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30):
            while True:
                line = (await proc.stdout.readline()).decode()
                assert line, f"fleetmesh dashboard exited with {await proc.wait()}"
                if found := re.search(r"fleetmesh dashboard: (http://\S+)", line):
                    break
        yield found.group(1)
    finally:
        if proc.returncode is None:
            proc.terminate()
            async with asyncio.timeout(10):
                await proc.wait()
    assert proc.returncode == 0, proc.returncode


async def test_the_dashboard_command_acts_as_its_platform_and_the_gateway_decides(
    browser: Browser, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DASH_OPS_TOKEN", TOKEN)
    async with running_gateway(SIM_GATEWAY) as gw:
        await asyncio.sleep(0.5)  # the robots' presence is published once, before the dashboard starts
        listen = f"127.0.0.1:{free_port()}"
        async with dashboard_process(
            "-e",
            gw.endpoint,  # type: ignore[attr-defined]
            "--http",
            listen,
            "--platform",
            "ops",
            "--token-env",
            "DASH_WRONG",
            env={"DASH_WRONG": "not-the-secret"},
        ) as url:
            assert url == f"http://{listen}/"
            await publish_registrations(gw)
            page = await open_page(browser, url)
            await page.wait_for_function("window.fleetmesh.drawn.length === 2 && window.fleetmesh.map", timeout=15_000)
            # the presence came from the gateway's cache: the protocol column is filled
            assert await page.inner_text('tr[data-key="sim/sim-0"] td:nth-child(3)') == "sim"
            await page.click('tr[data-key="sim/sim-0"]')
            box = await page.locator("#map").bounding_box()
            assert box is not None
            px, py = expected_px(await extent(page), 0.5, 0.5)
            await page.mouse.click(box["x"] + px, box["y"] + py)
            await page.wait_for_function(
                "document.querySelector('#replies li.reply b')?.textContent === 'rejected'", timeout=30_000
            )
            [record] = (await page.evaluate("window.fleetmesh.view"))["replies"]
            assert record["message"] == "not permitted: bad credentials for platform 'ops'"
            await screenshot(page, tmp_path, "cli-refused")
        # without a platform: read-only
        async with dashboard_process("-e", gw.endpoint, "--http", "127.0.0.1:0") as url:  # type: ignore[attr-defined]
            page = await open_page(browser, url)
            assert await page.inner_text("#who") == "site site · read-only"
            assert await page.locator("#commandbar").is_hidden()


async def test_the_dashboard_command_refuses_a_bad_listen_address() -> None:
    proc = await asyncio.create_subprocess_exec(*CLI, "--http", "nowhere", stderr=asyncio.subprocess.PIPE)
    _, err = await proc.communicate()
    assert proc.returncode == 2 and b"listen must be host:port" in err
