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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Generic, Literal, TypeVar

import annotated_types
import orjson
from pydantic import AwareDatetime, BaseModel

from fleetmesh.schemas import Telemetry
from fleetmesh.schemas.models import _double_sized, _finite_tree

__all__ = ["REFUSED", "DirectJson", "Encoded", "EncodedTelemetry", "Known", "KnownJson", "leaf_test", "to_json"]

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


def _float_checks(v: str, metadata: list[Any]) -> list[str] | None:
    """The tests that a float ``v`` is finite and within the field's bounds; None for other constraints."""
    checks = [f"{v} - {v} == 0.0"]  # false for a NaN or an infinity
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            checks.append(f"{v} >= {float(m.ge)!r}")  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Le):
            checks.append(f"{v} <= {float(m.le)!r}")  # type: ignore[arg-type]
        else:
            return None
    return checks


def _free_test(v: str, t: str) -> str:
    """The test of one value of a flat free-form object (``t``: an expression of its type)."""
    return (
        f"{t} is str or {t} is bool or ({t} is float and {v} - {v} == 0.0)"
        f" or ({t} is int and {_INT_LOW} <= {v} <= {_INT_HIGH})"
    )


def _field_info(model: type[BaseModel], parts: Sequence[str]) -> tuple[Any, list[Any]] | None:
    """The annotation and metadata of the field at dotted ``parts`` of ``model`` (through nested models);
    ``(dict, [_finite_tree])`` stands for a key of a free-form object; None for no such field."""
    for i, part in enumerate(parts):
        info = model.model_fields.get(part)
        if info is None:
            return None
        inner, _ = _strip_optional(info.annotation)
        metadata = list(info.metadata)
        if i == len(parts) - 1:
            return inner, metadata
        if isinstance(inner, type) and issubclass(inner, BaseModel) and not metadata:
            model = inner
        elif any(getattr(m, "func", None) is _finite_tree for m in metadata) and i == len(parts) - 2:
            return dict, [_finite_tree]
        else:
            return None
    return None


def leaf_test(model: type[BaseModel], target: str, tag: str) -> tuple[str, dict[str, Any]] | None:
    """The test that a value of ``model``'s field at dotted ``target`` is exactly what its JSON holds (no
    conversion, not None), as a Python expression over ``{v}`` and the names it uses (suffixed ``tag``);
    None for a field whose values this cannot test (a list, a nested object, a union, a constraint).

    The one rule of :class:`DirectJson` for a single value, for a generated mapping to test its values as
    it maps them (its :class:`Known` then tells the writer what needs no second look)."""
    found = _field_info(model, target.split("."))
    if found is None:
        return None
    annotation, metadata = found
    if annotation is dict and metadata == [_finite_tree]:  # a key of `extra`
        return _free_test("{v}", "type({v})"), {}
    if annotation is float:
        checks = _float_checks("{v}", metadata)
        return None if checks is None else (" and ".join(["type({v}) is float", *checks]), {})
    if annotation is int and [getattr(m, "func", None) for m in metadata] == [_double_sized]:
        return f"type({{v}}) is int and {_INT_LOW} <= {{v}} <= {_INT_HIGH}", {}
    if metadata:
        return None
    if annotation in (str, bool):
        return f"type({{v}}) is {annotation.__name__}", {}
    if annotation is AwareDatetime:
        return f"type({{v}}) is dt{tag} and {{v}}.tzinfo is utc{tag}", {f"dt{tag}": datetime, f"utc{tag}": UTC}
    if typing.get_origin(annotation) is Literal or (isinstance(annotation, type) and issubclass(annotation, enum.Enum)):
        members = (
            typing.get_args(annotation) if typing.get_origin(annotation) is Literal else [m.value for m in annotation]
        )
        allowed = frozenset(a for a in members if type(a) is str)
        return f"type({{v}}) is str and {{v}} in lit{tag}", {f"lit{tag}": allowed}
    return None


@dataclass(frozen=True)
class Known:
    """What a generated mapping knows of one field of its output, for :class:`DirectJson` to write it.

    ``proven``: the value (when present) is exactly what the JSON holds, tested as it was mapped;
    ``always``: present in every output; ``fields``: a nested object's fields (the mapping's container).
    """

    proven: bool
    always: bool
    fields: Mapping[str, Known] | None = None


class _Gen:
    """Writes one function that checks and fills a dict of a model's fields, the checks of plain fields
    inlined (a call per field costs more than the check): ``obj(doc)`` returns the dict to write, or _NO."""

    def __init__(self) -> None:
        self.env: dict[str, Any] = {"_NO": _NO, "_B": _INT_EXACT}
        self.lines: list[str] = []
        self.n = 0
        self.refuse = "return _NO"
        """The statement for a value the model must decide."""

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
        emit(f"{pad}    {self.refuse}")
        emit(f"{pad}{out} = {{}}")
        return all(self.field(model, f, doc, out, pad) for f in fields)

    def field(self, model: type[BaseModel], field: _Field, doc: str, out: str, pad: str) -> bool:
        """The check and copy of one field of ``doc`` to ``out`` (its default when it is absent)."""
        name, conv, default, factory = field
        info = model.model_fields[name]
        emit = self.lines.append
        v = self.name("v")
        slot = f"{out}[{name!r}]"
        if default is _NO and factory is None:  # required: one lookup (a try costs nothing until it fails)
            emit(f"{pad}try:")
            emit(f"{pad}    {v} = {doc}[{name!r}]")
            emit(f"{pad}except KeyError:")
            emit(f"{pad}    {self.refuse}")
            inner = pad
        else:
            # `in` and a subscript, not .get(): a method call per field costs more than the checks
            emit(f"{pad}if {name!r} not in {doc}:")
            emit(f"{pad}    {self.default(slot, default, factory)}")
            emit(f"{pad}else:")
            emit(f"{pad}    {v} = {doc}[{name!r}]")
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

    def default(self, slot: str, default: Any, factory: Callable[[], Any] | None) -> str:
        """The statement for an absent field: its default written, nothing (None is left out), or refused."""
        if factory is not None:
            return f"{slot} = {self.fill(factory)}"
        if default is None:
            return "pass"
        if default is _NO:  # required
            return self.refuse
        return f"{slot} = {self.name('d', default)}"

    def known(
        self, model: type[BaseModel], doc: str, out: str, pad: str, shape: Mapping[str, Known], head: Sequence[str]
    ) -> bool:
        """Write ``doc``, a mapping's output of the shape ``shape``, as ``model``'s JSON: what the mapping
        proved is copied, what it did not is checked as :meth:`model` checks it, what it does not map gets
        its default. ``head``: the model's first fields, given by the caller (a dict ``head``, checked)."""
        fields = _model_fields(model)
        if fields is None or not shape.keys() <= {f for f, *_ in fields} or shape.keys() & set(head):
            return False
        emit = self.lines.append
        emit(f"{pad}{out} = head.copy()" if head else f"{pad}{out} = {{}}")
        for field in fields:
            name, conv, default, factory = field
            slot = f"{out}[{name!r}]"
            k = shape.get(name)
            if name in head:
                continue
            if k is None:
                if (line := self.default(slot, default, factory)) != "pass":
                    emit(f"{pad}{line}")
                continue
            sub, _ = _strip_optional(model.model_fields[name].annotation)
            nested = isinstance(sub, type) and issubclass(sub, BaseModel) and not model.model_fields[name].metadata
            rebuilt = k.fields is not None and nested and not self.shared(sub, k.fields)
            copied = (
                (k.fields is None and k.proven)  # the mapping's value, or its dict, is the JSON's
                or (k.fields is not None and nested and not rebuilt)
                or (
                    k.fields is not None
                    and conv is _free_form
                    and all(c.proven and not c.fields for c in k.fields.values())
                )
            )
            if not copied and not rebuilt:
                if not self.field(model, field, doc, out, pad):
                    return False
                continue
            inner = pad
            if not k.always:
                emit(f"{pad}if {name!r} in {doc}:")
                inner = pad + "    "
            value = f"{doc}[{name!r}]"
            if rebuilt:
                assert k.fields is not None
                v, value = self.name("v"), self.name("o")
                emit(f"{inner}{v} = {doc}[{name!r}]")
                if not self.known(sub, v, value, inner, k.fields, ()):
                    return False
            emit(f"{inner}{slot} = {value}")
            if not k.always and (line := self.default(slot, default, factory)) != "pass":
                emit(f"{pad}else:")
                emit(f"{pad}    {line}")
        return True

    def shared(self, model: type[BaseModel], shape: Mapping[str, Known]) -> bool:
        """Whether a mapping's dict of ``shape`` is already ``model``'s JSON object: proven values, in the
        model's order, and no default to fill in (every field it may lack defaults to None)."""
        fields = _model_fields(model)
        if fields is None or not all(k.proven and k.fields is None for k in shape.values()):
            return False
        order = [name for name, *_ in fields if name in shape]
        lacking = [(d, f) for name, _, d, f in fields if name not in shape or not shape[name].always]
        return order == list(shape) and all(d is None and f is None for d, f in lacking)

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
        if inner is float and conv is not None and (checks := _float_checks(v, metadata)) is not None:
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
            emit(f"{pad}            {self.refuse}")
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
            emit(f"{pad}            {self.refuse}")
            emit(f"{pad}        if {_free_test(x, t)}:")
            emit(f"{pad}            continue")
            emit(f"{pad}        {self.refuse}")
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
        emit(f"{pad}    {self.refuse}")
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


class KnownJson:
    """The JSON of a schema message from a generated mapping's output, whose shape it knows (:class:`Known`).

    :class:`DirectJson`'s rule, generated for one mapping: the fields the mapping tested as it mapped
    them are copied (a nested object of the mapping's, already in the model's order and complete, is
    written as it is), the others checked as DirectJson checks them, the fields it does not map get
    their defaults; no key is looked for that the mapping cannot yield. The same bytes as DirectJson's
    (a test holds them equal), for an output whose tests all held.

    :attr:`write` ``(fields, head)`` is the generated function: the JSON of the mapping's output
    ``fields`` (every test of it held) after ``head``, a dict of the model's first fields (checked, in
    order), or None when the model must decide.
    """

    def __init__(self, model: type[BaseModel], shape: Mapping[str, Known], head: Sequence[str] = ()):
        """``head``: the names of the model's first fields, which the caller gives as a dict."""
        gen = _Gen()
        gen.refuse = "return None"
        gen.env.update(_dumps=orjson.dumps, _UTC=orjson.OPT_UTC_Z, _JE=orjson.JSONEncodeError)
        gen.lines.append("def write(doc, head):")
        if list(model.model_fields)[: len(head)] != list(head) or not gen.known(
            model, "doc", "out", "    ", shape, head
        ):
            raise TypeError(f"{model.__name__}: this mapping's output cannot be written directly")
        gen.lines += [
            "    try:",
            "        return _dumps(out, option=_UTC)",
            "    except _JE:",  # a lone surrogate: the model's way
            "        return None",
        ]
        self.source = "\n".join(gen.lines) + "\n"
        exec(compile(self.source, f"<fleetmesh json {model.__name__}>", "exec"), gen.env)
        self.write: Callable[[dict[str, Any], dict[str, Any]], bytes | None] = gen.env["write"]
