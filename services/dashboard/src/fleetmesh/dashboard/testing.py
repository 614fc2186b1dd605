"""For tests of pages: a real headless Chromium from the system packages, driven by Playwright.

Playwright (a dev dependency, not one of this distribution's) never downloads a browser here: it drives
Debian's ``/usr/bin/chromium`` (``./run test`` installs it as root; CI fails without it)::

    async with chromium() as browser:
        page = await browser.new_page()
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "chromium"]

CHROMIUM = Path("/usr/bin/chromium")
"""The system's Chromium."""
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""Headless in a container, offline: no sandbox (root), no GPU, no background network traffic."""


@asynccontextmanager
async def chromium() -> AsyncIterator[Any]:
    """A launched headless Chromium (a Playwright ``Browser``), closed on exit; AssertionError when missing."""
    from playwright.async_api import async_playwright

    assert CHROMIUM.exists(), f"{CHROMIUM} is missing: run the tests with ./run test (it installs chromium as root)"
    async with async_playwright() as pw:
        browser = await pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            await browser.close()
