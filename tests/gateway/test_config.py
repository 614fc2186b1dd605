"""Config loading: every error names file, line, column and path; secrets come from the environment."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.yamlsource import load_yaml


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "gw.yaml"
    path.write_text(textwrap.dedent(text).lstrip(), encoding="utf-8")
    return path


def issues(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(path, registry())
    return [str(i) for i in info.value.issues]


def test_valid_config_loads(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        gateway: {id: site-a}
        bus: {mode: client, connect: [tcp/127.0.0.1:7447]}
        connectors:
          - type: sim
            robots: 2
    """,
    )
    cfg = load_config(path, registry())
    assert cfg.gateway.id == "site-a" and cfg.bus.mode == "client"
    assert cfg.connectors[0].name == "sim" and cfg.connectors[0].robots == 2  # type: ignore[attr-defined]


def test_error_in_a_connector_mapping_names_line_column_and_path(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        connectors:
          - type: sim
          - type: sim
            name: second
          - type: sim
            name: third
            state:
              pose.x: {path: pos.x_mm, unit: furlongs}
    """,
    )
    [msg] = issues(path)
    assert msg.startswith(f"{path}:8:38: connectors[2].state.pose.x.unit: ")
    assert "unknown unit 'furlongs'" in msg


def test_unknown_keys_and_types_are_errors_listing_what_is_expected(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        gateway:
          id: gw
          colour: red
        bus:
          mode: mesh
        connectors:
          - type: sim
            robots: many
          - type: nosuch
    """,
    )
    found = issues(path)
    assert any(m.startswith(f"{path}:3:11: gateway.colour: unknown key; expected one of: id,") for m in found)
    assert any(m.startswith(f"{path}:5:9: bus.mode:") and "'peer', 'client' or 'router'" in m for m in found)
    assert any(m.startswith(f"{path}:8:13: connectors[0].robots:") and "'many'" in m for m in found)
    assert any(m.startswith(f"{path}:9:11: connectors[1].type: no connector plugin 'nosuch'") for m in found)


def test_yaml_syntax_error_has_a_position(tmp_path: Path) -> None:
    path = write(tmp_path, "connectors:\n  - type: sim\n   robots: 2\n")
    [msg] = issues(path)
    assert msg.startswith(f"{path}:3:") and "YAML syntax error" in msg


def test_environment_substitution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FM_ROBOTS", "4")
    monkeypatch.setenv("FM_GW", "from-env")
    data, _ = load_yaml(
        "x.yaml", text="a: ${FM_ROBOTS}\nb: 'id-${FM_GW}'\nc: ${FM_NOPE:-fallback}\nd: '${lower}'\ne: $${FM_GW}\n"
    )
    assert data == {"a": 4, "b": "id-from-env", "c": "fallback", "d": "${lower}", "e": "${FM_GW}"}


def test_unset_variable_is_an_error_at_its_position(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FM_SECRET", raising=False)
    path = write(tmp_path, "gateway:\n  id: ${FM_SECRET}\n")
    [msg] = issues(path)
    assert msg == f"{path}:2:7: gateway.id: environment variable FM_SECRET is not set"


def test_duplicate_keys_and_yaml11_booleans(tmp_path: Path) -> None:
    path = write(tmp_path, "gateway:\n  id: a\n  id: b\n")
    assert any("duplicate key 'id'" in m and ":3:" in m for m in issues(path))
    data, _ = load_yaml("x.yaml", text="a: on\nb: no\nc: true\n")
    assert data == {"a": "on", "b": "no", "c": True}


def test_duplicate_connector_names(tmp_path: Path) -> None:
    path = write(tmp_path, "connectors:\n  - {type: sim, name: a}\n  - {type: sim, name: a}\n")
    assert any("connectors[1].name: name 'a' already used" in m for m in issues(path))


def test_validate_cli_exit_codes(tmp_path: Path) -> None:
    good = write(tmp_path, "connectors:\n  - type: sim\n")
    ok = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(good)], capture_output=True, text=True
    )
    assert ok.returncode == 0, ok.stderr
    assert "ok (1 connectors" in ok.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("connectors:\n  - type: sim\n    rate: -1\n", encoding="utf-8")
    res = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(bad)], capture_output=True, text=True
    )
    assert res.returncode == 1
    assert f"{bad}:3:11: connectors[0].rate:" in res.stderr


def test_include_reuses_a_block_and_errors_name_the_included_file(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text("connectors:\n  - type: sim\n    robots: 2\n  - type: sim\n    rate: fast\n")
    main = write(
        tmp_path,
        """
        connectors:
          - !include fleet.yaml#/connectors/0
    """,
    )
    cfg = load_config(main, registry())
    assert cfg.connectors[0].robots == 2  # type: ignore[attr-defined]
    bad = tmp_path / "bad.yaml"
    bad.write_text("connectors:\n  - !include fleet.yaml#/connectors/1\n")
    [msg] = issues(bad)
    assert msg.startswith(f"{tmp_path / 'fleet.yaml'}:5:11: connectors[0].rate:"), msg
    missing = tmp_path / "missing.yaml"
    missing.write_text("connectors:\n  - {type: sim}\n  - !include fleet.yaml#/nothing\n")
    [msg] = issues(missing)
    assert msg.startswith(f"{missing}:3:5: connectors[1]: !include") and "nothing at '/nothing'" in msg


def test_merge_include_lets_local_keys_override(tmp_path: Path) -> None:
    (tmp_path / "fleet.yaml").write_text("connectors:\n  - {type: sim, fleet: a, robots: 2, rate: 5}\n")
    main = write(
        tmp_path,
        """
        connectors:
          - <<: !include fleet.yaml#/connectors/0
            fleet: b
            name: copy
    """,
    )
    [cfg] = load_config(main, registry()).connectors
    assert (cfg.fleet, cfg.name, cfg.robots, cfg.rate) == ("b", "copy", 2, 5)  # type: ignore[attr-defined]
