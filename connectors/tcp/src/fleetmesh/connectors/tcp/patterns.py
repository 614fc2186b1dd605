"""Line patterns into schema fields, and regex patterns with ``${...}`` command fields.

A line is searched with every configured pattern; each match's named groups
(plus ``line``) are a document for that pattern's mapping, in the shared
mapping language. The fields of all matches merge into one partial RobotState.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Any

from fleetmesh.connectors.tcp.config import FrameMapping, LinePattern
from fleetmesh.gateway.encoded import EncodedTelemetry
from fleetmesh.gateway.mapping import (
    CompiledMapping,
    MappingError,
    Template,
    compile_mapping,
    merge_fields,
)
from fleetmesh.gateway.normalize import StateNormalizer, TelemetryNormalizer

__all__ = ["CompiledPatterns", "FrameFeed", "RegexTemplate"]

_FIELD_RE = re.compile(r"\$\{[^}]*\}")


class _Pattern:
    __slots__ = ("regex", "search", "state", "telemetry")

    def __init__(self, spec: LinePattern):
        self.regex = spec._regex
        self.search = spec._regex.search
        self.state: CompiledMapping | None = compile_mapping(spec.state) if spec.state is not None else None
        self.telemetry = TelemetryNormalizer(spec.telemetry) if spec.telemetry else None


class CompiledPatterns:
    """Every line pattern of a connector, compiled once."""

    def __init__(self, specs: list[LinePattern]):
        self._patterns = tuple(_Pattern(s) for s in specs)

    def __bool__(self) -> bool:
        return bool(self._patterns)

    def apply(self, line: str, ctx: Mapping[str, Any], *, robot_id: str, fleet: str,
              on_error: Callable[[str], None]) -> tuple[dict[str, Any], list[EncodedTelemetry]]:
        """The state fields and telemetry ``line`` yields; a mapping that fails calls ``on_error`` and is skipped."""
        fields: dict[str, Any] = {}
        telemetry: list[EncodedTelemetry] = []
        for p in self._patterns:
            m = p.search(line)
            if m is None:
                continue
            doc = m.groupdict()
            doc["line"] = line
            try:
                if p.state is not None:
                    fields = merge_fields(fields, p.state(doc, ctx))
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


class RegexTemplate:
    """A regex holding ``${path|filter}`` command fields: the filled values are matched literally.

    The fields use the shared template language (:class:`~fleetmesh.gateway.mapping.Template`);
    the text around them is a regex.
    """

    def __init__(self, source: str):
        self.source = source
        self._pieces: list[str | Template] = []
        pos = 0
        for m in _FIELD_RE.finditer(source):
            self._pieces.append(source[pos:m.start()])
            self._pieces.append(Template(m.group(0)))
            pos = m.end()
        self._pieces.append(source[pos:])
        self._static = re.compile(source) if len(self._pieces) == 1 else None

    def compile(self, ctx: Mapping[str, Any]) -> re.Pattern[str]:
        """The regex for one command; raises MappingError when the command lacks a field."""
        if self._static is not None:
            return self._static
        text = "".join(p if isinstance(p, str) else re.escape(str(p.render(ctx))) for p in self._pieces)
        return re.compile(text)

    def __repr__(self) -> str:
        return f"RegexTemplate({self.source!r})"
