"""Config validation: mistakes are errors at load time, with their position; secrets stay secret."""

from __future__ import annotations

from typing import Any

import pytest
import yaml

from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry


def load(block: dict[str, Any]) -> Any:
    return load_config("t.yaml", registry(), text=yaml.safe_dump({"connectors": [block]}))


def test_example_config_loads_with_the_password_hidden(connector_block: Any, password: str) -> None:
    cfg = load(connector_block(7171)).connectors[0]
    step = cfg.session.login[1]
    assert step.send.get_secret_value() == password
    assert password not in repr(cfg) and password not in str(cfg)
    assert password not in cfg.model_dump_json()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"patterns": [{"match": "^Location: (?P<x>\\d+", "state": {"pose.x": "x"}}]}, "bad regex"),
        (
            {"patterns": [{"match": "^Location: (?P<x>\\d+)", "state": {"pose.x": "xx"}}]},
            "path 'xx' is not a group of the pattern",
        ),
        ({"patterns": [{"match": "^Location: (?P<x>\\d+)"}]}, "needs a 'state' or 'telemetry'"),
        ({"commands": {"move_to_goal": {"send": "goto ${goal}", "succeeded": "Arrived at (${goal}"}}}, "bad pattern"),
        ({"session": {"login": [{"expect": "a", "send": "b"}]}}, "exactly one of 'expect' or 'send'"),
        ({"framing": {"terminator": "\n", "max_length": 4}}, "max_length"),
        ({"framing": {"encoding": "klingon"}}, "unknown encoding"),
        ({"robots": [{"id": "ld-1"}]}, "need a 'host' and a 'port'"),
        ({"mode": "server", "listen": {"port": 0}}, "needs 'identify'"),
        (
            {"mode": "server", "identify": {"line": "^Name: (?P<name>\\w+)"}, "listen": {"port": 0}},
            "(?P<robot_id>...) group",
        ),
        ({"framing": {"type": "binary", "format": "<ii", "names": ["x"]}}, "holds 2 values but 1 names"),
        ({"framing": {"type": "binary", "fields": [{"name": "x", "format": "2i"}]}}, "give one per field"),
        (
            {"framing": {"type": "binary", "header": "!f", "fields": [{"name": "x", "format": "i"}]}},
            "is not an integer length",
        ),
        (
            {"framing": {"type": "binary", "fields": [{"name": "x", "format": "i"}]}},
            "binary framing takes 'frames', not line 'patterns'",
        ),
        ({"unknown_key": 1}, "unknown key"),
        ({"framing": {"encoding": "ascii"}, "poll": [{"send": "statüs"}]}, "poll: a line that is not ascii text"),
    ],
)
def test_mistakes_are_load_errors(connector_block: Any, password: str, change: dict[str, Any], message: str) -> None:
    block = connector_block(7171)
    block.update(change)
    with pytest.raises(ConfigError) as err:
        load(block)
    assert message in str(err.value)
    assert "t.yaml:" in str(err.value)


def test_binary_frames_must_name_struct_fields(password: str) -> None:
    block = {
        "type": "tcp",
        "robots": [{"id": "a", "host": "127.0.0.1", "port": 1}],
        "framing": {"type": "binary", "header": "!H", "fields": [{"name": "x", "format": "i"}]},
        "frames": {"state": {"pose.x": "y"}},
    }
    with pytest.raises(ConfigError, match="path 'y' is not a field of the frame; known: length, x"):
        load(block)
