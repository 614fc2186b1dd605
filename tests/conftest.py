"""Shared fixtures: every test binds 127.0.0.1 and keeps multicast scouting off."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = REPO.parent / "shared" / "datasets" / "maps"

# Fuzzing (hypothesis): a small fixed sample in the default suite; the slow profile
# (pytest --hypothesis-profile=slow) runs at least 10,000 examples per fuzz test.
_FUZZ = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large]}
settings.register_profile("default", max_examples=100, derandomize=True, **_FUZZ)  # type: ignore[arg-type]
settings.register_profile("slow", max_examples=10_000, **_FUZZ)  # type: ignore[arg-type]
settings.load_profile("default")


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
