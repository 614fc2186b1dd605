"""Config validation: mistakes are errors at load time, with their position; secrets stay secret."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from fleetmesh.gateway.cli import main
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
        ({"poll": [{"send": "status\r\nshutdown"}]}, "poll: a line holding a line break or the terminator"),
        ({"session": {"keepalive": {"send": "echo\n"}}}, "session.keepalive.send: a line holding a line break"),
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


def _server(connector_block: Any, **overrides: Any) -> dict[str, Any]:
    """The example's connector as a server that identifies robots by a handshake line (its login sends a password)."""
    block = connector_block(None, mode="server", listen={"port": 0})
    del block["robots"]
    block["identify"] = {"line": "^Name: (?P<robot_id>[\\w.-]+)$"}
    block.update(overrides)
    return block


def _position(text: str, needle: str) -> str:
    """``t.yaml:<line>:`` of the first line of ``text`` holding ``needle``."""
    lines = text.splitlines()
    return f"t.yaml:{next(i for i, line in enumerate(lines, 1) if needle in line)}:"


def test_a_login_secret_for_robots_identified_by_line_alone_is_refused_at_load(
    connector_block: Any, password: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The login sends a password; robots identified by their handshake line alone would hand it to anyone
    who sends that line. Unless each robot's address is known (its robots[].host, or an identify.peers entry)
    that is a load error at the line of the claim, and identify.insecure: true is the explicit opt-out.
    Before, such a config loaded, and any peer that sent 'Name: ld-1' got ld-1's password."""
    block = _server(connector_block)
    text = yaml.safe_dump({"connectors": [block]})
    with pytest.raises(ConfigError) as err:
        load(block)
    message = str(err.value)
    assert f"{_position(text, 'line: ')}" in message and "connectors[0].identify.line" in message
    assert "robots[].host" in message and "identify.insecure: true" in message
    assert password not in message

    robots = [{"id": "ld-1", "host": "10.0.0.21"}, {"id": "ld-2"}, {"id": "ld-3"}]
    block = _server(connector_block, robots=robots, identify={**block["identify"], "peers": {"10.0.0.23": "ld-3"}})
    text = yaml.safe_dump({"connectors": [block]})
    with pytest.raises(ConfigError) as err:
        load(block)
    message = str(err.value)
    assert f"{_position(text, 'id: ld-2')}" in message and "connectors[0].robots[1]" in message
    assert "ld-2" in message and "robots[0]" not in message and "robots[2]" not in message

    # each robot's address or network, by host or by peers: it loads, and a claim is checked against it
    robots[1]["host"] = "10.0.1.0/24"
    cfg = load(_server(connector_block, robots=robots, identify=block["identify"])).connectors[0]
    assert [cfg.may_claim(rid, host) for rid, host in [("ld-1", "10.0.0.21"), ("ld-1", "10.0.0.22")]] == [True, False]
    assert [cfg.may_claim("ld-2", host) for host in ("10.0.1.9", "::ffff:10.0.1.9", "10.0.2.9")] == [True, True, False]
    assert [cfg.may_claim("ld-3", host) for host in ("10.0.0.23", "10.0.0.21")] == [True, False]
    # the explicit opt-out, and a login that sends nothing
    insecure = {"line": block["identify"]["line"], "insecure": True}
    assert load(_server(connector_block, identify=insecure)).connectors[0].may_claim("ld-1", "10.9.9.9")
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({"connectors": [_server(connector_block, identify=insecure)]}))
    assert main(["validate", str(path)]) == 0
    assert "warning: connector 'arcl': identify.insecure: the login's secrets go to anyone" in capsys.readouterr().out
    login = [{"expect": "^Welcome"}]
    assert load(_server(connector_block, session={**block["session"], "login": login})).connectors
    # in server mode a robot's host is where it dials in from: an address or a network, not a name
    with pytest.raises(ConfigError, match="an IP address or network"):
        load(_server(connector_block, robots=[{"id": "ld-1", "host": "ld-1.local"}]))


def test_a_login_secret_with_a_line_break_is_a_load_error_that_does_not_show_it(
    connector_block: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A password read from a file with its newline would be sent as the password and an empty line."""
    monkeypatch.setenv("ARCL_PASSWORD", "s3cr3t-from-a-file\n")
    with pytest.raises(ConfigError) as err:
        load(connector_block(7171))
    assert "session.login: a line holding a line break or the terminator" in str(err.value)
    assert "s3cr3t" not in str(err.value)
