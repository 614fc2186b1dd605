"""Line patterns and binary frames into schema fields.

A line is searched with every configured pattern; each match's named groups
(plus ``line``) are a document for that pattern's mapping, in the shared
mapping language. The fields of all matches merge into one partial RobotState.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Any

from fleetmesh.connectors.tcp.config import FrameMapping, LinePattern
from fleetmesh.gateway.sdk import (
    CompiledMapping,
    EncodedTelemetry,
    MappingError,
    StateNormalizer,
    TelemetryNormalizer,
    compile_mapping,
)

__all__ = ["CompiledPatterns", "FrameFeed", "LineMapper", "replay"]


def literal_prefix(regex: re.Pattern[str]) -> str:
    """The text every line a pattern matches starts with (``^Status: (...)`` -> ``Status: ``), from the
    regex's own parse; empty when there is none to be sure of (no ``^``, case-insensitive, multi-line)."""
    if regex.flags & (re.IGNORECASE | re.MULTILINE):
        return ""
    try:
        parsed = list(re._parser.parse(regex.pattern, regex.flags))  # type: ignore[attr-defined]
    except Exception:
        return ""
    constants = re._constants  # type: ignore[attr-defined]
    if not parsed or parsed[0] != (constants.AT, constants.AT_BEGINNING):
        return ""
    prefix = []
    for op, arg in parsed[1:]:
        if op is not constants.LITERAL:
            break
        prefix.append(chr(arg))
    return "".join(prefix)


def _copy_dicts(value: Any) -> Any:
    return {k: _copy_dicts(v) for k, v in value.items()} if type(value) is dict else value


def merge_into(target: dict[str, Any], new: Mapping[str, Any]) -> None:
    """:func:`~fleetmesh.gateway.lang.mapping.merge_fields` in place, for fields collected line by line: the
    dicts taken from ``new`` are copied (a mapping's constants must not change)."""
    for key, value in new.items():
        if type(value) is dict:
            prev = target.get(key)
            if type(prev) is dict:
                merge_into(prev, value)
                continue
            value = _copy_dicts(value)
        target[key] = value


class _Pattern:
    __slots__ = ("prefix", "regex", "search", "state", "telemetry")

    def __init__(self, spec: LinePattern):
        self.regex = spec._regex
        self.search = spec._regex.search
        self.prefix = literal_prefix(spec._regex)
        self.state: CompiledMapping | None = compile_mapping(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None


_Event = str | tuple[TelemetryNormalizer, dict[str, Any]]
"""What a line yields besides state fields, each time it comes: a mapping error's message, or a telemetry
normalizer and the match's document (telemetry is stamped with the time, so it is mapped every time)."""

_Hit = tuple[tuple[dict[str, Any], ...], tuple[_Event, ...]]
"""A line's state fields (each matching pattern's, merged in turn; never changed once made) and events."""

_NOTHING: _Hit = ((), ())


class CompiledPatterns:
    """Every line pattern of a connector, compiled once."""

    def __init__(self, specs: list[LinePattern]):
        self._patterns = tuple(_Pattern(s) for s in specs)
        # by a line's first character, the patterns that can match it, in their order
        self._anywhere = tuple(p for p in self._patterns if not p.prefix)
        self._by_first = {
            c: tuple(p for p in self._patterns if not p.prefix or p.prefix[0] == c)
            for c in {p.prefix[0] for p in self._patterns if p.prefix}
        }

    def __bool__(self) -> bool:
        return bool(self._patterns)

    def match(self, line: str, ctx: Mapping[str, Any]) -> _Hit:
        """What ``line`` yields: each matching pattern's state fields (one whose mapping fails: none), and
        its events.

        The same line and context give the same result (mappings are pure): :class:`LineMapper` reuses it."""
        fields: list[dict[str, Any]] = []
        events: list[_Event] = []
        for p in self._by_first.get(line[:1], self._anywhere):
            if p.prefix and not line.startswith(p.prefix):  # cannot match: skip the regex
                continue
            m = p.search(line)
            if m is None:
                continue
            doc = m.groupdict()
            doc["line"] = line
            if p.state is not None:
                try:
                    mapped = p.state(doc, ctx)
                except MappingError as exc:
                    events.append(f"{line[:200]!r}: {exc}")
                    continue
                if mapped:
                    fields.append(mapped)
            if p.telemetry is not None:
                events.append((p.telemetry, doc))
        return (tuple(fields), tuple(events)) if fields or events else _NOTHING

    def apply(
        self,
        line: str,
        ctx: Mapping[str, Any],
        *,
        robot_id: str,
        fleet: str,
        on_error: Callable[[str], None],
        into: dict[str, Any] | None = None,
    ) -> tuple[dict[str, Any], list[EncodedTelemetry]]:
        """The state fields and telemetry ``line`` yields; a mapping that fails calls ``on_error`` and is skipped.

        With ``into``, the fields are merged into it (and it is returned)."""
        fields, events = self.match(line, ctx)
        out: dict[str, Any] = {} if into is None else into
        for part in fields:
            merge_into(out, part)
        return out, replay(line, events, ctx, robot_id=robot_id, fleet=fleet, on_error=on_error)


def replay(
    line: str,
    events: tuple[_Event, ...],
    ctx: Mapping[str, Any],
    *,
    robot_id: str,
    fleet: str,
    on_error: Callable[[str], None],
) -> list[EncodedTelemetry]:
    """One arrival of ``line``: its mapping errors reported, its telemetry mapped (returned)."""
    telemetry: list[EncodedTelemetry] = []
    for event in events:
        if isinstance(event, str):
            on_error(event)
            continue
        normalizer, doc = event
        try:
            telemetry.extend(normalizer(doc, ctx, robot_id=robot_id, fleet=fleet))
        except MappingError as exc:
            on_error(f"{line[:200]!r}: {exc}")
    return telemetry


class LineMapper:
    """The patterns applied to one robot's lines, remembering what the lines seen lately yielded.

    A status stream repeats its lines (``Status: Going to goal_3`` every poll), and a line's fields
    depend on the line and the robot's context alone: each distinct line is matched and mapped once,
    then only looked up (at most ``size`` lines of at most ``longest`` characters are kept; all are
    forgotten when the context changes).
    """

    def __init__(
        self,
        patterns: CompiledPatterns,
        ctx: Mapping[str, Any],
        *,
        robot_id: str,
        fleet: str,
        on_error: Callable[[str], None],
        on_telemetry: Callable[[EncodedTelemetry], None],
        size: int = 512,
        longest: int = 1024,
    ):
        self._patterns = patterns
        self._ctx = ctx
        self._robot_id = robot_id
        self._fleet = fleet
        self._on_error = on_error
        self._on_telemetry = on_telemetry
        self._size = size
        self._longest = longest
        self._seen: dict[str, _Hit] = {}
        self._seen_ctx = dict(ctx)

    def _fresh(self) -> None:
        """Forget what was seen under another context (a mapping may read ``$name``)."""
        if self._ctx != self._seen_ctx:
            self._seen.clear()
            self._seen_ctx = dict(self._ctx)

    def _hit(self, line: str) -> _Hit:
        hit = self._seen.get(line)
        if hit is None:
            hit = self._patterns.match(line, self._ctx)
            if len(line) <= self._longest:
                if len(self._seen) >= self._size:
                    self._seen.clear()  # many distinct lines (a changing value): start over
                self._seen[line] = hit
        return hit

    def _arrived(self, line: str, events: tuple[_Event, ...]) -> None:
        for t in replay(line, events, self._ctx, robot_id=self._robot_id, fleet=self._fleet, on_error=self._on_error):
            self._on_telemetry(t)

    def line(self, line: str) -> dict[str, Any]:
        """One line: its errors and telemetry reported, its state fields returned (a new dict)."""
        self._fresh()
        fields, events = self._hit(line)
        if events:
            self._arrived(line, events)
        out: dict[str, Any] = {}
        for part in fields:
            merge_into(out, part)
        return out

    def lines(self, lines: list[str], into: dict[str, Any]) -> None:
        """Lines in order, their fields merged into ``into`` (as :meth:`line` after line would): each
        line's errors and telemetry reported every time it came, its fields merged once.

        Merging a line's fields again after others only matters where they overwrote it: when lines
        repeat, merging the distinct lines in the order they first came (which keys are new when), then,
        when some came again after others, in the order they last came (whose value wins), gives what
        merging every line in turn gives (a test holds the two equal).
        """
        self._fresh()
        first = dict.fromkeys(lines)
        hits = {line: self._hit(line) for line in first}
        if any(events for _, events in hits.values()):
            for line in lines:
                events = hits[line][1]
                if events:
                    self._arrived(line, events)
        if 2 * len(first) >= len(lines):  # few repeats: merging every line costs no more than twice each
            for line in lines:
                for part in hits[line][0]:
                    merge_into(into, part)
            return
        for fields, _ in hits.values():
            for part in fields:
                merge_into(into, part)
        if len(first) < len(lines):
            last = list(dict.fromkeys(reversed(lines)))
            last.reverse()
            if last != list(first):
                for line in last:
                    for part in hits[line][0]:
                        merge_into(into, part)


class FrameFeed:
    """What a decoded binary frame feeds: a state normalizer and telemetry."""

    def __init__(self, spec: FrameMapping):
        self.state = StateNormalizer(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None
