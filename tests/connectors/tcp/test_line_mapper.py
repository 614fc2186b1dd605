"""A session's LineMapper (each distinct line mapped once, a read's lines merged once each, or once per
shape) yields what applying the patterns to every line in turn yields: the same fields in the same order,
every error and every telemetry message of every line. And a pattern whose mapping reads only its groups,
handed the match itself, maps what the document of its groups and ``line`` maps."""

from __future__ import annotations

import json
import re
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.tcp.config import LinePattern, TcpConfig
from fleetmesh.connectors.tcp.patterns import CompiledPatterns, LineMapper
from fleetmesh.gateway.sdk import EncodedTelemetry, MappingError, compile_mapping

from .conftest import arcl_connector

# targets that overwrite each other's values and shapes: a text, a dict, an empty dict at extra.k
PATTERNS = [
    LinePattern(match=r"^A(?P<v>\d)", state={"extra.k": {"path": "v"}}),
    LinePattern(match=r"^B(?P<v>\d)", state={"extra.k.y": {"path": "v"}, "extra.b": {"path": "v", "type": "int"}}),
    LinePattern(match=r"^C", state={"extra.k": {"const": {}}}),
    LinePattern(match=r"^(?P<w>[ABC])", state={"extra.k.z": {"path": "w"}, "extra.last": {"path": "w"}}),
    LinePattern(match=r"^E(?P<v>\w)", state={"extra.e": {"path": "v", "type": "float"}}),  # Ea: not a number
    LinePattern(match=r"^T(?P<v>\w)", telemetry={"health": {"t": {"path": "v", "type": "float"}}}),
    # a shape that varies (an optional field), from a mapping that reads the whole line
    LinePattern(
        match=r"^D(?P<v>\d)?", state={"extra.d": {"path": "line"}, "extra.k.w": {"path": "v", "optional": True}}
    ),
]
LINES = ["A1", "A2", "B1", "B2", "C", "Ea", "E1", "T1", "T2", "Tx", "Dx", "D1", "D2", "", "A1 again"]
# no value is a dict and no target lies inside another (orderly): lines merged once per line or shape
ORDERLY = [
    LinePattern(match=r"^A(?P<v>\d)", state={"extra.a": {"path": "v"}, "extra.n": {"path": "v", "type": "int"}}),
    LinePattern(match=r"^(?P<w>[AB])", state={"extra.last": {"path": "w"}, "extra.n": {"const": 0}}),
    # a shape that varies (an optional field), from a mapping that reads the whole line
    LinePattern(match=r"^B(?P<v>\d)?", state={"extra.b": {"path": "v", "optional": True}, "extra.l": {"path": "line"}}),
    LinePattern(match=r"^E(?P<v>\w)", state={"extra.e": {"path": "v", "type": "float"}}),  # Ea: not a number
    LinePattern(match=r"^T(?P<v>\w)", telemetry={"health": {"t": {"path": "v", "type": "float"}}}),
]
ORDERLY_LINES = ["A1", "A2", "B", "B1", "B2", "Ea", "E1", "E2", "T1", "Tx", "", "A1 again"]
CTX = {"robot_id": "r1", "fleet": "f"}


def _readings(telemetry: list[EncodedTelemetry]) -> list[Any]:
    return [(t.name, orjson.loads(t.data)["readings"]) for t in telemetry]


def _one_by_one(patterns: CompiledPatterns, reads: list[list[str]], into: dict[str, Any]) -> tuple[Any, ...]:
    errors: list[str] = []
    telemetry: list[EncodedTelemetry] = []
    for read in reads:
        for line in read:
            _, out = patterns.apply(line, CTX, robot_id="r1", fleet="f", on_error=errors.append, into=into)
            telemetry += out
    return json.dumps(into), errors, _readings(telemetry)


@pytest.mark.parametrize(
    ("specs", "lines", "before"),
    [(PATTERNS, LINES, {"k": "before"}), (ORDERLY, ORDERLY_LINES, {"a": "before"})],
    ids=["mixed", "orderly"],
)
@settings(max_examples=400, deadline=None)
@given(data=st.data(), size=st.integers(min_value=1, max_value=20))
def test_a_read_merged_once_per_line_equals_every_line_in_turn(
    specs: list[LinePattern], lines: list[str], before: dict[str, Any], data: st.DataObject, size: int
) -> None:
    reads = data.draw(st.lists(st.lists(st.sampled_from(lines), max_size=25), min_size=1, max_size=3))
    patterns = CompiledPatterns(specs)
    errors: list[str] = []
    telemetry: list[EncodedTelemetry] = []
    mapper = LineMapper(
        patterns, CTX, robot_id="r1", fleet="f", on_error=errors.append, on_telemetry=telemetry.append, size=size
    )  # a small cache: it is cleared on the way
    into: dict[str, Any] = {"extra": dict(before)}  # a poll reply's fields collect over several reads
    for read in reads:
        mapper.lines(read, into)
    expected = _one_by_one(patterns, reads, {"extra": dict(before)})
    assert (json.dumps(into), errors, _readings(telemetry)) == expected


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from(LINES), max_size=25))
def test_line_by_line_equals_apply(lines: list[str]) -> None:
    patterns = CompiledPatterns(PATTERNS)
    errors: list[str] = []
    telemetry: list[EncodedTelemetry] = []
    mapper = LineMapper(
        patterns, CTX, robot_id="r1", fleet="f", on_error=errors.append, on_telemetry=telemetry.append, size=4
    )
    states = [json.dumps(mapper.line(line)) for line in lines]
    ref_errors: list[str] = []
    ref_telemetry: list[EncodedTelemetry] = []
    ref_states = []
    for line in lines:
        fields, out = patterns.apply(line, CTX, robot_id="r1", fleet="f", on_error=ref_errors.append)
        ref_states.append(json.dumps(fields))
        ref_telemetry += out
    assert (states, errors, _readings(telemetry)) == (ref_states, ref_errors, _readings(ref_telemetry))


def test_the_fields_a_mapper_hands_out_are_its_callers() -> None:
    """Changing the fields of one arrival of a line does not change what the next arrival yields."""
    mapper = LineMapper(CompiledPatterns(PATTERNS), CTX, robot_id="r1", fleet="f", on_error=print, on_telemetry=print)
    first = mapper.line("B1")
    first["extra"]["k"]["y"] = "changed"
    into: dict[str, Any] = {}
    mapper.lines(["B1"], into)
    into["extra"]["b"] = 99
    assert mapper.line("B1") == {"extra": {"k": {"y": "1", "z": "B"}, "b": 1, "last": "B"}}


def test_a_changed_context_maps_the_lines_again() -> None:
    """A mapping may read the robot's context (``$name``): what a line yielded under the old one is
    not reused."""
    patterns = CompiledPatterns([LinePattern(match=r"^Task", state={"task_id": {"path": "$task"}})])
    ctx = {"robot_id": "r1", "fleet": "f", "task": "t1"}
    mapper = LineMapper(patterns, ctx, robot_id="r1", fleet="f", on_error=print, on_telemetry=print)
    assert mapper.line("Task") == {"task_id": "t1"}
    ctx["task"] = "t2"
    assert mapper.line("Task") == {"task_id": "t2"}
    into: dict[str, Any] = {}
    ctx["task"] = "t3"
    mapper.lines(["Task", "Task"], into)
    assert into == {"task_id": "t3"}


def _arcl_patterns() -> list[LinePattern]:
    """The patterns of examples/configs/arcl.yaml."""
    block = arcl_connector(7171)
    block["session"]["login"][1]["send"] = "pw"
    return TcpConfig.model_validate(block).patterns


def test_the_example_patterns_are_mapped_from_the_match_and_merged_by_shape() -> None:
    """Every state pattern of the ARCL example reads only its groups and always gives one shape: the fast
    path (no document per line, a read's lines of one shape merged once) is what a status stream takes."""
    compiled = CompiledPatterns(_arcl_patterns())
    stateful = [p for p in compiled._patterns if p.state is not None]
    assert stateful and all(p.direct and p.fixed for p in stateful) and compiled.orderly
    near, far = compiled.match("Location: 1200 -3400 90", CTX), compiled.match("Location: 1 2 3", CTX)
    assert near[0] != far[0] and near[2] == far[2] is not None  # other values, one shape
    assert not CompiledPatterns(PATTERNS).orderly  # extra.k is a text in one pattern, a dict in another
    assert CompiledPatterns(ORDERLY).orderly


def test_a_value_that_replaced_a_dict_leaves_the_keys_in_the_order_of_every_line_in_turn() -> None:
    """A1 makes extra.k a text, B1 a dict again, D1 adds a key to it, then B1 repeats: merging A1 a second
    time (as the distinct lines' shortcut would) would remake extra.k and put D1's key before B1's."""
    patterns = CompiledPatterns(PATTERNS)
    mapper = LineMapper(patterns, CTX, robot_id="r1", fleet="f", on_error=print, on_telemetry=print)
    read = ["A1", "B1", "D1", "B1", "B1", "B1", "B1"]
    into: dict[str, Any] = {}
    mapper.lines(read, into)
    assert json.dumps(into) == _one_by_one(patterns, [read], {})[0]
    assert list(into["extra"]["k"]) == ["z", "y", "w"]


number = st.one_of(
    st.integers(-(10**400), 10**400).map(str), st.floats(allow_nan=True).map(str), st.text("0123456789.-e", max_size=8)
)
arcl_lines = st.one_of(
    st.sampled_from(["Status: Going to goal_3", "Status: Docked", "Status: odd one", "EStop pressed", "Docked", ""]),
    st.builds("StateOfCharge: {}".format, number),
    st.builds("Location: {} {} {}".format, number, number, number),
    st.builds("LocalizationScore: {}".format, number),
    st.builds("Temperature: {}".format, number),
    st.text(max_size=30),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(arcl_lines, max_size=30), min_size=1, max_size=3))
def test_the_example_stream_merged_by_shape_equals_every_line_in_turn(reads: list[list[str]]) -> None:
    patterns = CompiledPatterns(_arcl_patterns())
    errors: list[str] = []
    telemetry: list[EncodedTelemetry] = []
    mapper = LineMapper(patterns, CTX, robot_id="r1", fleet="f", on_error=errors.append, on_telemetry=telemetry.append)
    into: dict[str, Any] = {}
    for read in reads:
        mapper.lines(read, into)
    expected = _one_by_one(patterns, reads, {})
    assert (json.dumps(into), errors, _readings(telemetry)) == expected


def _reference(specs: list[LinePattern], line: str) -> tuple[list[dict[str, Any]], list[str]]:
    """Each pattern on its own, its mapping compiled afresh and handed the document of its groups and line."""
    fields, errors = [], []
    for spec in specs:
        m = re.search(spec.match, line)
        if m is None or spec.state is None:
            continue
        try:
            mapped = compile_mapping(spec.state)({**m.groupdict(), "line": line}, CTX)
        except MappingError as exc:
            errors.append(f"{line[:200]!r}: {exc}")
            continue
        if mapped:
            fields.append(mapped)
    return fields, errors


@pytest.mark.parametrize("specs", [_arcl_patterns(), PATTERNS], ids=["arcl", "mixed"])
@settings(max_examples=300, deadline=None)
@given(line=st.one_of(arcl_lines, st.sampled_from(LINES), st.text(max_size=12)))
def test_a_mapping_handed_the_match_maps_what_the_document_maps(specs: list[LinePattern], line: str) -> None:
    fields, events, _ = CompiledPatterns(specs).match(line, CTX)
    assert (list(fields), [e for e in events if isinstance(e, str)]) == _reference(specs, line)
