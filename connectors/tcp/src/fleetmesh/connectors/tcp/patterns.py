"""Line patterns and binary frames into schema fields.

A line is searched with every configured pattern; each match's named groups
(plus ``line``) are a document for that pattern's mapping, in the shared
mapping language. The fields of all matches merge into one partial RobotState.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from fleetmesh.connectors.tcp.config import FrameMapping, LinePattern
from fleetmesh.gateway.sdk import (
    CompiledMapping,
    EncodedTelemetry,
    FieldSpec,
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


def _reads_groups_only(specs: Mapping[str, FieldSpec], groups: set[str]) -> bool:
    """Whether a mapping reads nothing but the regex's named groups (by name): then it can be handed the
    match itself (``m["x"]`` is what ``m.groupdict()["x"]`` holds), with no document built."""
    return all(
        s.first is None and s.items is None and s.each is None and (s.path is None or s.path in groups)
        for s in specs.values()
    )


def _nested(targets: Iterable[str]) -> bool:
    """Whether one target lies inside another (``battery`` and ``battery.percent``)."""
    known = set(targets)
    for target in known:
        parts = target.split(".")
        if any(".".join(parts[:depth]) in known for depth in range(1, len(parts))):
            return True
    return False


def _plain_values(specs: Mapping[str, FieldSpec]) -> bool:
    """Whether no value of a mapping over a line's document (its groups' texts and the line) can be a dict:
    it reads no context (``$name``) and has no ``first`` or ``items``, none of its constants, map values or
    defaults is a dict, and no target lies inside another."""
    if _nested(specs):
        return False
    for spec in specs.values():
        if spec.first is not None or spec.items is not None or (spec.path or "").startswith("$"):
            return False
        values = [spec.const] if spec.path is None else list((spec.map or {}).values())
        if "default" in spec.model_fields_set:
            values.append(spec.default)
        if any(isinstance(v, Mapping) for v in values):
            return False
    return True


class _Pattern:
    __slots__ = ("direct", "fixed", "plain", "prefix", "regex", "search", "state", "targets", "telemetry")

    def __init__(self, spec: LinePattern):
        self.regex = spec._regex
        self.search = spec._regex.search
        self.prefix = literal_prefix(spec._regex)
        self.state: CompiledMapping | None = compile_mapping(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None
        fields = spec.state.root if spec.state is not None else {}
        self.direct = _reads_groups_only(fields, set(spec._regex.groupindex) - {"line"})
        """The state mapping is handed the match, not a document of its groups and ``line``."""
        self.plain = _plain_values(fields)
        """No value this pattern yields is a dict."""
        self.fixed = self.plain and not any(s.optional for s in fields.values())
        """Every state this pattern yields has the same nested keys, in the same order."""
        self.targets = tuple(fields)


_Event = str | tuple[TelemetryNormalizer, dict[str, Any]]
"""What a line yields besides state fields, each time it comes: a mapping error's message, or a telemetry
normalizer and the match's document (telemetry is stamped with the time, so it is mapped every time)."""

_Shape = tuple[int, ...] | object
"""Which patterns gave a line's fields when each of them always gives the same shape (two lines of one
shape: the later one's fields overwrite all of the earlier one's); when some pattern's shape varies, an
object of the line's own (only the same line has the same shape then)."""

_Hit = tuple[tuple[dict[str, Any], ...], tuple[_Event, ...], _Shape]
"""A line's state fields (each matching pattern's, merged in turn; never changed once made), events and shape."""

_NOTHING: _Hit = ((), (), ())


class CompiledPatterns:
    """Every line pattern of a connector, compiled once."""

    def __init__(self, specs: list[LinePattern]):
        self._patterns = tuple(_Pattern(s) for s in specs)
        # by a line's first character, the patterns that can match it, in their order, as the tuples the
        # matching loop unpacks (a pattern without a prefix has "", which every line starts with)
        rows = tuple(
            (p.prefix, (i, p.search, p.state, p.direct, p.fixed, p.telemetry)) for i, p in enumerate(self._patterns)
        )
        self._anywhere = tuple(row for row in rows if not row[0])
        self._by_first = {
            c: tuple(row for row in rows if not row[0] or row[0][0] == c) for c in {row[0][0] for row in rows if row[0]}
        }

        stateful = [p for p in self._patterns if p.state is not None]
        self.orderly = all(p.plain for p in stateful) and not _nested(t for p in stateful for t in p.targets)
        """No line's fields can turn a dict of another's into a value or back: merging a key again then
        changes its value, never where it stands (what :meth:`LineMapper.lines` relies on)."""

    def __bool__(self) -> bool:
        return bool(self._patterns)

    def match(self, line: str, ctx: Mapping[str, Any]) -> _Hit:
        """What ``line`` yields: each matching pattern's state fields (one whose mapping fails: none), its
        events, and its shape.

        The same line and context give the same result (mappings are pure): :class:`LineMapper` reuses it."""
        fields: tuple[dict[str, Any], ...] = ()
        events: tuple[_Event, ...] = ()
        shape: tuple[int, ...] | None = ()
        for prefix, row in self._by_first.get(line[:1], self._anywhere):
            if not line.startswith(prefix):  # cannot match: skip the regex
                continue
            index, search, state, direct, fixed, telemetry = row
            m = search(line)
            if m is None:
                continue
            doc = None
            if state is not None:
                if not direct:
                    doc = m.groupdict()
                    doc["line"] = line
                try:
                    mapped = state(m if doc is None else doc, ctx)
                except MappingError as exc:
                    events += (f"{line[:200]!r}: {exc}",)
                    continue
                if mapped:
                    fields += (mapped,)
                    shape = (*shape, index) if fixed and shape is not None else None
            if telemetry is not None:
                if doc is None:
                    doc = m.groupdict()
                    doc["line"] = line
                events += ((telemetry, doc),)
        if not fields and not events:
            return _NOTHING
        return fields, events, object() if shape is None else shape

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
        fields, events, _ = self.match(line, ctx)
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
        """``line`` matched and mapped, and kept (when not too long) for the next time it comes."""
        hit = self._patterns.match(line, self._ctx)
        if len(line) <= self._longest:
            seen = self._seen
            if len(seen) >= self._size:
                seen.clear()  # many distinct lines (a changing value): start over
            seen[line] = hit
        return hit

    def _arrived(self, line: str, events: tuple[_Event, ...]) -> None:
        for t in replay(line, events, self._ctx, robot_id=self._robot_id, fleet=self._fleet, on_error=self._on_error):
            self._on_telemetry(t)

    def line(self, line: str) -> dict[str, Any]:
        """One line: its errors and telemetry reported, its state fields returned (a new dict)."""
        self._fresh()
        fields, events, _ = self._seen.get(line) or self._hit(line)
        if events:
            self._arrived(line, events)
        if len(fields) == 1:
            return _copy_dicts(fields[0])  # type: ignore[no-any-return]
        out: dict[str, Any] = {}
        for part in fields:
            merge_into(out, part)
        return out

    def lines(self, lines: list[str], into: dict[str, Any]) -> None:
        """Lines in order, their fields merged into ``into`` (as :meth:`line` after line would): each
        line's errors and telemetry reported every time it came, its fields merged at most twice per
        distinct line (or line shape) when the patterns are :attr:`~CompiledPatterns.orderly`, else
        once per line. ``into`` holds fields of these patterns, or nothing.

        Merging a line's fields again after others only matters where they overwrote it: when lines
        repeat, merging the distinct lines in the order they first came (which keys are new when), then,
        when some came again after others, in the order they last came (whose value wins), gives what
        merging every line in turn gives (a test holds the two equal), provided no merge turns a dict
        into a value or back (the keys of a dict made anew would come in another order). Lines of one
        shape (the same patterns, each always giving the same keys) count as one line here: the later
        one's fields overwrite every value of the earlier one's.
        """
        self._fresh()
        seen = self._seen
        if not self._patterns.orderly:  # a later line may turn a dict into a value and back: each in turn
            for line in lines:
                line_fields, events, _ = seen.get(line) or self._hit(line)
                if events:
                    self._arrived(line, events)
                for part in line_fields:
                    merge_into(into, part)
            return
        first = dict.fromkeys(lines)
        if 2 * len(first) < len(lines):  # many repeats: the distinct lines' hits, merged once or twice each
            hits = {line: seen.get(line) or self._hit(line) for line in first}
            if any(hit[1] for hit in hits.values()):
                for line in lines:
                    events = hits[line][1]
                    if events:
                        self._arrived(line, events)
            distinct = list(first)
            fields = {line: hit[0] for line, hit in hits.items()}
            _merge(into, distinct, fields)
            last = list(dict.fromkeys(reversed(lines)))
            last.reverse()
            if last != distinct:
                _merge(into, last, fields)
            return
        # few repeats (changing values): by shape (the lines without fields have one: nothing to merge)
        keys: list[_Shape] = []
        parts: list[tuple[dict[str, Any], ...]] = []
        hit_of, add_key, add_part = self._hit, keys.append, parts.append
        for line in lines:
            line_fields, events, shape = seen.get(line) or hit_of(line)
            if events:
                self._arrived(line, events)
            add_key(shape)
            add_part(line_fields)
        latest = dict(zip(keys, parts, strict=True))  # the keys in the order they first came, each its last fields
        if len(latest) == len(parts):  # no shape came twice
            _merge(into, latest, latest)
            return
        earliest = dict(zip(reversed(keys), reversed(parts), strict=True))  # each its first fields
        _merge(into, latest, earliest)
        _merge(into, reversed(earliest), latest)  # in the order they last came


def _merge(into: dict[str, Any], order: Iterable[Any], fields: Mapping[Any, tuple[dict[str, Any], ...]]) -> None:
    """Merge the fields of each key of ``order``, in that order."""
    for key in order:
        for part in fields[key]:
            merge_into(into, part)


class FrameFeed:
    """What a decoded binary frame feeds: a state normalizer and telemetry."""

    def __init__(self, spec: FrameMapping):
        self.state = StateNormalizer(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None
