"""A state's JSON written directly (no model) is the model's JSON byte for byte, and only ever for a
state the model accepts: whatever the model refuses still takes the model's path and its error."""

from __future__ import annotations

import re
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from pydantic_core import PydanticSerializationError

from fleetmesh.gateway.lang.encoded import DirectJson, to_json
from fleetmesh.gateway.testing import hostile_json
from fleetmesh.schemas import RobotState, Telemetry

_STAMP = re.compile(rb'"timestamp":"[^"]*"')

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from(
        [
            0,
            1,
            -1,
            2**53,
            2**53 + 1,
            2**63 - 1,
            2**63,
            2**64 - 1,
            2**64,
            1e16,
            1e-7,
            0.1 + 0.2,
            100.0,
            100.000001,
            -0.0,
            1e308,
            10**308,
            10**309,
        ]
    ),
)
scalars = st.one_of(
    numbers,
    st.booleans(),
    st.none(),
    st.text(max_size=8),
    st.sampled_from(["moving", "idle", "MOVING", 'é\u2028"\\', "\ud800", "\x00"]),
)
values = hostile_json(scalars, max_leaves=6)


def pose() -> st.SearchStrategy[Any]:
    keys = st.sampled_from(["x", "y", "theta", "frame_id", "z"])
    return st.one_of(st.dictionaries(keys, st.one_of(numbers, st.text(max_size=4), st.none()), max_size=4), values)


states = st.fixed_dictionaries(
    {"robot_id": st.just("r1"), "fleet": st.just("f")},
    optional={
        "vendor": st.one_of(st.text(max_size=5), st.none(), numbers),
        "pose": pose(),
        "site_pose": pose(),
        "velocity": st.dictionaries(st.sampled_from(["linear", "lateral", "angular"]), numbers, max_size=3),
        "battery": st.dictionaries(
            st.sampled_from(["percent", "charging", "voltage"]),
            st.one_of(numbers, st.booleans(), st.none()),
            max_size=3,
        ),
        "operational_state": st.one_of(st.sampled_from(["moving", "idle", "charging", "bogus", ""]), values),
        "errors": st.lists(
            st.dictionaries(
                st.sampled_from(["code", "severity", "message"]),
                st.one_of(st.sampled_from(["fatal", "warning", "E1"]), values),
                max_size=3,
            ),
            max_size=2,
        ),
        "task_id": st.one_of(st.text(max_size=5), st.none(), numbers),
        "extra": st.one_of(st.dictionaries(st.text(max_size=5), values, max_size=4), values),
        "schema_version": st.sampled_from(["1.0", "2.0", 1.0]),
        "timestamp": st.just("2026-01-01T00:00:00Z"),
        "bogus": st.just(1),
    },
)

direct_state = DirectJson(RobotState)


def _same_as_model(direct: DirectJson, model: type[Any], fields: dict[str, Any]) -> None:
    data = direct(fields)
    try:
        expected = to_json(model.model_validate(fields))
    except (ValidationError, PydanticSerializationError):  # a lone surrogate cannot be written
        assert data is None, f"written directly although the model refuses it: {data!r}"
        return
    if data is not None:
        assert _STAMP.sub(b"", data) == _STAMP.sub(b"", expected)
        assert model.model_validate_json(data)  # and the consumer's check holds
        orjson.loads(data)  # strict JSON: no NaN, no Infinity


@settings(max_examples=400, deadline=None)
@given(states)
def test_direct_state_json_is_the_models_json(fields: dict[str, Any]) -> None:
    _same_as_model(direct_state, RobotState, fields)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.fixed_dictionaries(
            {"name": st.text(max_size=3)},
            optional={"value": scalars, "unit": st.one_of(st.none(), st.text(max_size=3))},
        ),
        max_size=3,
    )
)
def test_direct_telemetry_json_is_the_models_json(readings: list[dict[str, Any]]) -> None:
    _same_as_model(DirectJson(Telemetry), Telemetry, {"robot_id": "r", "fleet": "f", "name": "s", "readings": readings})


def test_plain_mapped_states_are_written_directly() -> None:
    """What a mapping yields from JSON or regex groups (plain scalars) needs no model."""
    fields = {
        "robot_id": "r1",
        "fleet": "f",
        "pose": {"x": 1, "y": -2.5, "theta": 0.3},
        "battery": {"percent": 87.5, "charging": False},
        "operational_state": "moving",
        "extra": {"sent": 1797536427199208181, "status": "Going to goal_3"},
    }
    data = direct_state(fields)
    assert data is not None
    assert orjson.loads(data)["pose"] == {"x": 1.0, "y": -2.5, "theta": 0.0 + 0.3}


@pytest.mark.parametrize(
    "bad",
    [
        {"pose": {"x": float("nan")}},
        {"battery": {"percent": 100.5}},
        {"extra": {"a": float("inf")}},
        {"operational_state": "flying"},
        {"pose": {"x": "1.5"}},
        {"velocity": {"linear": True}},
    ],
)
def test_what_the_model_refuses_is_not_written_directly(bad: dict[str, Any]) -> None:
    assert direct_state({"robot_id": "r1", "fleet": "f", **bad}) is None
