"""Mapping targets are checked against the schema when the config loads; ``items`` builds list entries."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.lang.mapping import MappingError, compile_mapping
from fleetmesh.gateway.lang.normalize import StateNormalizer
from fleetmesh.gateway.lang.targets import StateMapping
from fleetmesh.schemas import RobotState, Severity


def problems(tmp_path: Path, state: str) -> list[str]:
    path = tmp_path / "gw.yaml"
    path.write_text("connectors:\n  - type: sim\n    state:\n" + textwrap.indent(textwrap.dedent(state), "      "))
    with pytest.raises(ConfigError) as info:
        load_config(path, registry())
    return [str(i) for i in info.value.issues]


def test_a_misspelt_target_is_an_error_at_its_line_with_a_suggestion(tmp_path: Path) -> None:
    [msg] = problems(
        tmp_path,
        """\
        pose.x: {path: pos.x_mm, unit: mm}
        battery.precent: {path: batt, unit: fraction}
    """,
    )
    assert msg.startswith(f"{tmp_path / 'gw.yaml'}:5:24: connectors[0].state.battery.precent: ")
    assert "no field 'precent' of battery in Battery" in msg and "did you mean 'battery.percent'?" in msg


def test_targets_inside_list_items_and_through_values_are_checked(tmp_path: Path) -> None:
    issues = problems(
        tmp_path,
        """\
        errors: {path: errs, each: {codee: {path: c}}}
        vendor.name: {const: x}
        errors.code: {path: c}
        opertional_state: {const: idle}
    """,
    )
    assert len(issues) == 4
    each, vendor, through, top = issues
    assert "connectors[0].state.errors.each.codee: no field 'codee' in RobotError" in each
    assert "did you mean 'code'?" in each
    assert "vendor is a single value, it has no field 'name'" in vendor
    assert "errors is a list: map its items with 'each'" in through
    assert "did you mean 'operational_state'?" in top


def test_free_form_and_whole_object_targets_pass() -> None:
    spec = StateMapping.model_validate(
        {"pose": {"path": "p"}, "extra.anything.deep": {"path": "q"}, "battery.percent": {"path": "b"}}
    )
    assert spec.root.keys() == {"pose", "extra.anything.deep", "battery.percent"}


MODBUS_STYLE = {
    "errors": {
        "items": [
            {
                "when": {"path": "fault", "not_in": [0]},
                "fields": {
                    "code": {"path": "fault", "type": "str"},
                    "severity": {"const": "fatal"},
                    "message": {"path": "fault", "map": {1: "motor overheat"}, "default": "drive fault"},
                },
            },
            {"when": {"path": "battery_low"}, "fields": {"code": {"const": "BATT_LOW"}}},
        ]
    },
}


@pytest.mark.parametrize(
    ("doc", "codes"),
    [
        ({"fault": 0, "battery_low": False}, []),
        ({"fault": 1, "battery_low": False}, [("1", Severity.FATAL, "motor overheat")]),
        ({"fault": 7, "battery_low": True}, [("7", Severity.FATAL, "drive fault"), ("BATT_LOW", Severity.WARNING, "")]),
    ],
)
def test_items_turn_a_numeric_register_into_error_entries(
    doc: dict[str, object], codes: list[tuple[str, Severity, str]]
) -> None:
    fields = StateNormalizer(StateMapping.model_validate(MODBUS_STYLE)).partial(doc, {})
    state = RobotState.model_validate({"robot_id": "r", "fleet": "f", **fields})
    assert [(e.code, e.severity, e.message) for e in state.errors] == codes


def test_items_entries_are_checked_and_their_misses_reject_the_message(tmp_path: Path) -> None:
    [msg] = problems(
        tmp_path,
        """\
        errors:
          items:
            - fields: {code: {path: fault}, severty: {const: fatal}}
    """,
    )
    assert "connectors[0].state.errors.items[0].fields.severty" in msg and "did you mean 'severity'?" in msg
    with pytest.raises(MappingError, match="missing 'fault'"):
        compile_mapping({"errors": {"items": [{"fields": {"code": {"path": "fault"}}}]}})({"other": 1})
    assert compile_mapping(MODBUS_STYLE)({"battery_low": True}) == {"errors": [{"code": "BATT_LOW"}]}


def test_items_take_no_value_processing_of_their_own() -> None:
    with pytest.raises(ValueError, match="with 'items', put 'map'"):
        compile_mapping({"errors": {"items": [], "map": {"1": "x"}}})
    with pytest.raises(ValueError, match="exactly one of 'path', 'const', 'first' or 'items'"):
        compile_mapping({"errors": {"items": [], "path": "x"}})
