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

__all__ = ["CompiledPatterns", "FrameFeed"]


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


class CompiledPatterns:
    """Every line pattern of a connector, compiled once."""

    def __init__(self, specs: list[LinePattern]):
        self._patterns = tuple(_Pattern(s) for s in specs)
        # by a line's first character, the patterns that can match it, in their order
        self._anywhere = tuple(p for p in self._patterns if not p.prefix)
        self._by_first = {c: tuple(p for p in self._patterns if not p.prefix or p.prefix[0] == c)
                          for c in {p.prefix[0] for p in self._patterns if p.prefix}}

    def __bool__(self) -> bool:
        return bool(self._patterns)

    def apply(self, line: str, ctx: Mapping[str, Any], *, robot_id: str, fleet: str,
              on_error: Callable[[str], None],
              into: dict[str, Any] | None = None) -> tuple[dict[str, Any], list[EncodedTelemetry]]:
        """The state fields and telemetry ``line`` yields; a mapping that fails calls ``on_error`` and is skipped.

        With ``into``, the fields are merged into it (and it is returned): the lines of one read, or of
        one poll reply, collect into one dict instead of a new one per line.
        """
        fields: dict[str, Any] = {} if into is None else into
        telemetry: list[EncodedTelemetry] = []
        for p in self._by_first.get(line[:1], self._anywhere):
            if p.prefix and not line.startswith(p.prefix):  # cannot match: skip the regex
                continue
            m = p.search(line)
            if m is None:
                continue
            doc = m.groupdict()
            doc["line"] = line
            try:
                if p.state is not None:
                    merge_into(fields, p.state(doc, ctx))
                if p.telemetry is not None:
                    telemetry.extend(p.telemetry(doc, ctx, robot_id=robot_id, fleet=fleet))
            except MappingError as exc:
                on_error(f"{line[:200]!r}: {exc}")
        return fields, telemetry


class FrameFeed:
    """What a decoded binary frame feeds: a state normalizer and telemetry."""

    def __init__(self, spec: FrameMapping):
        self.state = StateNormalizer(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None
