"""Hostile config files: every one is refused with a file:line:col message, never a traceback, a hang,
a read outside the config's folder or a secret printed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.yamlsource import INCLUDE_DIRS_ENV, MAX_DEPTH, MAX_NODES, load_yaml

TAGS = st.one_of(
    st.sampled_from(["!include", "!!set", "!!omap", "!!pairs", "!!python/object:os.system", "!!str", "!!int"]),
    st.from_regex(r"\A!{1,2}[a-z][a-z0-9/:._-]{0,30}\Z"),
)


def validate(*paths: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """The real ``fleetmesh validate``, in its own process."""
    return subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", *map(str, paths)],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=120,
    )


def alias_bomb() -> str:
    """Nine levels of nine aliases: 9**9 (387 million) values once expanded, in 600 bytes."""
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{name}: &{name} [{', '.join([f'*{prev}'] * 9)}]")
    return "\n".join([*lines, "connectors: *i", ""])


def merge_bomb() -> str:
    """Each mapping merges the previous one twice: PyYAML's own merge would copy 2**40 pairs."""
    lines = ["m0: &m0 {a: 1, b: 2}"]
    lines += [f"m{k}: &m{k} {{<<: [*m{k - 1}, *m{k - 1}]}}" for k in range(1, 41)]
    return "\n".join([*lines, "connectors: []", ""])


HOSTILE: dict[str, tuple[bytes, str]] = {
    # name: (file content, what the one error line says after "file:line:col: ")
    "alias_bomb": (alias_bomb().encode(), f"more than {MAX_NODES} values once aliases are expanded"),
    "merge_bomb": (merge_bomb().encode(), f"more than {MAX_NODES} values once aliases are expanded"),
    "deep_flow": (b"gateway: " + b"[" * 5000 + b"]" * 5000 + b"\n", f"nested deeper than {MAX_DEPTH} levels"),
    "deep_flow_map": (
        b"gateway: " + b"{a: " * 5000 + b"1" + b"}" * 5000 + b"\n",
        f"nested deeper than {MAX_DEPTH} levels",
    ),
    "deep_block": ("".join(" " * i + "k:\n" for i in range(1500)).encode(), f"nested deeper than {MAX_DEPTH} levels"),
    "recursive_alias": (b"connectors: &a [*a]\n", f"nested deeper than {MAX_DEPTH} levels"),
    "not_utf8": (b"gateway:\n  id: \xff\xfe abc\n", "not UTF-8 text (byte 0xff)"),
    "utf16": ("gateway: {id: g}\n".encode("utf-16"), "UTF-16 text (its byte-order mark): save it as UTF-8"),
    "utf32_be": ("gateway: {id: g}\n".encode("utf-32-be"), "character U+0000 is not allowed in YAML"),
    "utf32": ("gateway: {id: g}\n".encode("utf-32"), "UTF-32 text (its byte-order mark): save it as UTF-8"),
    "control_char": (b'gateway:\n  id: "a\x07b"\n', "character U+0007 is not allowed in YAML"),
    "bad_date": (b"gateway:\n  id: 2024-13-45\n", "gateway.id: bad tag:yaml.org,2002:timestamp value"),
    "set_key": (b"gateway:\n  ? !!set {a: null}\n  : 1\n", "gateway: a mapping key must be a scalar"),
    "bad_int": (b"gateway: !!int 'abc'\n", "gateway: bad tag:yaml.org,2002:int value"),
    "unknown_tag": (b"a: !python/object:os.system x\n", "YAML syntax error"),
    # a tag on a mapping or list was dropped: `!!python/object {..}` read as the mapping, `!include [..]` as the list
    "python_tag_on_mapping": (
        b"gateway: !!python/object/apply:os.system {id: x}\n",
        "gateway: tag tag:yaml.org,2002:python/object/apply:os.system is not allowed on a mapping or list",
    ),
    "include_on_list": (b"connectors: !include [other.yaml]\n", "connectors: tag !include is not allowed"),
    # validate said ok, and `run` then refused the key segment it makes
    "id_past_a_key_segment": (b"gateway: {id: " + b"g" * 300 + b"}\n", "gateway.id: String should have at most 256"),
}


def test_every_hostile_file_is_one_positioned_line_from_the_real_cli(tmp_path: Path) -> None:
    paths = {}
    for name, (content, _) in HOSTILE.items():
        paths[name] = tmp_path / f"{name}.yaml"
        paths[name].write_bytes(content)
    res = validate(*paths.values())
    assert res.returncode == 1
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    lines = res.stderr.splitlines()
    for name, (_, expected) in HOSTILE.items():
        mine = [line for line in lines if line.startswith(f"{paths[name]}:")]
        assert mine, f"{name}: no error line in {res.stderr[-2000:]}"
        assert re.match(rf"{re.escape(str(paths[name]))}:\d+:\d+: ", mine[0]), mine
        assert expected in mine[0], (name, mine)


def test_a_bomb_is_refused_where_its_expansion_passes_the_limit(tmp_path: Path) -> None:
    path = tmp_path / "bomb.yaml"
    path.write_text(alias_bomb())
    with pytest.raises(ConfigError) as info:
        load_config(path, registry())
    [issue] = info.value.issues
    assert (issue.file, issue.line) == (str(path), 1) and "aliases are expanded" in issue.message


def test_small_aliases_and_merges_still_work(tmp_path: Path) -> None:
    path = tmp_path / "gw.yaml"
    path.write_text(
        "base: &b {type: sim, robots: 2, fleet: a}\n"
        "connectors:\n  - *b\n  - {<<: *b, name: two, fleet: b}\n  - {<<: [{rate: 5}, *b], name: three}\n".replace(
            "base:", "x-base:"
        )
    )
    data, _ = load_yaml(path)
    assert data["connectors"][1] == {"type": "sim", "robots": 2, "fleet": "b", "name": "two"}
    assert data["connectors"][2] == {"type": "sim", "robots": 2, "fleet": "a", "rate": 5, "name": "three"}


# ---------------------------------------------------------------------------- includes


def test_include_outside_the_config_folder_is_refused_and_never_read(tmp_path: Path) -> None:
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "other.yaml").write_text("id: CONTENT-OF-ANOTHER-FILE\n")
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    (cfg / "link.yaml").symlink_to(tmp_path / "outside" / "other.yaml")
    main = cfg / "gw.yaml"
    main.write_text(
        "gateway:\n  id: !include /etc/passwd\nbus:\n  listen: !include ../outside/other.yaml#/id\n"
        "services: !include link.yaml#/id\n"
    )
    res = validate(main)
    assert res.returncode == 1
    assert "root:" not in res.stderr and "CONTENT-OF-ANOTHER-FILE" not in res.stderr
    assert f"{main}:2:7: gateway.id: !include '/etc/passwd': /etc/passwd is outside the config's folder" in res.stderr
    assert f"{main}:4:11: bus.listen: !include" in res.stderr
    assert f"{main}:5:11: services: !include 'link.yaml#/id'" in res.stderr  # a symlink does not lead out
    assert INCLUDE_DIRS_ENV in res.stderr


def test_include_dirs_allow_a_further_folder(tmp_path: Path) -> None:
    shared = tmp_path / "models"
    shared.mkdir()
    (shared / "sim.yaml").write_text("block: {type: sim, robots: 4}\n")
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    main = cfg / "gw.yaml"
    main.write_text(f"connectors:\n  - !include {shared / 'sim.yaml'}#/block\n")
    with pytest.raises(ConfigError):
        load_config(main, registry())
    assert load_config(main, registry(), include_dirs=[shared]).connectors[0].robots == 4  # type: ignore[attr-defined]
    assert validate(main).returncode == 1
    res = validate(main, env={INCLUDE_DIRS_ENV: str(shared)})
    assert res.returncode == 0 and "ok (1 connectors" in res.stdout, res.stderr


def test_included_file_problems_name_the_included_file(tmp_path: Path) -> None:
    (tmp_path / "bin.yaml").write_bytes(b"block:\n  type: \xc3\x28\n")
    (tmp_path / "deep.yaml").write_text("block: " + "[" * 200 + "]" * 200 + "\n")
    (tmp_path / "fifo").mkdir()
    main = tmp_path / "gw.yaml"
    main.write_text("connectors:\n  - !include bin.yaml#/block\n  - !include deep.yaml#/block\n  - !include fifo\n")
    res = validate(main)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert f"{tmp_path / 'bin.yaml'}:2:9: not UTF-8 text (byte 0xc3)" in res.stderr
    assert f"{tmp_path / 'deep.yaml'}:1:" in res.stderr and "nested deeper than" in res.stderr
    assert f"{main}:4:5: connectors[2]: !include 'fifo'" in res.stderr
    assert "not a regular file" in res.stderr


def test_an_include_chain_is_bounded(tmp_path: Path) -> None:
    for i in range(40):
        (tmp_path / f"f{i}.yaml").write_text(f"v: !include f{i + 1}.yaml#/v\n")
    (tmp_path / "f40.yaml").write_text("v: 1\n")
    with pytest.raises(ConfigError) as info:
        load_yaml(tmp_path / "f0.yaml")
    assert any("nested includes" in i.message for i in info.value.issues)


# ---------------------------------------------------------------------------- secrets

SECRETS = {
    "FM_T_ID": "hunter2 pass!",
    "FM_T_EP": "s3cr3t-endpoint",
    "FM_T_N": "s3kr1t-count",
    "FM_T_RATE": "tooth-fairy",
}


def test_validate_never_prints_a_substituted_value(tmp_path: Path) -> None:
    path = tmp_path / "gw.yaml"
    path.write_text(
        'gateway:\n  id: "${FM_T_ID}"\nbus:\n  listen: ["${FM_T_EP}"]\n'
        "connectors:\n  - type: sim\n    robots: ${FM_T_N}\n    rate: x-${FM_T_RATE}-y\n"
    )
    res = validate(path, env=SECRETS)
    assert res.returncode == 1
    for name, value in SECRETS.items():
        assert value not in res.stderr, f"{name}'s value printed: {res.stderr}"
    assert f"{path}:2:7: gateway.id: String should match pattern" in res.stderr
    assert "(got '${FM_T_ID}')" in res.stderr
    assert f"{path}:4:11: bus.listen: bad endpoint '${{FM_T_EP}}'" in res.stderr
    assert f"{path}:7:13: connectors[0].robots:" in res.stderr and "(got '${FM_T_N}')" in res.stderr
    assert "(got 'x-${FM_T_RATE}-y')" in res.stderr


def test_a_value_as_written_is_still_shown(tmp_path: Path) -> None:
    path = tmp_path / "gw.yaml"
    path.write_text("connectors:\n  - type: sim\n    robots: ${FM_T_UNSET:-many}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, registry(), env={})
    assert "(got 'many')" in str(info.value)  # a fallback is part of the file, not a secret


@settings(max_examples=200, deadline=None)
@given(
    tag=TAGS,
    where=st.sampled_from(["gateway", "bus", "connectors", "platforms"]),
    flow=st.sampled_from(["{id: x}", "[1, 2]", "{}", "[]"]),
    line=st.integers(0, 3),
)
def test_any_tag_on_a_mapping_or_list_is_refused_at_its_place(tag: str, where: str, flow: str, line: int) -> None:
    text = "\n" * line + f"{where}: {tag} {flow}\n"
    with pytest.raises(ConfigError) as info:
        load_config("fuzz.yaml", registry(), text=text, env={})
    first = info.value.issues[0]
    assert (first.line, first.column) == (line + 1, len(where) + 3), (text, str(info.value))
    assert "not allowed on a mapping or list" in first.message or "YAML syntax error" in first.message, first
