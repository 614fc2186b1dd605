"""From a vendor document to schema messages, through a compiled mapping.

Connectors hold a :class:`StateNormalizer` and :class:`TelemetryNormalizer`
built from their config at load time and call them per message.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import orjson
from pydantic import Field, TypeAdapter, ValidationError

from fleetmesh.gateway.lang.encoded import REFUSED, DirectJson, EncodedTelemetry
from fleetmesh.gateway.lang.mapping import FieldSpec, MappingError, MappingSpec, compile_checked, compile_mapping
from fleetmesh.gateway.units import UNITS
from fleetmesh.schemas import Reading, RobotState, Telemetry
from fleetmesh.schemas.models import SCHEMA_VERSION, utcnow

__all__ = ["STATE_HEAD", "ReadingSpec", "StateNormalizer", "TelemetryNormalizer", "TelemetrySpec"]


class ReadingSpec(FieldSpec):
    """A telemetry reading: a FieldSpec plus the unit symbol to publish."""

    symbol: str | None = Field(
        None, description="Unit symbol published with the reading (default: the SI symbol of 'unit')."
    )


TelemetrySpec = dict[str, dict[str, ReadingSpec]]
"""Telemetry stream name -> reading name -> ReadingSpec."""

_TELEMETRY: TypeAdapter[TelemetrySpec] = TypeAdapter(TelemetrySpec)
_validate_telemetry = Telemetry.__pydantic_validator__.validate_python
_reading_value = DirectJson.field(Reading, "value")


STATE_HEAD = ("schema_version", "robot_id", "fleet", "vendor", "model")
"""RobotState's first fields, which a robot handle gives :meth:`StateNormalizer.encode` (its ids, config)."""


class StateNormalizer:
    """Maps a document to RobotState fields (a robot handle validates them, with the other sources' fields);
    raises MappingError with the reason.

    The mapping is compiled twice: alone (:meth:`partial`), and into RobotState (:attr:`encode`), its
    values tested against the schema as they are mapped, so that the state's JSON is written from them
    with nothing checked twice (see :func:`~fleetmesh.gateway.lang.mapping.compile_checked`).
    """

    def __init__(self, spec: MappingSpec | Mapping[str, Any]):
        self._mapping = compile_mapping(spec)
        self.encode: Callable[[Any, Mapping[str, Any], dict[str, Any]], tuple[dict[str, Any], bytes | None]]
        self.encode = compile_checked(spec, RobotState, STATE_HEAD)
        """``encode(doc, ctx, head)``: the mapped fields (as :meth:`partial`'s) and, when they alone make
        the state, its JSON: ``head`` (:data:`STATE_HEAD`'s values, checked, in order, vendor and model
        only when set), the fields and the defaults. None instead of the JSON when a value is not one
        the schema's JSON holds as it is (the model, or DirectJson, decides then)."""

    def partial(self, doc: Any, ctx: Mapping[str, Any]) -> dict[str, Any]:
        """The mapped fields alone, unvalidated: for connectors that assemble a state from several sources."""
        return self._mapping(doc, ctx)


class TelemetryNormalizer:
    """Maps a document to one Telemetry message per configured stream, as its JSON.

    When every mapped value is a plain scalar (what a JSON document or a
    regex match yields) the message is valid by construction: its JSON is
    written directly, exactly as the model would serialize it (a test holds
    the two to the same bytes), without building the model. What is valid
    by construction is :class:`~fleetmesh.gateway.lang.encoded.DirectJson`'s
    rule, as for the state; only the values are checked per message (its
    check of ``Reading.value``), the names, units and ids being fixed texts.
    Anything else takes the model's validation, and its error.
    """

    def __init__(self, spec: TelemetrySpec | Mapping[str, Mapping[str, Any]]):
        """``spec``: stream -> reading -> ReadingSpec (or its config dict, validated here)."""
        self._streams = []
        for name, readings in _TELEMETRY.validate_python(spec).items():
            mapping = compile_mapping(readings)
            symbols = {
                r: (s.symbol if s.symbol is not None else (UNITS[s.unit].si if s.unit else None))
                for r, s in readings.items()
            }
            self._streams.append((name, mapping, symbols))

    def __bool__(self) -> bool:
        return bool(self._streams)

    def __call__(self, doc: Any, ctx: Mapping[str, Any], *, robot_id: str, fleet: str) -> list[EncodedTelemetry]:
        out = []
        for name, mapping, symbols in self._streams:
            # a reading without a value (a null default) is left out: on the bus, where None fields are
            # not written, it would lose its required value
            readings = []
            plain = True
            for r, v in mapping(doc, ctx).items():
                if v is None:
                    continue
                if _reading_value(v) is REFUSED:
                    plain = False
                unit = symbols[r]
                readings.append({"name": r, "value": v, "unit": unit} if unit is not None else {"name": r, "value": v})
            if not readings:
                continue
            if plain:  # every value valid by construction (names and units are the config's texts)
                try:
                    data = orjson.dumps(
                        {
                            "schema_version": SCHEMA_VERSION,
                            "robot_id": robot_id,
                            "fleet": fleet,
                            "name": name,
                            "timestamp": utcnow(),
                            "readings": readings,
                        },
                        option=orjson.OPT_UTC_Z,
                    )
                except orjson.JSONEncodeError:  # a lone surrogate: the model's way
                    pass
                else:
                    out.append(EncodedTelemetry(data, name))
                    continue
            _refuse_non_finite(name, readings)
            try:  # one validation per message, not one model per reading
                model = _validate_telemetry({"robot_id": robot_id, "fleet": fleet, "name": name, "readings": readings})
            except ValidationError as exc:
                raise MappingError.invalid(exc, f"telemetry {name}") from None
            out.append(EncodedTelemetry.of_telemetry(model))
        return out


_PLAIN = frozenset({str, int, float, bool})


def _refuse_non_finite(name: str, readings: list[dict[str, Any]]) -> None:
    """A NaN or an infinity among plain readings (up to the first value that is not plain: the model
    decides from there) raises MappingError, naming the reading."""
    for i, r in enumerate(readings):
        value = r["value"]
        if type(value) not in _PLAIN:
            return
        if type(value) is float and not math.isfinite(value):
            raise MappingError(
                f"telemetry {name}: readings.{i}.value: {r['name']} is {value}, not a finite number", "non_finite"
            )
