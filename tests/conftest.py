"""Shared fixtures: every test binds 127.0.0.1 and keeps multicast scouting off; no test logs a secret."""

from __future__ import annotations

import logging
import os
import re
from collections import deque
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
SHARED_MAPS = REPO.parent / "shared" / "datasets" / "maps"

# Fuzzing (hypothesis): a small fixed sample in the default suite; the slow profile (FLEETMESH_FUZZ=slow,
# as for tests/gateway's fuzz tests, or pytest --hypothesis-profile=slow) runs 10,000 examples per test.
_FUZZ = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large]}
settings.register_profile("default", max_examples=100, derandomize=True, **_FUZZ)  # type: ignore[arg-type]
settings.register_profile("slow", max_examples=10_000, **_FUZZ)  # type: ignore[arg-type]
settings.load_profile("slow" if os.environ.get("FLEETMESH_FUZZ") == "slow" else "default")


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


# ---------------------------------------------------------------------- no secret in any log

SECRET_ENV = re.compile(r"TOKEN|PASSW(OR)?D|SECRET|API_?KEY|CREDENTIAL", re.IGNORECASE)
"""Environment variables whose values are secrets."""
MIN_SECRET = 5  # shorter values ("x") would match any text
_SECRETS = pytest.StashKey[dict[str, str]]()
_LOG_LINES = pytest.StashKey[list[str]]()


class _Recorder(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: deque[logging.LogRecord] = deque(maxlen=200_000)

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture(autouse=True)
def no_secret_in_logs(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, str]]:
    """Every secret a test puts in the environment with ``monkeypatch.setenv`` (a ``*TOKEN*``, ``*PASSWORD*``,
    ``*SECRET*`` ... variable) must appear in no log record (from then on every level is recorded), stdout or
    stderr of that test; the test errors otherwise. Yields {secret: variable}: add secrets given another way."""
    secrets = request.node.stash.setdefault(_SECRETS, {})
    recorder, root = _Recorder(), logging.getLogger()
    level, setenv = root.level, monkeypatch.setenv

    def watched(name: str, value: str, prepend: str | None = None) -> None:
        setenv(name, value, prepend)
        if SECRET_ENV.search(name) and len(str(value)) >= MIN_SECRET:
            secrets[str(value)] = name
            if recorder not in root.handlers:
                root.addHandler(recorder)
                root.setLevel(logging.DEBUG)

    monkeypatch.setenv = watched  # type: ignore[method-assign]
    yield secrets
    root.removeHandler(recorder)
    root.setLevel(level)
    if secrets:
        request.node.stash[_LOG_LINES] = [recorder.format(r) for r in recorder.records]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
    outcome = yield
    secrets = item.stash.get(_SECRETS, {})
    if not secrets:
        return
    report = outcome.get_result()
    if call.when != "teardown":
        report.sections = [(title, _mask(content, secrets)) for title, content in report.sections]
        return
    texts = [*item.stash.get(_LOG_LINES, []), *(content for _, content in report.sections)]
    leaks = [(name, line) for text in texts for line in text.splitlines() for s, name in secrets.items() if s in line]
    if leaks:
        report.outcome = "failed"
        report.longrepr = (
            f"the secret of {', '.join(sorted({n for n, _ in leaks}))} appears in {len(leaks)} log/output "
            "line(s):\n  " + "\n  ".join(_mask(line, secrets) for _, line in leaks[:5])
        )
        report.sections = [(title, _mask(content, secrets)) for title, content in report.sections]


def _mask(text: str, secrets: dict[str, str]) -> str:
    for secret in secrets:
        text = text.replace(secret, "***")
    return text


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """In CI nothing may skip: a skip there means a missing tool or data set, and fails the run."""
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is None:
        return
    skipped = reporter.stats.get("skipped", [])
    if os.environ.get("CI") and skipped and exitstatus == pytest.ExitCode.OK:
        reporter.ensure_newline()
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; in CI every test must run", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
