"""One way of doing each thing, held by the tree itself."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TREES = ("gateway", "connectors", "services", "schemas", "examples", "bench", "tests")


def python_files() -> list[Path]:
    return [
        p
        for tree in TREES
        for p in (REPO / tree).rglob("*.py")
        if "node_modules" not in p.parts and ".venv" not in p.parts
    ]


def test_timeouts_use_asyncio_timeout_not_wait_for() -> None:
    # wait_for can swallow a cancellation on 3.11 (CPython gh-86296); asyncio.timeout cannot
    call = re.compile(r"^[^#]*\basyncio\.wait_for\(", re.M)
    offenders = [str(p.relative_to(REPO)) for p in python_files() if call.search(p.read_text(encoding="utf-8"))]
    assert offenders == [], f"use `async with asyncio.timeout(...)` in: {', '.join(offenders)}"
    assert len(python_files()) > 100  # the scan saw the tree
