"""The common schema: committed JSON Schemas match the models; models hold their contracts."""

from __future__ import annotations

import base64
import json
import math
import tracemalloc
import zlib
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter, ValidationError

from fleetmesh.schemas import (
    MESSAGES,
    Action,
    Command,
    CommandReply,
    CommandStatus,
    Custom,
    OccupancyGrid,
    OperationalState,
    RobotState,
    action_name,
)
from fleetmesh.schemas.jsonschema import dumps, schema_of
from fleetmesh.schemas.models import MAX_GRID_CELLS

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas" / "json"


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_committed_json_schema_matches_model(name: str) -> None:
    committed = (SCHEMA_DIR / f"{name}.json").read_text(encoding="utf-8")
    assert committed == dumps(schema_of(name)), (
        f"schemas/json/{name}.json drifted from the model: run "
        "`uv run python -m fleetmesh.schemas.jsonschema schemas/json`"
    )


def test_no_extra_committed_schemas() -> None:
    assert {p.stem for p in SCHEMA_DIR.glob("*.json")} == set(MESSAGES)


def test_every_field_is_documented() -> None:
    def walk(model: type) -> None:
        for name, field in model.model_fields.items():  # type: ignore[attr-defined]
            if name == "schema_version":
                continue
            assert field.description, f"{model.__name__}.{name} has no description"

    from fleetmesh.schemas import models

    for obj in vars(models).values():
        if isinstance(obj, type) and issubclass(obj, models._Model) and obj is not models._Model:
            walk(obj)


def test_operational_state_covers_massrobotics_and_rmf() -> None:
    names = {s.value for s in OperationalState}
    assert {
        "idle",
        "moving",
        "charging",
        "docking",
        "paused",
        "waiting",
        "manual",
        "error",
        "emergency_stop",
        "offline",
        "unknown",
    } <= names


def test_robot_state_round_trip_and_strictness() -> None:
    state = RobotState(
        robot_id="r1",
        fleet="f",
        pose={"x": 1.0, "y": 2.0, "theta": math.pi},
        battery={"percent": 55.0, "charging": False},
    )
    again = RobotState.model_validate_json(state.model_dump_json())
    assert again == state
    with pytest.raises(ValidationError):
        RobotState(robot_id="r1", fleet="f", battery={"percent": 150})
    with pytest.raises(ValidationError):
        RobotState(robot_id="r1", fleet="f", surprise=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        RobotState(robot_id="r1", fleet="f", timestamp=datetime(2026, 1, 1))  # naive: not UTC-aware


def test_actions_are_discriminated() -> None:
    adapter = TypeAdapter(Action)
    move = adapter.validate_python({"type": "move_to", "pose": {"x": 1, "y": 2}})
    assert action_name(move) == "move_to"
    custom = adapter.validate_python({"type": "custom", "name": "lift", "params": {"h": 1}})
    assert action_name(custom) == "lift"
    with pytest.raises(ValidationError):
        adapter.validate_python({"type": "fly"})


def test_command_and_reply() -> None:
    cmd = Command(
        id="c1", robot_id="r", fleet="f", action={"type": "pause"}, deadline=datetime.now(UTC) + timedelta(seconds=5)
    )
    assert Command.model_validate_json(cmd.model_dump_json()).action.type == "pause"
    r = CommandReply(id="c1", status="unreachable", message="offline")
    assert r.status is CommandStatus.UNREACHABLE
    with pytest.raises(ValidationError):
        Command(id="", robot_id="r", fleet="f", action={"type": "pause"})


def test_occupancy_grid_cells_round_trip() -> None:
    cells = bytes([0, 100, 255, 0, 50, 255])  # 255 is int8 -1 (unknown)
    grid = OccupancyGrid.from_cells(cells, map_id="m", resolution=0.05, width=3, height=2)
    assert grid.cells() == cells
    assert len(json.loads(grid.model_dump_json())["data"]) < 100
    with pytest.raises(ValueError):
        OccupancyGrid.from_cells(cells, map_id="m", resolution=0.05, width=4, height=2)


def _grid(data: bytes, width: int = 10, height: int = 10) -> OccupancyGrid:
    return OccupancyGrid(map_id="m", resolution=0.05, width=width, height=height, data=base64.b64encode(data).decode())


def test_occupancy_grid_zlib_bomb_is_refused_without_inflating_it() -> None:
    # 200 kB of zlib hold 200 MB of cells: a robot's map must not make the gateway allocate them
    bomb = _grid(zlib.compress(bytes(200_000_000), 9))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="more than 100 cells for 10x10"):
            bomb.cells()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (zlib.compress(bytes(100))[:-4], "truncated"),
        (zlib.compress(bytes(99)), "99 cells for 10x10"),
        (b"not zlib at all", "not base64 zlib"),
        (b"", "truncated"),
    ],
)
def test_occupancy_grid_bad_data_is_a_value_error(data: bytes, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        _grid(data).cells()


def test_occupancy_grid_over_the_cell_limit_is_invalid() -> None:
    side = math.isqrt(MAX_GRID_CELLS) + 1
    with pytest.raises(ValidationError, match="over 100,000,000 cells"):
        _grid(b"", side, side)
    assert _grid(zlib.compress(bytes(4)), 2, 2).cells() == bytes(4)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300), width=st.integers(0, 40), height=st.integers(0, 40))
def test_occupancy_grid_cells_fuzz(data: bytes, width: int, height: int) -> None:
    for payload in (data, zlib.compress(data)):
        grid = _grid(payload, width, height)
        try:
            cells = grid.cells()
        except ValueError:
            continue
        assert len(cells) == width * height


@pytest.mark.parametrize(
    "doc",
    [
        {"robot_id": "r", "fleet": "f", "pose": {"x": math.nan}},
        {"robot_id": "r", "fleet": "f", "velocity": {"linear": math.inf}},
        {"robot_id": "r", "fleet": "f", "battery": {"voltage": -math.inf}},
        {"robot_id": "r", "fleet": "f", "extra": {"seq": math.nan}},
        {"robot_id": "r", "fleet": "f", "extra": {"a": [{"b": [math.inf]}]}},
    ],
)
def test_robot_state_refuses_non_finite_numbers_anywhere(doc: dict) -> None:
    with pytest.raises(ValidationError, match="finite"):
        RobotState.model_validate(doc)


NON_FINITE_TEXTS = [
    "nan",
    "NaN",
    " inf ",
    "-Infinity",
    "+inf",
    "1e999",
    "-1E400",
    "0x1p2000",
    "nan(0x7)",
    "1" + "0" * 400,
]
FINITE_TEXTS = ["info", "nancy", "inf-lift", "infinite", "0.5", "-1e308", ".5", "0x10", "1_000", "", "-", "fast"]


def test_custom_params_refuse_texts_that_read_as_non_finite_numbers() -> None:
    """A connector fills a custom action's params into text (a TCP line ``speed ${speed}``, a text payload), where
    the robot's parser reads "nan" or "1e999" as NaN or an infinity: such a text is refused, at any depth, saying
    where; a text that is no number or a finite one is not. A robot's own state may carry such texts."""
    for text in NON_FINITE_TEXTS:
        with pytest.raises(ValidationError, match=r"speed: the text .* not a finite number"):
            Custom(name="set", params={"speed": text})
        with pytest.raises(ValidationError, match=r"a\.1\.b: the text"):
            Custom(name="set", params={"a": [0, {"b": text}]})
        assert RobotState(robot_id="r", fleet="f", extra={"mode": text}).extra["mode"] == text
    params = {"speed": "0.5", "mode": FINITE_TEXTS, "n": {"deep": [1.5, "info"]}}
    assert Custom(name="set", params=params).params == params


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from("0123456789.eE+-xXpPinfatyINFATY _()"), max_size=12) | st.text(max_size=12))
def test_a_text_custom_params_accept_is_never_a_non_finite_number(text: str) -> None:
    """Whatever text a custom action's params accept, Python's own number parsers read as a finite number or not
    at all."""
    try:
        Custom(name="set", params={"v": text})
    except ValidationError:
        return
    for parse in (float, float.fromhex):
        try:
            value = parse(text)
        except (ValueError, OverflowError) as exc:
            assert not isinstance(exc, OverflowError), text
            continue
        assert math.isfinite(value), text


def test_free_form_values_are_bounded_in_depth() -> None:
    from fleetmesh.schemas.models import MAX_FREE_DEPTH

    deep: dict = {}
    node = deep
    for _ in range(MAX_FREE_DEPTH + 5):
        node["a"] = {}
        node = node["a"]
    with pytest.raises(ValidationError, match="nested deeper"):
        RobotState(robot_id="r", fleet="f", extra=deep)
    assert RobotState(robot_id="r", fleet="f", extra={"a": {"b": [1, 2.5, "x", None]}}).extra["a"]["b"][1] == 2.5


def test_telemetry_readings_are_finite_and_the_json_schema_says_so() -> None:
    from fleetmesh.schemas import Telemetry

    with pytest.raises(ValidationError):
        Telemetry(robot_id="r", fleet="f", name="t", readings=[{"name": "v", "value": math.nan}])
    for name in MESSAGES:
        assert "finite" in schema_of(name)["$comment"]


def test_integers_past_a_double_are_refused() -> None:
    from fleetmesh.schemas import Telemetry

    for value in (10**400, -(10**309)):
        with pytest.raises(ValidationError, match="finite"):
            Telemetry(robot_id="r", fleet="f", name="t", readings=[{"name": "v", "value": value}])
        with pytest.raises(ValidationError, match="finite"):
            RobotState(robot_id="r", fleet="f", extra={"n": [value]})
    ok = Telemetry(robot_id="r", fleet="f", name="t", readings=[{"name": "v", "value": 2**64}])
    assert ok.readings[0].value == 2**64
