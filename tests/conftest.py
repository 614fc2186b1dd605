"""Shared fixtures: every test binds 127.0.0.1 and keeps multicast scouting off."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = REPO.parent / "shared" / "datasets" / "maps"


@pytest.fixture
def repo() -> Path:
    """The repository root."""
    return REPO


@pytest.fixture
def shared_maps() -> Path:
    """The real ROS maps beside the project; skips the test when absent."""
    if not SHARED_MAPS.is_dir():
        pytest.skip(f"{SHARED_MAPS} is absent")
    return SHARED_MAPS
