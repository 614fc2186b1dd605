"""Schema messages already serialized: published as they are, parsed back only when a model is needed.

The hot path of a connector (one vendor message in, one bus message out) need
not build a pydantic model only to serialize it again: a normalizer that can
prove its output valid writes the JSON itself and wraps it in an
:class:`Encoded`. Whoever needs the model (an egress hook) calls
:meth:`Encoded.model`, which validates the bytes once.
"""

from __future__ import annotations

import enum
import math
import types
import typing
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any, Generic, Literal, TypeVar

import annotated_types
import orjson
from pydantic import AwareDatetime, BaseModel

from fleetmesh.schemas import Telemetry
from fleetmesh.schemas.models import _double_sized, _finite_tree

__all__ = ["REFUSED", "DirectJson", "Encoded", "EncodedTelemetry", "to_json"]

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


# --------------------------------------------------------------------------- JSON valid by construction

_NO: Any = object()
"""What a field converter returns for a value it cannot prove valid (the model decides instead)."""
REFUSED: Any = _NO

_INT_EXACT = 2**53  # an int a double holds exactly: float() of it is what the model makes of it
_INT_LOW, _INT_HIGH = -(2**63), 2**64 - 1  # an int kept as it is: what orjson writes (the model writes it alike)
_PLAIN_EXTRA = (str, bool, int, float)

Convert = Callable[[Any], Any]


def _float(metadata: list[Any]) -> Convert | None:
    lo = hi = None
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            lo = float(m.ge)  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Le):
            hi = float(m.le)  # type: ignore[arg-type]
        else:
            return None

    def conv(v: Any) -> Any:
        t = type(v)
        if t is float:
            if not math.isfinite(v):
                return _NO
        elif t is int:
            if not -_INT_EXACT <= v <= _INT_EXACT:
                return _NO
            v = float(v)
        else:
            return _NO
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            return _NO
        return v

    return conv


def _exact(tp: type) -> Convert:
    return lambda v: v if type(v) is tp else _NO


def _int(v: Any) -> Any:
    return v if type(v) is int and _INT_LOW <= v <= _INT_HIGH else _NO


def _free_value(v: Any) -> bool:
    t = type(v)
    if t is float:
        return math.isfinite(v)
    if t is int:
        return _INT_LOW <= v <= _INT_HIGH
    return t is str or t is bool


def _free_form(v: Any) -> Any:
    """A flat free-form object of plain values (nesting, None and the like: the model decides)."""
    if type(v) is not dict:
        return _NO
    for key, value in v.items():
        if type(key) is not str or not _free_value(value):
            return _NO
    return v


def _converter(annotation: Any, metadata: list[Any]) -> Convert | None:
    """How a value of ``annotation`` is checked and written; None when this is not one of the plain shapes."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        inner, *extra = typing.get_args(annotation)
        return _converter(inner, [*metadata, *extra])
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        convs = [_converter(a, metadata) for a in args]
        if any(c is None for c in convs):
            return None
        nullable = len(args) < len(typing.get_args(annotation))
        if len(convs) == 1:
            one = convs[0]
            assert one is not None
            return (lambda v: None if v is None else one(v)) if nullable else one
        scalar = {float, int, bool, str}
        plain = [typing.get_args(a)[0] if typing.get_origin(a) is typing.Annotated else a for a in args]
        if not set(plain) <= scalar:
            return None
        # a union of scalars: the model keeps a value of exactly one of its types as it is
        by_type = dict(zip(plain, convs, strict=True))

        def union(v: Any) -> Any:
            if v is None:
                return None if nullable else _NO
            c = by_type.get(type(v))
            return _NO if c is None else c(v)

        return union
    for m in metadata:
        func = getattr(m, "func", None)
        if func is _double_sized and annotation is int:
            return _int
        if func is _finite_tree and origin is dict:
            return _free_form
    if annotation is float:
        return _float(metadata)
    if metadata:
        return None
    if annotation in (str, bool):
        return _exact(annotation)
    if origin is Literal:
        allowed = {a: a for a in typing.get_args(annotation) if type(a) is str}
        return lambda v: allowed.get(v, _NO) if type(v) is str else _NO
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        values = {m.value: m.value for m in annotation}
        return lambda v: values.get(v, _NO) if type(v) is str or type(v) is annotation else _NO
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return _compile_object(annotation)
    if origin is list:
        (item,) = typing.get_args(annotation)
        each = _converter(item, [])
        if each is None:
            return None

        def items(v: Any) -> Any:
            if type(v) is not list:
                return _NO
            out = [each(x) for x in v]
            return _NO if any(x is _NO for x in out) else out

        return items
    return None


_Field = tuple[str, Convert | None, Any, Callable[[], Any] | None]


def _model_fields(model: type[BaseModel]) -> tuple[_Field, ...] | None:
    """Each field's name, converter (None: only its default can be proved), default and default factory;
    None for a model whose validators or aliases this cannot follow."""
    decorators = model.__pydantic_decorators__
    if (
        decorators.validators
        or decorators.field_validators
        or decorators.root_validators
        or decorators.model_validators
        or decorators.field_serializers
        or decorators.model_serializers
        or decorators.computed_fields
        or model.model_config.get("extra") != "forbid"
    ):
        return None
    out: list[_Field] = []
    for name, info in model.model_fields.items():
        if info.alias is not None or info.serialization_alias is not None:
            return None
        conv = _converter(info.annotation, list(info.metadata))
        if info.default_factory is not None:
            out.append((name, conv, _NO, info.default_factory))  # type: ignore[arg-type]
        else:
            default = _NO if info.is_required() else info.default
            out.append((name, conv, default.value if isinstance(default, enum.Enum) else default, None))
    return tuple(out)


def _strip_optional(annotation: Any) -> tuple[Any, bool]:
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(annotation)):
            return args[0], True
    return annotation, False


def _list_of_model(annotation: Any) -> type[BaseModel] | None:
    if typing.get_origin(annotation) is list:
        (item,) = typing.get_args(annotation)
        if isinstance(item, type) and issubclass(item, BaseModel):
            return item
    return None


def _scalar_union(annotation: Any) -> set[str] | None:
    """The scalar types of a union of str, bool, float and int (a DoubleInt), when int comes with float
    (a float-only union would turn an int into a float); None for any other union."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return None
    kinds = set()
    for arg in typing.get_args(annotation):
        if arg is type(None):
            continue
        if typing.get_origin(arg) is typing.Annotated:
            inner, *extra = typing.get_args(arg)
            if inner is not int or any(getattr(m, "func", None) is not _double_sized for m in extra):
                return None
            arg = inner
        if arg not in (str, bool, float, int):
            return None
        kinds.add(arg.__name__)
    return None if "float" in kinds and "int" not in kinds else kinds


class _Gen:
    """Writes one function that checks and fills a dict of a model's fields, the checks of plain fields
    inlined (a call per field costs more than the check): ``obj(doc)`` returns the dict to write, or _NO."""

    def __init__(self) -> None:
        self.env: dict[str, Any] = {"_NO": _NO, "_B": _INT_EXACT}
        self.lines: list[str] = []
        self.n = 0

    def name(self, prefix: str, value: Any = None) -> str:
        self.n += 1
        key = f"{prefix}{self.n}"
        if value is not None:
            self.env[key] = value
        return key

    def fill(self, factory: Callable[[], Any]) -> str:
        """The expression of a default factory's value: a literal for an empty list or dict, a call
        of the factory otherwise."""
        if factory is list:
            return "[]"
        if factory is dict:
            return "{}"
        return f"{self.name('f', factory)}()"

    def model(self, model: type[BaseModel], doc: str, out: str, pad: str) -> bool:
        fields = _model_fields(model)
        if fields is None:
            return False
        names = self.name("names", frozenset(name for name, *_ in fields))
        emit = self.lines.append
        # a keys view compared with a set: no temporary set built from the dict, as issuperset() would
        emit(f"{pad}if not {doc}.keys() <= {names}:")
        emit(f"{pad}    return _NO")
        emit(f"{pad}{out} = {{}}")
        for field, conv, default, factory in fields:
            info = model.model_fields[field]
            v = self.name("v")
            slot = f"{out}[{field!r}]"
            if default is _NO and factory is None:  # required: one lookup (a try costs nothing until it fails)
                emit(f"{pad}try:")
                emit(f"{pad}    {v} = {doc}[{field!r}]")
                emit(f"{pad}except KeyError:")
                emit(f"{pad}    return _NO")
                inner = pad
            else:
                # `in` and a subscript, not .get(): a method call per field costs more than the checks
                emit(f"{pad}if {field!r} not in {doc}:")
                if factory is not None:
                    emit(f"{pad}    {slot} = {self.fill(factory)}")
                elif default is None:  # None is left out, given or not
                    emit(f"{pad}    pass")
                else:
                    emit(f"{pad}    {slot} = {self.name('d', default)}")
                emit(f"{pad}else:")
                emit(f"{pad}    {v} = {doc}[{field!r}]")
                inner = pad + "    "
            first = len(self.lines)
            if default is None:
                emit(f"{inner}if {v} is None:")
                emit(f"{inner}    pass")
            if not self.value(
                info.annotation,
                list(info.metadata),
                conv,
                v,
                slot,
                inner,
                default is None,
                default is _NO and factory is None,
            ):
                return False
            head = self.lines[first]  # the first branch opens the chain (no branch at all: refused when given)
            self.lines[first] = (
                f"{inner}if True:" if head == f"{inner}else:" else head.replace(f"{inner}elif ", f"{inner}if ", 1)
            )
        return True

    def value(
        self,
        annotation: Any,
        metadata: list[Any],
        conv: Convert | None,
        v: str,
        slot: str,
        pad: str,
        none_handled: bool,
        required: bool,
    ) -> bool:
        """The ``elif`` branches that write a present ``v`` to ``slot`` (the last one: return _NO)."""
        emit = self.lines.append
        inner, nullable = _strip_optional(annotation)
        if nullable and none_handled is False:
            emit(f"{pad}elif {v} is None:")
            emit(f"{pad}    pass")
        if inner is float and conv is not None:
            checks = [f"{v} - {v} == 0.0"]  # false for a NaN or an infinity
            for m in metadata:
                if isinstance(m, annotated_types.Ge):
                    checks.append(f"{v} >= {float(m.ge)!r}")  # type: ignore[arg-type]
                elif isinstance(m, annotated_types.Le):
                    checks.append(f"{v} <= {float(m.le)!r}")  # type: ignore[arg-type]
            bounds = " and ".join(checks[1:])
            emit(f"{pad}elif type({v}) is float and {' and '.join(checks)}:")
            emit(f"{pad}    {slot} = {v}")
            emit(f"{pad}elif type({v}) is int and -_B <= {v} <= _B{' and ' + bounds if bounds else ''}:")
            emit(f"{pad}    {slot} = float({v})")
        elif inner is AwareDatetime and not metadata:  # a UTC time: orjson writes it as the model does
            env = self.name("utc", UTC), self.name("dt", datetime)
            emit(f"{pad}elif type({v}) is {env[1]} and {v}.tzinfo is {env[0]}:")
            emit(f"{pad}    {slot} = {v}")
        elif inner in (str, bool) and not metadata:
            emit(f"{pad}elif type({v}) is {inner.__name__}:")
            emit(f"{pad}    {slot} = {v}")
        elif isinstance(inner, type) and issubclass(inner, enum.Enum) and not metadata:
            values = self.name("e", {m.value: m.value for m in inner})
            emit(f"{pad}elif (type({v}) is str or type({v}) is {self.name('t', inner)}) and {v} in {values}:")
            emit(f"{pad}    {slot} = {values}[{v}]")
        elif isinstance(inner, type) and issubclass(inner, BaseModel) and not metadata:
            sub = self.name("o")
            emit(f"{pad}elif type({v}) is dict:")
            if not self.model(inner, v, sub, pad + "    "):
                return False
            emit(f"{pad}    {slot} = {sub}")
        elif (item := _list_of_model(inner)) is not None and not metadata:
            items, it, sub = self.name("l"), self.name("i"), self.name("o")
            emit(f"{pad}elif type({v}) is list:")
            emit(f"{pad}    {items} = []")
            emit(f"{pad}    for {it} in {v}:")
            emit(f"{pad}        if type({it}) is not dict:")
            emit(f"{pad}            return _NO")
            if not self.model(item, it, sub, pad + "        "):
                return False
            emit(f"{pad}        {items}.append({sub})")
            emit(f"{pad}    {slot} = {items}")
        elif (kinds := _scalar_union(inner)) is not None and not metadata:
            # each value of exactly one of the union's types stays as it is (pydantic's smart union)
            if not required and type(None) in typing.get_args(inner):
                emit(f"{pad}elif {v} is None:")
                emit(f"{pad}    pass")
            exact = [k for k in ("str", "bool") if k in kinds]
            if exact:
                emit(f"{pad}elif {' or '.join(f'type({v}) is {k}' for k in exact)}:")
                emit(f"{pad}    {slot} = {v}")
            if "float" in kinds:
                emit(f"{pad}elif type({v}) is float and {v} - {v} == 0.0:")
                emit(f"{pad}    {slot} = {v}")
            if "int" in kinds:
                emit(f"{pad}elif type({v}) is int and {_INT_LOW} <= {v} <= {_INT_HIGH}:")
                emit(f"{pad}    {slot} = {v}")
        elif conv is _free_form:  # _free_form inlined: a flat object of plain values
            key, x, t = self.name("k"), self.name("x"), self.name("t")
            emit(f"{pad}elif type({v}) is dict:")
            emit(f"{pad}    for {key}, {x} in {v}.items():")
            emit(f"{pad}        {t} = type({x})")
            emit(f"{pad}        if type({key}) is not str:")
            emit(f"{pad}            return _NO")
            emit(
                f"{pad}        if {t} is str or {t} is bool or ({t} is float and {x} - {x} == 0.0)"
                f" or ({t} is int and {_INT_LOW} <= {x} <= {_INT_HIGH}):"
            )
            emit(f"{pad}            continue")
            emit(f"{pad}        return _NO")
            emit(f"{pad}    {slot} = {v}")
        elif conv is not None:
            w = self.name("w")
            if required:  # a required None would be left out of the JSON, which then fails the schema
                emit(f"{pad}elif ({w} := {self.name('c', conv)}({v})) is not _NO and {w} is not None:")
                emit(f"{pad}    {slot} = {w}")
            else:
                emit(f"{pad}elif ({w} := {self.name('c', conv)}({v})) is not _NO:")
                emit(f"{pad}    if {w} is not None:")  # exclude_none
                emit(f"{pad}        {slot} = {w}")
        emit(f"{pad}else:")
        emit(f"{pad}    return _NO")
        return True


def _generate_object(model: type[BaseModel]) -> Convert | None:
    """``model``'s checker of a dict, generated once (like the mapping compiler: nothing interpreted per
    message); None for a model whose validators or aliases this cannot follow."""
    gen = _Gen()
    gen.lines.append("def obj(doc):")
    if not gen.model(model, "doc", "out", "    "):
        return None
    gen.lines.append("    return out")
    exec(compile("\n".join(gen.lines) + "\n", f"<fleetmesh json {model.__name__}>", "exec"), gen.env)
    fn: Convert = gen.env["obj"]
    return fn


def _compile_object(model: type[BaseModel]) -> Convert | None:
    """:func:`_generate_object`'s checker, for any value (not a dict: _NO)."""
    fn = _generate_object(model)
    if fn is None:
        return None
    return lambda v: fn(v) if type(v) is dict else _NO


class DirectJson:
    """The JSON of a schema message written straight from plain fields, when they are valid by construction.

    Built once per schema from its fields' types: exact str, bool, enum values, finite floats (an int
    that a double holds exactly becomes a float, as the model makes it), nested objects, lists, flat
    free-form objects of plain values, UTC datetimes; defaults are filled in and ``None`` fields left out. The bytes
    are those :func:`to_json` writes for the validated model (a test holds the two equal). Anything
    else (a NaN, a string for a number, a nested ``extra``, a timestamp as text) gets None: the model
    then validates it, with its own error.
    """

    def __init__(self, model: type[BaseModel]):
        obj = _generate_object(model)
        if obj is None:
            raise TypeError(f"{model.__name__} has validators or aliases: its JSON cannot be written directly")
        self._object = obj

    @staticmethod
    def field(model: type[BaseModel], name: str) -> Callable[[Any], Any]:
        """The check of one field of ``model``, as the whole message's: ``check(value)`` is the value as
        the JSON holds it, or :data:`REFUSED` when the model must decide. For a writer whose other fields
        are fixed (a telemetry stream's names and units), which then checks only what varies."""
        info = model.model_fields[name]
        conv = _converter(info.annotation, list(info.metadata))
        if conv is None:
            raise TypeError(f"{model.__name__}.{name} cannot be written directly")
        return conv

    def __call__(self, fields: dict[str, Any]) -> bytes | None:
        """The message's JSON (``fields``: a dict), or None when the model must decide."""
        doc = self._object(fields)
        if doc is _NO:
            return None
        try:
            return orjson.dumps(doc, option=orjson.OPT_UTC_Z)
        except orjson.JSONEncodeError:  # a lone surrogate: the model's way
            return None
