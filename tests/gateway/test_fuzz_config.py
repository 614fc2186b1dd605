"""Property: any bytes given as a config file give a config or a ConfigError whose every issue names
file, line and column; never another exception (PyYAML's, pydantic's, a RecursionError...)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.gateway.config import ConfigError, LoadedConfig, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.testing import hostile_json

FUZZ = settings.get_profile("fuzz-slow" if os.environ.get("FLEETMESH_FUZZ") == "slow" else "fuzz")

# pieces of YAML (and of our config) that reach the loader's corners when strung together
TOKENS = [
    "\n",
    "\n  ",
    "\n    ",
    "  ",
    "- ",
    ": ",
    "? ",
    ", ",
    "{",
    "}",
    "[",
    "]",
    "&a ",
    "*a",
    "&b ",
    "*b",
    "<<: ",
    "<<: *a",
    "!include ",
    "!include other.yaml#/x",
    "!include ../../etc/passwd",
    "!!int ",
    "!!float ",
    "!!str ",
    "!!binary ",
    "!!timestamp ",
    "!!set ",
    "!!omap ",
    "!!python/object:os.system ",
    "!!map ",
    "!!seq ",
    "'",
    '"',
    "#",
    "|",
    ">",
    "---",
    "...",
    "%YAML 1.1\n",
    "${FM_FUZZ}",
    "${FM_UNSET}",
    "${FM_FUZZ:-7}",
    "$${",
    "2024-13-45",
    "1e999",
    ".nan",
    "-.inf",
    "0x1F",
    "0o17",
    "~",
    "null",
    "true",
    "on",
    "12:30:00",
    "\t",
    "\x07",
    "\ufeff",
    "é",
    "\udcff",
    "connectors",
    "gateway",
    "bus",
    "type",
    "sim",
    "services",
    "platforms",
    "robots",
    "rate",
    "fleet",
    "id",
    "state",
    "pose.x",
    "limits",
    "area",
    "x",
    "max_speed",
    "mode",
    "listen",
    "tcp/127.0.0.1:0",
]

yaml_like = st.lists(st.sampled_from(TOKENS) | st.text(max_size=4), max_size=60).map("".join)
scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10)
json_like = hostile_json(scalars)
# a config-shaped document: the right top-level keys, random values, dumped by a YAML writer
config_like = st.fixed_dictionaries(
    {},
    optional={
        "gateway": json_like,
        "bus": json_like,
        "services": json_like,
        "platforms": json_like,
        "connectors": st.lists(
            st.fixed_dictionaries(
                {"type": st.sampled_from(["sim", "rest", "mqtt", "tcp", "x"])},
                optional={
                    "robots": json_like,
                    "rate": json_like,
                    "limits": json_like,
                    "state": json_like,
                    "fleet": json_like,
                    "max_robots": json_like,
                },
            ),
            max_size=3,
        ),
    },
).map(lambda d: yaml.safe_dump(d, allow_unicode=True))

files = (
    yaml_like.map(lambda t: t.encode("utf-8", "surrogatepass")) | config_like.map(str.encode) | st.binary(max_size=200)
)


def check(path: Path) -> None:
    try:
        cfg = load_config(path, registry(), env={"FM_FUZZ": "fuzzed"})
    except ConfigError as exc:
        assert exc.issues
        for issue in exc.issues:
            assert issue.file, issue
            if issue.file == str(path) and not issue.message.startswith("cannot read"):
                assert issue.line is not None and issue.column is not None, issue
            assert "fuzzed" not in str(issue) or "fuzzed" in path.read_text("utf-8", "replace").replace(
                "${FM_FUZZ}", ""
            ), issue  # a substituted value is never printed
        return
    assert isinstance(cfg, LoadedConfig)


@FUZZ
@given(content=files)
def test_fuzz_config_files_load_or_fail_with_positions(content: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "other.yaml").write_text("x: {type: sim}\n")
        path = Path(tmp) / "a" / "gw.yaml"
        path.parent.mkdir()
        path.write_bytes(content)
        check(path)
