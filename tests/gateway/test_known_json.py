"""A state mapping compiled into RobotState tests its values as it maps them, and its writer (KnownJson)
writes the state from that output: the bytes DirectJson writes for the same fields, for exactly the
outputs DirectJson takes (or fewer); whatever it does not write takes the model's path and its error."""

from __future__ import annotations

import re
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fleetmesh.gateway.engine.sim import SIM_MAPPING
from fleetmesh.gateway.lang.encoded import DirectJson, Known, KnownJson, leaf_test, to_json
from fleetmesh.gateway.lang.mapping import MappingError
from fleetmesh.gateway.lang.normalize import STATE_HEAD, StateNormalizer
from fleetmesh.gateway.testing import hostile_json
from fleetmesh.schemas import Pose, RobotState

_STAMP = re.compile(rb'"timestamp":"[^"]*"')
_direct = DirectJson(RobotState)

MAPPINGS: dict[str, dict[str, Any]] = {
    "sim": {**SIM_MAPPING, "extra.sent": {"path": "sent"}},
    "plain": {  # no unit: ints, texts and booleans come through as they are
        "pose.x": "x",
        "pose.y": {"path": "y", "default": 0},
        "pose.frame_id": {"path": "frame", "optional": True},
        "battery.percent": {"path": "batt", "optional": True},
        "battery.voltage": {"path": "volts", "type": "float", "optional": True},
        "battery.charging": {"path": "charging", "type": "bool", "optional": True},
        "task_id": {"path": "job", "type": "str", "optional": True},
        "operational_state": {"path": "status", "optional": True},
        "extra.status": {"path": "status", "optional": True},
        "extra.deep": {"path": "nested", "optional": True},
        "timestamp": {"path": "stamp", "optional": True},
    },
    "constants": {  # constants the schema takes, and some it refuses (the writer checks those)
        "pose.x": {"path": "x", "scale": 0.001, "offset": 1.0},
        "pose.theta": {"const": 7},
        "velocity.linear": {"path": "v", "default": None},
        "battery.percent": {"path": "batt", "map": {"1": 150, "2": 50.0}, "default": 20.0},
        "operational_state": {"path": "status", "map": {"A": "moving", "B": "flying"}, "default": "idle"},
        "extra.mode": {"const": "auto"},
        "errors": {"items": [{"when": {"path": "fault"}, "fields": {"code": {"path": "fault", "type": "str"}}}]},
    },
    "cases": {
        "pose.x": {"path": "x", "unit": "mm"},
        "operational_state": {
            "first": [{"when": {"path": "estop"}, "const": "emergency_stop"}, {"path": "status"}],
            "default": "unknown",
        },
        "errors": {"path": "errs", "optional": True, "each": {"code": "c", "message": {"path": "m", "default": ""}}},
    },
}

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 1, 2, -1, 2**53, 2**53 + 1, 2**63, 2**64, 10**309, 1e308, 100.0, 100.5, -0.0]),
)
scalars = st.one_of(
    numbers,
    st.booleans(),
    st.none(),
    st.text(max_size=6),
    st.sampled_from(["RUNNING", "CHARGING", "IDLE", "moving", "idle", "A", "B", "1", "2", "1.5", "\ud800"]),
)
values = st.one_of(scalars, hostile_json(scalars, max_leaves=4))
good_numbers = st.one_of(st.floats(min_value=-1e3, max_value=1e3), st.integers(min_value=-1000, max_value=1000))
good = st.one_of(good_numbers, st.sampled_from(["RUNNING", "CHARGING", "IDLE", "moving", "A", "B", "1", "2", "j1"]))


def mostly(plain: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    """A value that is mostly what the mapping expects, sometimes anything at all."""
    return st.one_of(plain, plain, plain, values)


keys = ["status", "job", "y", "frame", "volts", "charging"]
keys += ["nested", "stamp", "v", "fault", "estop"]
documents = st.fixed_dictionaries(
    {
        "pos": mostly(st.fixed_dictionaries({k: mostly(good_numbers) for k in ("x_mm", "y_mm", "heading_deg")})),
        **{k: mostly(good_numbers) for k in ("x", "speed_mm_s", "batt", "sent")},
    },
    optional={
        **{k: mostly(good) for k in keys},
        "errs": st.lists(st.fixed_dictionaries({"c": mostly(good)}, optional={"m": values}), max_size=2),
    },
)
heads = st.sampled_from(
    [
        {"schema_version": "1.0", "robot_id": "r1", "fleet": "f"},
        {"schema_version": "1.0", "robot_id": "r1", "fleet": "f", "vendor": "ACME"},
        {"schema_version": "1.0", "robot_id": "r1", "fleet": "f", "model": "X2"},
        {"schema_version": "1.0", "robot_id": "r1", "fleet": "f", "vendor": "ACME", "model": "X2"},
    ]
)
normalizers = {name: StateNormalizer(spec) for name, spec in MAPPINGS.items()}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(MAPPINGS)), documents, heads)
def test_the_checked_mapping_writes_what_directjson_writes(
    name: str, doc: dict[str, Any], head: dict[str, Any]
) -> None:
    normalizer = normalizers[name]
    try:
        expected_fields = normalizer.partial(doc, {})
    except MappingError as exc:
        with pytest.raises(MappingError) as again:  # the same rejection, the same message and reason
            normalizer.encode(doc, {}, head)
        assert (str(again.value), again.value.reason) == (str(exc), exc.reason)
        return
    fields, data = normalizer.encode(doc, {}, head)
    assert fields == expected_fields
    state = {**head, **fields}
    direct = _direct(state)
    if data is None:
        return  # the handle takes DirectJson's path, then the model's, as without this writer
    assert direct is not None, f"written although DirectJson refuses it: {data!r}"
    assert _STAMP.sub(b"", data) == _STAMP.sub(b"", direct)
    try:
        model = RobotState.model_validate(state)
    except ValidationError:
        pytest.fail(f"written although the model refuses it: {data!r}")
    assert _STAMP.sub(b"", data) == _STAMP.sub(b"", to_json(model))
    orjson.loads(data)  # strict JSON


def test_the_sim_mapping_is_written_from_its_own_tests() -> None:
    """The bench's document: every field proven as it was mapped (the statuses through the maps)."""
    normalizer = normalizers["sim"]
    head = {"schema_version": "1.0", "robot_id": "r1", "fleet": "f", "vendor": "ACME"}
    states = {"RUNNING": "moving", "CHARGING": "charging", "SOMETHING_NEW": "unknown", 3: "unknown"}
    for status, expected in states.items():
        doc = {"pos": {"x_mm": 1500, "y_mm": -2.5, "heading_deg": 90}, "speed_mm_s": 10, "batt": 0.5}
        doc |= {"status": status, "job": "j1", "sent": 12}
        _, data = normalizer.encode(doc, {}, head)
        assert data is not None
        out = orjson.loads(data)
        assert out["pose"] == {"x": 1.5, "y": -0.0025, "theta": pytest.approx(1.5707963267948966)}
        assert out["velocity"] == {"linear": 0.01, "lateral": 0.0, "angular": 0.0}
        assert out["battery"] == {"percent": 50.0, "charging": status == "CHARGING"}
        assert out["operational_state"] == expected
        assert (out["vendor"], out["errors"], out["extra"]) == ("ACME", [], {"sent": 12})


@pytest.mark.parametrize(
    ("doc", "why"),
    [
        ({"pos": {"x_mm": float("nan"), "y_mm": 0, "heading_deg": 0}}, "NaN"),
        ({"pos": {"x_mm": 1e308, "y_mm": 0, "heading_deg": 0}}, "1e305 m: finite, written"),
        ({"batt": 1.5}, "150 %"),
        ({"job": 5}, "a number for a text"),
        ({"sent": 2**64}, "an int orjson cannot write"),
        ({"sent": {"deep": [1]}}, "a nested extra"),
        ({"sent": float("inf")}, "an infinity in extra"),
    ],
)
def test_what_the_mapping_cannot_prove_is_not_written(doc: dict[str, Any], why: str) -> None:
    base = {"pos": {"x_mm": 1.0, "y_mm": 0, "heading_deg": 0}, "speed_mm_s": 0, "batt": 0.5, "status": "IDLE"}
    base |= {"job": "j", "sent": 1}
    fields, data = normalizers["sim"].encode(
        {**base, **doc}, {}, {"schema_version": "1.0", "robot_id": "r", "fleet": "f"}
    )
    direct = _direct({**fields, "robot_id": "r", "fleet": "f"})
    assert (data is None) == (direct is None), why
    if data is not None:
        assert _STAMP.sub(b"", data) == _STAMP.sub(b"", direct)  # type: ignore[arg-type]


def test_a_mapping_of_the_head_or_of_no_field_is_never_written_directly() -> None:
    head = {"schema_version": "1.0", "robot_id": "r", "fleet": "f"}
    for spec in ({"vendor": {"const": "MiR"}, "pose.x": "x"}, {"pose.z": "x"}, {"pose": "p", "pose.x": "x"}):
        _, data = StateNormalizer(spec).encode({"x": 1.0, "p": {"x": 1.0}}, {}, head)
        assert data is None


def test_leaf_tests() -> None:
    test = leaf_test(RobotState, "battery.percent", "0")
    assert test is not None
    holds = eval(f"lambda x: {test[0].format(v='x')}", dict(test[1]))
    assert [holds(v) for v in (0.0, 100.0, 50.5, 100.5, -1.0, float("nan"), 50, True, "5")] == [
        True,
        True,
        True,
        False,
        False,
        False,
        False,  # an int becomes a float in the JSON: not as it is
        False,
        False,
    ]
    assert leaf_test(RobotState, "errors", "0") is None
    assert leaf_test(RobotState, "pose.z", "0") is None
    assert leaf_test(RobotState, "extra.a.b", "0") is None
    assert leaf_test(RobotState, "extra.a", "0") is not None


def test_a_complete_ordered_object_of_the_mapping_is_written_as_it_is() -> None:
    proven = Known(proven=True, always=True)
    shape = {"pose": Known(proven=True, always=True, fields={"x": proven, "y": proven, "theta": proven})}
    writer = KnownJson(RobotState, shape, STATE_HEAD[:3])
    assert "out['pose'] = doc['pose']" in writer.source
    backwards = {"pose": Known(proven=True, always=True, fields={"y": proven, "x": proven})}
    assert "out['pose'] = doc['pose']" not in KnownJson(RobotState, backwards, STATE_HEAD[:3]).source
    data = KnownJson(RobotState, backwards, STATE_HEAD[:3]).write(
        {"pose": {"y": 2.0, "x": 1.0}}, {"schema_version": "1.0", "robot_id": "r", "fleet": "f"}
    )
    assert data is not None
    assert orjson.loads(data)["pose"] == Pose(x=1.0, y=2.0).model_dump(exclude_none=True)
