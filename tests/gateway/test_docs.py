"""Docs that must not drift from the code."""

from __future__ import annotations

import re
from pathlib import Path

from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.docgen import render

REPO = Path(__file__).resolve().parents[2]


def test_config_reference_is_generated_from_the_models() -> None:
    committed = (REPO / "docs" / "config-reference.md").read_text(encoding="utf-8")
    assert committed == render(registry()), (
        "docs/config-reference.md drifted: run `uv run python -m fleetmesh.gateway.docgen docs/config-reference.md`"
    )


def test_key_docs_name_every_key_function() -> None:
    text = (REPO / "docs" / "keys.md").read_text(encoding="utf-8")
    for fragment in ("/state", "/telemetry/<name>", "/map", "/presence", "/cmd", "fleetmesh/gateway/<id>/stats"):
        assert fragment in text


def test_quick_start_is_two_commands_and_ci_runs_the_second() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## Quick start\s+```sh\n(.*?)```", readme, re.S)
    assert block, "README needs a fenced sh block under '## Quick start'"
    commands = [c for c in block.group(1).splitlines() if c.strip() and not c.startswith("#")]
    assert len(commands) == 2
    assert commands[1] in (REPO / ".ci" / "run").read_text(encoding="utf-8")
