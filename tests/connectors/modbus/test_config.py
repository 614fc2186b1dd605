"""Register maps are checked at load time; every error names its YAML line (and `fleetmesh validate` prints it)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry

from .conftest import EXAMPLE, PROFILE, REPO

HEAD = """\
connectors:
  - type: modbus
    profiles:
      p:
        registers:
"""
TAIL = """\
        state:
          pose.x: {path: x}
    devices:
      - {id: r1, profile: p}
"""


def issues(registers: str, tail: str = TAIL, head: str = HEAD) -> list:
    text = head + textwrap.indent(textwrap.dedent(registers), " " * 10) + tail
    with pytest.raises(ConfigError) as info:
        load_config("robots.yaml", registry(), text=text)
    return info.value.issues


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


def test_overlapping_fields_are_an_error_at_their_line():
    found = issues("""\
        x: {table: holding_registers, address: 0, type: int32}
        y: {table: holding_registers, address: 1, type: int16}
        z: {table: holding_registers, address: 2}
        """)
    assert len(found) == 1
    issue = found[0]
    assert (issue.file, issue.line) == ("robots.yaml", 7)
    assert issue.path == "connectors[0].profiles.p.registers.y.address"
    assert "y (holding_registers 1) overlaps x (holding_registers 0..1)" in issue.message


def test_bit_fields_may_share_a_register_but_not_bits():
    assert issues("""\
        x: {table: input_registers, address: 0, type: int16}
        a: {table: input_registers, address: 9, bit: 0}
        b: {table: input_registers, address: 9, bit: 1}
        mode: {table: input_registers, address: 9, type: uint16, mask: 0x0F00}
        clash: {table: input_registers, address: 9, type: uint16, mask: 0x0003}
        """)[0].path.endswith("registers.clash.address")
    # same addresses in different tables do not overlap
    cfg = load_config(
        "ok.yaml",
        registry(),
        text=HEAD + "          x: {table: coils, address: 0}\n"
        "          y: {table: discrete_inputs, address: 0}\n" + TAIL,
    )
    assert [b.table.value for b in cfg.connectors[0].device_profiles()[0][1].blocks] == ["coils", "discrete_inputs"]


@pytest.mark.parametrize(
    ("registers", "where", "message"),
    [
        ("x: {table: holding_registers, address: 65535, type: int32}", "registers.x", "run past 65535"),
        (
            "x: {table: holding_registers, address: 0, type: string, length: 300}",
            "registers.x.length",
            "less than or equal to 250",
        ),
        (
            "x: {table: holding_registers, address: 0, type: float32, mask: 0x0F}",
            "registers.x",
            "bit mask applies to bool and unsigned types",
        ),
        ("x: {table: holding_registers, address: 0, type: bool}", "registers.x", "needs 'bit' or 'mask'"),
        ("x: {table: coils, address: 0, type: int16}", "registers.x", "type must be bool"),
        ("x: {table: holding_registers, address: 0, type: string}", "registers.x", "needs 'length'"),
        ("x: {table: holding_registers, address: 0, bit: 16}", "registers.x.bit", "less than or equal to 15"),
        ("x: {table: registers, address: 0}", "registers.x.table", "holding_registers"),
    ],
)
def test_field_errors(registers, where, message):
    found = issues(registers + "\n")
    assert found[0].line == 6, found
    assert found[0].path.endswith(where) and message in found[0].message, found


def test_a_field_larger_than_one_request_is_an_error():
    head = HEAD.replace("        registers:\n", "        max_registers: 100\n        registers:\n")
    found = issues("x: {table: input_registers, address: 0, type: string, length: 220}\n", head=head)
    assert found[0].path.endswith("registers.x.length") and "takes 110 registers" in found[0].message


def test_mapping_and_commands_must_name_known_writable_fields():
    tail = """\
        state:
          pose.x: {path: x, unit: mm}
          pose.y: {path: why, unit: mm}
        commands:
          pause: [{register: x, value: 1}]
          resume: [{register: nowhere, value: 1}]
          dock: [{register: flags, value: 1}]
    devices:
      - {id: r1, profile: p}
"""
    found = issues(
        """\
        x: {table: input_registers, address: 0, type: int32}
        flags: {table: holding_registers, address: 0, type: uint32, mask: 0x00FF0000}
        """,
        tail=tail,
    )
    by_path = {i.path.removeprefix("connectors[0]."): (i.line, i.message) for i in found}
    assert by_path["profiles.p.state.pose.y.path"][0] == 10
    assert "'why' names no field" in by_path["profiles.p.state.pose.y.path"][1]
    assert "read-only" in by_path["profiles.p.commands.pause.write[0].register"][1]
    assert "no field 'nowhere'" in by_path["profiles.p.commands.resume.write[0].register"][1]
    assert "masked uint32" in by_path["profiles.p.commands.dock.write[0].register"][1]


def test_devices_must_name_a_profile_and_be_unique():
    tail = TAIL.replace(
        "      - {id: r1, profile: p}\n",
        """\
      - {id: r1, profile: p}
      - {id: r2, profile: q}
      - {id: r1, port: 503, profile: p}
      - {id: r4, profile: p}
      - {id: r5, profile: missing/agv.yaml}
""",
    )
    found = issues("x: {table: input_registers, address: 0}\n", tail=tail)
    by_path = {i.path.removeprefix("connectors[0]."): (i.line, i.message) for i in found}
    assert by_path["devices[1].profile"] == (11, "no profile 'q' (known: p; or give a .yaml path)")
    assert "already used by devices[0]" in by_path["devices[2].id"][1]
    assert "127.0.0.1:502 unit 1 is already devices[0]" in by_path["devices[3].unit"][1]
    assert "cannot read profile file 'missing/agv.yaml'" in by_path["devices[4].profile"][1]


def test_a_profile_file_error_names_the_file_and_its_line(tmp_path):
    profile = tmp_path / "agv-y.yaml"
    profile.write_text(PROFILE.read_text().replace("address: 2, type: int32}", "address: 1, type: int32}"))
    config = tmp_path / "fleet.yaml"
    config.write_text(EXAMPLE.read_text().replace("profiles/agv-x.yaml", str(profile)))
    with pytest.raises(ConfigError) as info:
        load_config(config, registry())
    (issue,) = info.value.issues  # read like an !include: the issue sits in the profile file itself
    assert (issue.file, issue.line) == (str(profile), line_of(profile.read_text(), "  y: "))
    assert issue.path == "connectors[0].profiles.agv-x.registers.y.address"
    assert issue.message == "y (input_registers 1..2) overlaps x (input_registers 0..1)"


def test_fleetmesh_validate_prints_file_line_col(tmp_path):
    config = tmp_path / "bad.yaml"
    config.write_text(
        HEAD + "          x: {table: holding_registers, address: 0, type: int32}\n"
        "          y: {table: holding_registers, address: 1}\n" + TAIL
    )
    run = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert run.returncode == 1
    col = config.read_text().splitlines()[6].index("address: 1") + len("address: ") + 1  # at the value itself
    assert (
        f"{config}:7:{col}: connectors[0].profiles.p.registers.y.address: y (holding_registers 1) overlaps x"
        in run.stderr
    )
    ok = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(EXAMPLE)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert ok.returncode == 0, ok.stderr


def test_devices_share_one_compiled_profile_file():
    cfg = load_config(EXAMPLE, registry())  # the example names its profile relative to itself
    profiles = [p for _, p in cfg.connectors[0].device_profiles()]
    assert len(profiles) == 3 and profiles[0] is profiles[1] is profiles[2]
    direct = load_config(
        EXAMPLE.parent / "x.yaml",
        registry(),
        text=EXAMPLE.read_text().replace("profile: agv-x}", f"profile: {PROFILE}}}"),
    )  # devices naming the file itself share it too
    shared = [p for _, p in direct.connectors[0].device_profiles()]
    assert len(shared) == 3 and shared[0] is shared[1] is shared[2]
    assert shared[0].model_dump() == profiles[0].model_dump()


@pytest.mark.parametrize("form", ["{path}", "!include {path}"])
def test_a_misspelt_target_in_a_profile_file_is_named_at_its_own_line(tmp_path, form):
    profile = tmp_path / "agv-z.yaml"
    profile.write_text(PROFILE.read_text().replace("battery.percent:", "battery.precent:"))
    config = tmp_path / "fleet.yaml"
    config.write_text(EXAMPLE.read_text().replace("profiles/agv-x.yaml", form.format(path=profile.name)))
    with pytest.raises(ConfigError) as info:
        load_config(config, registry())
    (issue,) = info.value.issues
    assert (issue.file, issue.line) == (str(profile), line_of(profile.read_text(), "battery.precent:"))
    assert issue.path == "connectors[0].profiles.agv-x.state.battery.precent"
    assert "did you mean 'battery.percent'?" in issue.message
