"""Line patterns and binary frames into schema fields.

A line is searched with every configured pattern; each match's named groups
(plus ``line``) are a document for that pattern's mapping, in the shared
mapping language. The fields of all matches merge into one partial RobotState.
"""

from __future__ import annotations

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
    merge_fields,
)

__all__ = ["CompiledPatterns", "FrameFeed"]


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
