"""The declarative mapping language and templates."""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime

import pytest
from pydantic import ValidationError

from fleetmesh.gateway.lang.encoded import to_json
from fleetmesh.gateway.lang.mapping import (
    MappingError,
    MappingSpec,
    RegexTemplate,
    Template,
    compile_mapping,
)
from fleetmesh.gateway.lang.normalize import StateNormalizer, TelemetryNormalizer
from fleetmesh.gateway.units import from_si, to_si
from fleetmesh.schemas import OperationalState, RobotState, Severity, Telemetry

MIR_LIKE = {
    "pose.x": "position.x",
    "pose.y": {"path": "position.y"},
    "pose.theta": {"path": "position.orientation", "unit": "deg"},
    "battery.percent": {"path": "battery_percentage"},
    "operational_state": {"path": "state_id", "map": {3: "idle", 4: "paused", 5: "moving"}, "default": "unknown"},
    "task_id": {"path": "mission_text", "optional": True},
    "errors": {
        "path": "errors",
        "each": {"code": {"path": "code", "type": "str"}, "message": "description", "severity": {"const": "fatal"}},
    },
    "vendor": {"const": "MiR"},
    "extra.module": {"path": "errors[0].module", "optional": True},
}

DOC = {
    "position": {"x": 1.5, "y": -2.0, "orientation": 90.0},
    "battery_percentage": 87.5,
    "state_id": 5,
    "errors": [{"code": 42, "description": "bumper", "module": "safety"}],
}


def state_of(norm: StateNormalizer, doc: dict[str, object]) -> RobotState:
    """The state a robot handle would make of ``doc``'s fields (its validation, its error)."""
    try:
        return RobotState.model_validate({**norm.partial(doc, {}), "robot_id": "r1", "fleet": "mir"})
    except ValidationError as exc:
        raise MappingError.invalid(exc) from None


def test_mapping_produces_state_with_conversions() -> None:
    state = state_of(StateNormalizer(MIR_LIKE), DOC)
    assert state.pose is not None and state.pose.x == 1.5 and state.pose.y == -2.0
    assert state.pose.theta == pytest.approx(math.pi / 2)
    assert state.battery is not None and state.battery.percent == 87.5
    assert state.operational_state is OperationalState.MOVING
    assert state.errors[0].code == "42" and state.errors[0].severity is Severity.FATAL
    assert state.vendor == "MiR" and state.extra == {"module": "safety"}
    assert state.task_id is None


def test_enum_keys_match_as_text_and_default_applies() -> None:
    m = compile_mapping({"s": {"path": "v", "map": {3: "idle"}, "default": "unknown"}})
    assert m({"v": "3"}) == {"s": "idle"}
    assert m({"v": 99}) == {"s": "unknown"}
    assert m({}) == {"s": "unknown"}


def test_missing_required_path_is_an_error_naming_it() -> None:
    m = compile_mapping({"pose.x": "position.x"})
    with pytest.raises(MappingError, match=r"pose\.x: missing 'position.x'"):
        m({"position": {}})


def test_unmapped_value_without_default_is_an_error() -> None:
    m = compile_mapping({"operational_state": {"path": "s", "map": {"A": "idle"}}})
    with pytest.raises(MappingError, match="not in the map"):
        m({"s": "B"})


def test_non_numeric_value_is_an_error() -> None:
    m = compile_mapping({"pose.x": {"path": "x", "unit": "mm"}})
    assert m({"x": "1500"}) == {"pose": {"x": 1.5}}
    with pytest.raises(MappingError, match="not a number"):
        m({"x": "abc"})


def test_scale_offset_then_unit_and_context_paths() -> None:
    m = compile_mapping(
        {
            "battery.percent": {"path": "raw", "scale": 0.1},
            "battery.voltage": {"path": "mv", "unit": "mV"},
            "pose.x": {"path": "x", "scale": 10, "offset": 5, "unit": "mm"},
            "extra.id": {"path": "$topic[2]"},
            "battery.charging": {"path": "chg", "type": "bool"},
        }
    )
    out = m({"raw": 875, "mv": 48200, "x": 100, "chg": "yes"}, {"topic": ["uagv", "v2", "agv-7"]})
    assert out["battery"] == {"percent": 87.5, "voltage": 48.2, "charging": True}
    assert out["pose"]["x"] == pytest.approx(1.005)
    assert out["extra"]["id"] == "agv-7"


def test_bad_specs_are_rejected_at_load() -> None:
    with pytest.raises(ValidationError, match="unknown unit"):
        MappingSpec.model_validate({"pose.x": {"path": "x", "unit": "furlong"}})
    with pytest.raises(ValidationError, match="exactly one of"):
        MappingSpec.model_validate({"pose.x": {"unit": "mm"}})
    with pytest.raises(ValidationError, match="bad target"):
        MappingSpec.model_validate({"pose..x": "x"})
    with pytest.raises(ValidationError):
        MappingSpec.model_validate({"pose.x": {"path": "x", "colour": "red"}})


def test_state_validation_errors_become_mapping_errors() -> None:
    norm = StateNormalizer({"battery.percent": "b"})
    with pytest.raises(MappingError, match=r"battery\.percent"):
        state_of(norm, {"b": 250})


def test_telemetry_readings_get_si_units() -> None:
    tel = TelemetryNormalizer(
        {
            "air": {
                "pm2_5": {"path": "pm25", "symbol": "ug/m3"},
                "temperature": {"path": "t", "scale": 0.1, "symbol": "degC"},
                "range": {"path": "d", "unit": "mm"},
            }
        }
    )
    [msg] = tel({"pm25": 12, "t": 215, "d": 1500}, {}, robot_id="s1", fleet="sensors")
    readings = {r.name: (r.value, r.unit) for r in msg.model().readings}
    assert readings == {"pm2_5": (12, "ug/m3"), "temperature": (21.5, "degC"), "range": (1.5, "m")}


def test_units_are_inverse() -> None:
    for unit in ("mm", "deg", "fraction", "km/h", "mV"):
        assert from_si(to_si(12.5, unit), unit) == pytest.approx(12.5)


def test_templates_keep_types_and_convert_units() -> None:
    t = Template(
        {
            "x": "${pose.x|mm|int}",
            "goal": "goto ${goal}",
            "n": 3,
            "lit": "$${not}",
            "list": ["${id}", "${missing?none}"],
        }
    )
    out = t.render({"pose": {"x": 1.2345}, "goal": "dock_1", "id": "c1"})
    assert out == {"x": 1234, "goal": "goto dock_1", "n": 3, "lit": "${not}", "list": ["c1", "none"]}
    with pytest.raises(MappingError, match="goal"):
        Template("goto ${goal}").render({})
    with pytest.raises(ValueError, match="unknown template filter"):
        Template("${x|shout}")
    assert Template("${pose.theta|deg|round:1}").render({"pose": {"theta": math.pi}}) == 180.0


@pytest.mark.parametrize(
    "value",
    [
        12,
        -3,
        0,
        2**63 - 1,
        21.5,
        1e16,
        1e-7,
        0.1 + 0.2,
        float("nan"),
        float("inf"),
        True,
        False,
        "ok",
        "",
        'é\u2028"\\',
        2**70,
        {"nested": 1},
        [1, 2],
    ],
)
def test_telemetry_json_is_the_models_json(value: object) -> None:
    """The direct JSON path writes what validating and serializing the model would, byte for byte;
    what the model refuses is still refused, with its reason."""
    tel = TelemetryNormalizer({"s": {"v": {"path": "v"}, "w": {"path": "w", "symbol": "%"}}})
    try:
        expected = Telemetry.model_validate(
            {
                "robot_id": "r",
                "fleet": "f",
                "name": "s",
                "readings": [{"name": "v", "value": value}, {"name": "w", "value": 1, "unit": "%"}],
            }
        )
    except ValidationError:
        with pytest.raises(MappingError, match=r"telemetry s: readings\.0\.value"):
            tel({"v": value, "w": 1}, {}, robot_id="r", fleet="f")
        return
    [msg] = tel({"v": value, "w": 1}, {}, robot_id="r", fleet="f")
    got = msg.model()
    expected.timestamp = got.timestamp
    assert msg.data == to_json(expected)
    assert msg.name == "s" and got == Telemetry.model_validate_json(to_json(expected))


def test_telemetry_json_with_a_whole_second_timestamp(monkeypatch: pytest.MonkeyPatch) -> None:
    whole = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    monkeypatch.setattr("fleetmesh.gateway.lang.normalize.utcnow", lambda: whole)
    [msg] = TelemetryNormalizer({"s": {"v": {"path": "v"}}})({"v": 1.5}, {}, robot_id="r", fleet="f")
    model = Telemetry(robot_id="r", fleet="f", name="s", timestamp=whole, readings=[{"name": "v", "value": 1.5}])
    assert msg.data == to_json(model)


VDA_LIKE_STATE = {
    "operational_state": {
        "first": [
            {"when": {"path": "safetyState.eStop", "not_in": ["NONE"]}, "const": "emergency_stop"},
            {"when": {"path": "errors", "any": {"path": "errorLevel", "equals": "FATAL"}}, "const": "error"},
            {"when": {"path": "operatingMode", "in": ["MANUAL", "SERVICE"]}, "const": "manual"},
            {"when": {"path": "paused"}, "const": "paused"},
            {"when": [{"path": "driving"}, {"path": "nodeStates"}], "const": "moving"},
            {"when": {"path": "nodeStates"}, "const": "waiting"},
            {"const": "idle"},
        ]
    },
    "battery.percent": {
        "first": [
            {"when": {"path": "batteryState.batteryCharge", "missing": True}, "path": "soc", "scale": 100},
            {"path": "batteryState.batteryCharge"},
        ]
    },
}


@pytest.mark.parametrize(
    ("doc", "expected"),
    [
        ({"safetyState": {"eStop": "MANUAL"}, "errors": [{"errorLevel": "FATAL"}], "paused": True}, "emergency_stop"),
        ({"safetyState": {"eStop": "NONE"}, "errors": [{"errorLevel": "WARNING"}, {"errorLevel": "FATAL"}]}, "error"),
        ({"errors": [{"errorLevel": "WARNING"}], "operatingMode": "SERVICE", "paused": True}, "manual"),
        ({"operatingMode": "AUTOMATIC", "paused": True, "driving": True}, "paused"),
        ({"paused": False, "driving": True, "nodeStates": [{"nodeId": "n1"}]}, "moving"),
        ({"driving": True, "nodeStates": []}, "idle"),  # every condition of a list must hold
        ({"driving": False, "nodeStates": [{"nodeId": "n1"}]}, "waiting"),
        ({"safetyState": {}, "errors": "not a list"}, "idle"),
    ],
)
def test_first_takes_the_first_case_whose_conditions_hold(doc: dict[str, object], expected: str) -> None:
    out = compile_mapping(VDA_LIKE_STATE)({**doc, "batteryState": {"batteryCharge": 50}})
    assert out["operational_state"] == expected
    assert out["battery"]["percent"] == 50


def test_a_case_is_a_whole_field_spec() -> None:
    m = compile_mapping(VDA_LIKE_STATE)
    assert m({"soc": 0.5})["battery"]["percent"] == 50.0  # the 'missing' case, with its scale
    strict = compile_mapping(
        {
            "mode": {
                "first": [{"when": {"path": "a", "equals": 1}, "path": "code", "map": {7: "busy"}, "default": "other"}]
            }
        }
    )
    assert strict({"a": "1", "code": 7}) == {"mode": "busy"}  # equals compares as text, like map keys
    assert strict({"a": 1, "code": 8}) == {"mode": "other"}
    with pytest.raises(MappingError, match="mode: no case of 'first' holds"):
        strict({"a": 2})
    lenient = compile_mapping(
        {
            "mode": {"first": [{"when": {"path": "a"}, "const": "x"}], "optional": True},
            "n": {"first": [{"when": {"path": "a"}, "const": 1}], "default": 0},
        }
    )
    assert lenient({}) == {"n": 0}


def test_bad_first_specs_are_rejected_at_load() -> None:
    for spec, message in [
        ({"x": {"path": "a", "first": [{"const": 1}]}}, "exactly one of 'path', 'const', 'first' or 'items'"),
        ({"x": {"first": [{"const": 1}], "unit": "mm"}}, "put 'map', 'each'"),
        ({"x": {"first": [{"when": {"path": "a", "equals": 1, "in": [2]}, "const": 1}]}}, "at most one of"),
        ({"x": {"first": [{"when": {"path": "a[x"}, "const": 1}]}}, "bad path"),
        ({"x": {"first": [{"when": {"path": "a", "bogus": 1}, "const": 1}]}}, "Extra inputs"),
    ]:
        with pytest.raises(ValidationError, match=re.escape(message)):
            MappingSpec.model_validate(spec)


def test_regex_templates_match_filled_values_literally() -> None:
    t = RegexTemplate(r"^Arrived at ${goal}\.?$")
    assert t.compile({"goal": "dock.1"}).match("Arrived at dock.1.")
    assert not t.compile({"goal": "dock.1"}).match("Arrived at dockX1")  # the value's '.' is literal
    assert t.compile({"goal": "a+b"}).match("Arrived at a+b")
    static = RegexTemplate(r"^Error: (?P<why>.+)$")
    assert static.compile({}) is static.compile({"x": 1})  # compiled once
    with pytest.raises(MappingError, match="goal"):
        t.compile({})


def test_a_reading_without_a_value_is_left_out() -> None:
    tel = TelemetryNormalizer({"s": {"a": {"path": "a", "default": None}, "b": {"path": "b", "optional": True}}})
    [msg] = tel({"b": 2}, {}, robot_id="r", fleet="f")
    assert [(r.name, r.value) for r in Telemetry.model_validate_json(msg.data).readings] == [("b", 2)]
    assert tel({}, {}, robot_id="r", fleet="f") == []  # nothing to say: no message


@pytest.mark.parametrize(
    ("template", "value"),
    [("${x|mm|int}", 1e308), ("${x|mm}", 1e306), ("${x|int}", "abc"), ("${x|round:2}", [1]), ("${x|fmt:d}", 1.5)],
)
def test_a_template_value_that_cannot_be_written_is_a_mapping_error(template: str, value: object) -> None:
    """Not an OverflowError or a TypeError out of the connector's command handler, nor an infinity sent."""
    with pytest.raises(MappingError, match="template field 'x'"):
        Template(template).render({"x": value})


@pytest.mark.parametrize("raw", [7, 2.5, -1e300, 10**400, True])
def test_scaling_is_the_same_inline_and_after_a_coercion(raw: object) -> None:
    spec = {"path": "v", "scale": 0.1, "offset": 2.0, "unit": "mm"}
    inline = compile_mapping({"x": spec})
    coerced = compile_mapping({"x": {**spec, "type": "float"}})
    text = compile_mapping({"x": {**spec, "type": "float"}})
    try:
        expected = (float(raw) * 0.1 + 2.0) * 0.001  # type: ignore[arg-type]
    except OverflowError:
        for m in (inline, coerced):
            with pytest.raises(MappingError, match="too large") as info:
                m({"v": raw})
            assert info.value.reason == "non_finite"
        return
    assert (
        inline({"v": raw})
        == coerced({"v": raw})
        == text({"v": str(raw)} if raw is not True else {"v": 1})
        == {"x": expected}
    )
