"""A session's LineMapper (each distinct line mapped once, a read's lines merged once each) yields what
applying the patterns to every line in turn yields: the same fields in the same order, every error and
every telemetry message of every line."""

from __future__ import annotations

import json
from typing import Any

import orjson
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.tcp.config import LinePattern
from fleetmesh.connectors.tcp.patterns import CompiledPatterns, LineMapper
from fleetmesh.gateway.sdk import EncodedTelemetry

# targets that overwrite each other's values and shapes: a text, a dict, an empty dict at extra.k
PATTERNS = [
    LinePattern(match=r"^A(?P<v>\d)", state={"extra.k": {"path": "v"}}),
    LinePattern(match=r"^B(?P<v>\d)", state={"extra.k.y": {"path": "v"}, "extra.b": {"path": "v", "type": "int"}}),
    LinePattern(match=r"^C", state={"extra.k": {"const": {}}}),
    LinePattern(match=r"^(?P<w>[ABC])", state={"extra.k.z": {"path": "w"}, "extra.last": {"path": "w"}}),
    LinePattern(match=r"^E(?P<v>\w)", state={"extra.e": {"path": "v", "type": "float"}}),  # Ea: not a number
    LinePattern(match=r"^T(?P<v>\w)", telemetry={"health": {"t": {"path": "v", "type": "float"}}}),
]
LINES = ["A1", "A2", "B1", "B2", "C", "Ea", "E1", "T1", "T2", "Tx", "Dx", "", "A1 again"]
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


@settings(max_examples=400, deadline=None)
@given(
    st.lists(st.lists(st.sampled_from(LINES), max_size=25), min_size=1, max_size=3),
    st.integers(min_value=1, max_value=20),
)
def test_a_read_merged_once_per_line_equals_every_line_in_turn(reads: list[list[str]], size: int) -> None:
    patterns = CompiledPatterns(PATTERNS)
    errors: list[str] = []
    telemetry: list[EncodedTelemetry] = []
    mapper = LineMapper(
        patterns, CTX, robot_id="r1", fleet="f", on_error=errors.append, on_telemetry=telemetry.append, size=size
    )  # a small cache: it is cleared on the way
    into: dict[str, Any] = {"extra": {"k": "before"}}  # a poll reply's fields collect over several reads
    for read in reads:
        mapper.lines(read, into)
    expected = _one_by_one(patterns, reads, {"extra": {"k": "before"}})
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
