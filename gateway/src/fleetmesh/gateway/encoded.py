"""Schema messages already serialized: published as they are, parsed back only when a model is needed.

The hot path of a connector (one vendor message in, one bus message out) need
not build a pydantic model only to serialize it again: a normalizer that can
prove its output valid writes the JSON itself and wraps it in an
:class:`Encoded`. Whoever needs the model (an egress hook) calls
:meth:`Encoded.model`, which validates the bytes once.
"""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel

from fleetmesh.schemas import Telemetry

__all__ = ["Encoded", "EncodedTelemetry", "to_json"]

M = TypeVar("M", bound=BaseModel)


def to_json(model: BaseModel) -> bytes:
    """The bus form of a schema message: JSON, ``None`` fields left out."""
    return model.__pydantic_serializer__.to_json(model, exclude_none=True)


class Encoded(Generic[M]):
    """The JSON of a message of schema ``kind``; :meth:`model` parses it (once) when needed."""

    __slots__ = ("_model", "data", "kind")

    def __init__(self, kind: type[M], data: bytes, model: M | None = None):
        self.kind = kind
        self.data = data
        self._model = model

    @classmethod
    def of(cls, model: M) -> Encoded[M]:
        """Serialize ``model``."""
        return cls(type(model), to_json(model), model)

    def model(self) -> M:
        """The message as its model (validated from the bytes on first use)."""
        if self._model is None:
            self._model = self.kind.model_validate_json(self.data)
        return self._model

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.kind.__name__}, {self.data[:60]!r})"


class EncodedTelemetry(Encoded[Telemetry]):
    """A Telemetry message's JSON and its stream name (the last key segment)."""

    __slots__ = ("name",)

    def __init__(self, data: bytes, name: str, model: Telemetry | None = None):
        super().__init__(Telemetry, data, model)
        self.name = name

    @classmethod
    def of_telemetry(cls, model: Telemetry) -> EncodedTelemetry:
        """Serialize a Telemetry model."""
        return cls(to_json(model), model.name, model)
