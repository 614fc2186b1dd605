"""The declarative mapping language, shared by every connector.

A *source document* is whatever a connector decoded from the wire: a JSON
document (REST, MQTT), the named groups of a regex match (TCP lines), a dict of
decoded registers (Modbus). A mapping turns it into schema fields::

    state:
      pose.x: position.x                       # short form: a source path
      pose.theta: {path: position.orientation, unit: deg}
      battery.percent: {path: battery_percentage}
      operational_state: {path: state_id, map: {3: idle, 5: moving}, default: unknown}
      errors: {path: errors, optional: true, each: {code: {path: code}, message: description}}
      vendor: {const: MiR}

Field spec keys (the same in every connector):

``path``
    Dotted source path; ``[n]`` indexes lists (``a.b[0].c``). A path starting
    with ``$`` reads the connector's context instead (``$robot_id``, ``$topic[3]``).
``const``
    A constant instead of a path.
``map``
    Value map applied to the raw value (keys compared as text, so ``3`` matches
    ``"3"``); an unmapped value falls back to ``default`` or is an error.
``type``
    Coerce to ``float``, ``int``, ``str`` or ``bool`` before scaling.
``scale``, ``offset``
    ``value * scale + offset``, applied before ``unit``.
``unit``
    The unit the source is in (``mm``, ``deg``, ``fraction``, ...; see
    :mod:`fleetmesh.gateway.units`); the value is converted to SI.
``default``
    Used when the path is missing (or the value unmapped).
``optional``
    Missing without default: leave the field out instead of rejecting the message.
``each``
    For a list: a nested mapping applied to every item.
``first``
    Cases tried in order, instead of ``path`` or ``const``: each is a field
    spec with a ``when`` condition, and the first whose condition holds gives
    the value (a case without ``when`` always holds)::

        operational_state:
          first:
            - {when: {path: safetyState.eStop, not_in: [NONE]}, const: emergency_stop}
            - {when: {path: errors, any: {path: errorLevel, equals: FATAL}}, const: error}
            - {when: {path: paused}, const: paused}
            - {const: idle}

    A condition reads ``path`` and holds when the value is present and
    ``equals`` it, is ``in`` (or ``not_in``) a list (compared as text, like
    ``map`` keys), or, with none of these, when it is truthy (true, non-zero,
    non-empty). ``any`` holds when some item of a list satisfies the nested
    condition (its path relative to the item); ``missing: true`` holds when
    the path is absent. A list of conditions must all hold. No case holding
    counts as a missing path (``default``, ``optional``, else an error).
``items``
    A list built item by item, instead of ``path``, ``const`` or ``first``:
    each entry is a nested mapping over the whole document (``fields``) with
    an optional ``when``; the list holds the entries whose conditions hold, in
    order (an empty list when none does). A numeric error register becomes an
    error entry this way::

        errors:
          items:
            - when: {path: fault_code, not_in: [0]}
              fields:
                code: {path: fault_code, type: str}
                severity: {const: fatal}
                message: {path: fault_code, map: {1: motor overheat, 2: bumper}, default: drive fault}

A mapping is compiled once, when its config loads, into one generated Python
function (paths become subscripts); nothing is interpreted per message. Templates (``${path|filter}``) go the
other way, from a Command into a vendor payload.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal
from urllib.parse import quote

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    RootModel,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import CoreSchema, core_schema

from fleetmesh.gateway.lang.encoded import Known, KnownJson, leaf_test
from fleetmesh.gateway.units import UNITS, check_unit, from_si

__all__ = [
    "Case",
    "CompiledMapping",
    "Condition",
    "Entry",
    "FieldSpec",
    "MappingError",
    "MappingSpec",
    "PathTemplate",
    "RegexTemplate",
    "Template",
    "compile_checked",
    "compile_mapping",
    "compile_path",
    "merge_fields",
]

_MISSING: Any = object()


class MappingError(ValueError):
    """A source document does not fit a mapping (a missing path, an unmapped value, a bad type).

    ``reason`` is the rejection counter it counts under: ``mapping``, or ``non_finite`` for a NaN or
    an infinity (which the schema refuses wherever it appears).
    """

    def __init__(self, message: str, reason: str = "mapping"):
        super().__init__(message)
        self.reason = reason

    @classmethod
    def invalid(cls, exc: ValidationError, what: str = "") -> MappingError:
        """The error of a schema validation that failed: its first problem, or its first non-finite number."""
        errors = exc.errors()
        # a NaN or an infinity, or an integer too large for any float
        non_finite = [
            e
            for e in errors
            if "finite number" in e["msg"] or (e["type"] == "float_type" and type(e.get("input")) is int)
        ]
        err = (non_finite or errors)[0]
        loc = ".".join(str(p) for p in err["loc"])
        text = f"{loc}: {err['msg']}" if loc else err["msg"]
        return cls(f"{what}: {text}" if what else text, "non_finite" if non_finite else "mapping")


# --------------------------------------------------------------------------- paths

_PATH_RE = re.compile(r"\s*([^.\[\]]+)|\[(-?\d+)\]|\.")


def _parse_path(path: str) -> tuple[bool, tuple[str | int, ...]]:
    if not path or not path.strip():
        raise ValueError("empty path")
    from_context = path.startswith("$")
    text = path[1:] if from_context else path
    steps: list[str | int] = []
    pos = 0
    while pos < len(text):
        m = _PATH_RE.match(text, pos)
        if not m or m.end() == pos:
            raise ValueError(f"bad path {path!r} at character {pos + from_context}")
        if m.group(1) is not None:
            steps.append(m.group(1).strip())
        elif m.group(2) is not None:
            steps.append(int(m.group(2)))
        pos = m.end()
    if not steps:
        raise ValueError(f"bad path {path!r}")
    return from_context, tuple(steps)


def compile_path(path: str) -> Callable[[Any, Mapping[str, Any]], Any]:
    """Compile a source path into ``getter(document, context)``; returns a sentinel when missing."""
    from_context, steps = _parse_path(path)

    def get(doc: Any, ctx: Mapping[str, Any]) -> Any:
        cur: Any = ctx if from_context else doc
        for step in steps:
            try:
                cur = cur[step]
            except (KeyError, IndexError, TypeError):
                if isinstance(step, str) and isinstance(cur, list | tuple) and step.isdigit():
                    try:
                        cur = cur[int(step)]
                        continue
                    except IndexError:
                        return _MISSING
                return _MISSING
        return cur

    get.path = path  # type: ignore[attr-defined]
    return get


# --------------------------------------------------------------------------- specs


class Condition(BaseModel):
    """A test on one source value, for the ``when`` of a ``first`` case."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    path: str = Field(..., description="Source path of the value tested (relative to the item inside 'any').")
    equals: Any = Field(None, description="Holds when the value equals this (compared as text).")
    in_: list[Any] | None = Field(None, alias="in", description="Holds when the value is one of these (as text).")
    not_in: list[Any] | None = Field(None, description="Holds when the value is present and none of these.")
    any: Condition | None = Field(None, description="Holds when some item of the list satisfies this condition.")
    missing: bool = Field(False, description="Holds when the path is absent (or null) instead.")

    @field_validator("path")
    @classmethod
    def _check_path(cls, value: str) -> str:
        _parse_path(value)
        return value

    @model_validator(mode="after")
    def _one_test(self) -> Condition:
        tests = [k for k in ("equals", "in_", "not_in", "any") if k in self.model_fields_set]
        if len(tests) > 1 or (self.missing and tests):
            raise ValueError("give at most one of 'equals', 'in', 'not_in', 'any' or 'missing'")
        return self


class FieldSpec(BaseModel):
    """How one target field is computed from a source document."""

    model_config = ConfigDict(extra="forbid")

    path: str | None = Field(None, description="Source path (dotted, [n] for list items, $name for context).")
    const: Any = Field(None, description="A constant value instead of a path.")
    map: dict[str, Any] | None = Field(None, description="Value map: raw value (as text) to target value.")
    type: Literal["float", "int", "str", "bool"] | None = Field(None, description="Coerce the raw value.")
    scale: float | None = Field(None, description="Multiply by this (before unit conversion).")
    offset: float | None = Field(None, description="Add this after scaling.")
    unit: str | None = Field(None, description="Unit of the source value; converted to SI.")
    default: Any = Field(None, description="Value when the path is missing or the value unmapped.")
    optional: bool = Field(False, description="Leave the field out when missing, instead of rejecting the message.")
    each: MappingSpec | None = Field(None, description="Mapping applied to every item of a list.")
    first: list[Case] | None = Field(
        None, description="Cases tried in order; the first whose 'when' holds gives the value."
    )
    items: list[Entry] | None = Field(
        None, description="A list of mapped entries over the whole document; those whose 'when' holds are kept."
    )

    @model_validator(mode="before")
    @classmethod
    def _short_form(cls, data: Any) -> Any:
        if isinstance(data, str):
            return {"path": data}
        return data

    @field_validator("path")
    @classmethod
    def _check_path(cls, value: str | None) -> str | None:
        if value is not None:
            _parse_path(value)
        return value

    @field_validator("unit")
    @classmethod
    def _check_unit(cls, value: str | None) -> str | None:
        return check_unit(value) if value is not None else None

    @field_validator("map", mode="before")
    @classmethod
    def _text_keys(cls, value: Any) -> Any:
        if isinstance(value, dict):
            return {_key_text(k): v for k, v in value.items()}
        return value

    @model_validator(mode="after")
    def _one_source(self) -> FieldSpec:
        sources = (
            (self.path is not None)
            + ("const" in self.model_fields_set)
            + (self.first is not None)
            + (self.items is not None)
        )
        if sources != 1:
            raise ValueError("give exactly one of 'path', 'const', 'first' or 'items'")
        processed = (
            self.map is not None
            or self.each is not None
            or self.type is not None
            or self.scale is not None
            or self.offset is not None
            or self.unit
        )
        if self.first is not None and processed:
            raise ValueError("with 'first', put 'map', 'each', 'type', 'scale', 'offset' and 'unit' in its cases")
        if self.items is not None and processed:
            raise ValueError("with 'items', put 'map', 'type', 'scale', 'offset' and 'unit' in its entries' fields")
        return self


class Case(FieldSpec):
    """One case of ``first``: a field spec and the condition under which it applies."""

    when: list[Condition] | None = Field(None, description="A condition, or a list of them that must all hold.")

    @field_validator("when", mode="before")
    @classmethod
    def _one_or_many(cls, value: Any) -> Any:
        return _listed(value)


def _listed(value: Any) -> Any:
    """A ``when`` of one condition as a list of one."""
    return [value] if isinstance(value, dict) else value


class Entry(BaseModel):
    """One entry of ``items``: a nested mapping over the whole document, kept when ``when`` holds."""

    model_config = ConfigDict(extra="forbid")

    when: list[Condition] | None = Field(None, description="A condition, or a list of them that must all hold.")
    fields: MappingSpec = Field(..., description="The entry's fields: target field -> spec, over the document.")

    @field_validator("when", mode="before")
    @classmethod
    def _one_or_many(cls, value: Any) -> Any:
        return _listed(value)


class MappingSpec(RootModel[dict[str, FieldSpec]]):
    """Target field path (dotted, e.g. ``pose.x``) to its FieldSpec."""

    @field_validator("root")
    @classmethod
    def _check_targets(cls, value: dict[str, FieldSpec]) -> dict[str, FieldSpec]:
        for target in value:
            if not re.fullmatch(r"[A-Za-z_][\w-]*(\.[A-Za-z_][\w-]*)*", target):
                raise ValueError(f"bad target field {target!r}: use dotted names like 'pose.x'")
        return value


FieldSpec.model_rebuild()
Case.model_rebuild()
Entry.model_rebuild()


def _preview(value: Any) -> str:
    """A value for an error message, cut short (it may be a 400-digit number or a whole document)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _key_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


# --------------------------------------------------------------------------- compile

_COERCE: dict[str, Callable[[Any], Any]] = {
    "float": float,
    "int": lambda v: int(float(v)) if isinstance(v, str) else int(v),
    "str": str,
    "bool": lambda v: v.strip().lower() in ("1", "true", "yes", "on") if isinstance(v, str) else bool(v),
}


def _scaling(spec: FieldSpec, n: int) -> tuple[str, dict[str, float]]:
    """The one implementation of ``scale``, ``offset`` and ``unit``: the expression over ``raw`` (just
    ``raw`` when there are none) and the constants it names, suffixed ``n`` to share a namespace."""
    expr, consts = "raw", {}
    factor = UNITS[spec.unit].factor if spec.unit else None
    for op, name, value in (("*", "sc", spec.scale), ("+", "of", spec.offset), ("*", "fa", factor)):
        if value is not None:
            consts[f"{name}{n}"] = value
            expr = f"({expr} {op} {name}{n})"
    return expr, consts


def _compile_post(target: str, spec: FieldSpec) -> Callable[[Any, Mapping[str, Any]], Any]:
    """The processing of a present raw value: map, list items, coercion, scale, offset, unit."""
    path = spec.path
    vmap = spec.map
    coerce = _COERCE[spec.type] if spec.type else None
    has_default = "default" in spec.model_fields_set
    default = spec.default
    each = compile_mapping(spec.each) if spec.each is not None else None
    expr, consts = _scaling(spec, 0)
    # the expression the generated function inlines for plain numbers, here after the coercion
    numeric: Callable[[Any], Any] | None = eval(f"lambda raw: {expr}", consts) if consts else None

    def post(raw: Any, ctx: Mapping[str, Any]) -> Any:
        if vmap is not None:
            key = _key_text(raw)
            if key in vmap:
                return vmap[key]
            if has_default:
                return default
            raise MappingError(f"{target}: value {_preview(raw)} at {path!r} is not in the map")
        if each is not None:
            if not isinstance(raw, list):
                raise MappingError(f"{target}: {path!r} is not a list")
            return [each(item, ctx) for item in raw]
        try:
            if coerce is not None:
                raw = coerce(raw)
            if numeric is not None:
                if isinstance(raw, bool) or not isinstance(raw, int | float):
                    raw = float(raw)
                raw = numeric(raw)
        except (TypeError, ValueError) as exc:
            raise MappingError(f"{target}: {_preview(raw)} at {path!r} is not a number") from exc
        except OverflowError as exc:
            raise MappingError(
                f"{target}: {_preview(raw)} at {path!r} is too large for a number", "non_finite"
            ) from exc
        return raw

    return post


def _compile_condition(cond: Condition) -> Callable[[Any, Mapping[str, Any]], bool]:
    get = compile_path(cond.path)
    if cond.missing:
        return lambda doc, ctx: (v := get(doc, ctx)) is _MISSING or v is None
    if "equals" in cond.model_fields_set:
        want = _key_text(cond.equals)
        return lambda doc, ctx: (v := get(doc, ctx)) is not _MISSING and v is not None and _key_text(v) == want
    if cond.in_ is not None:
        within = frozenset(_key_text(x) for x in cond.in_)
        return lambda doc, ctx: (v := get(doc, ctx)) is not _MISSING and v is not None and _key_text(v) in within
    if cond.not_in is not None:
        outside = frozenset(_key_text(x) for x in cond.not_in)
        return lambda doc, ctx: (v := get(doc, ctx)) is not _MISSING and v is not None and _key_text(v) not in outside
    if cond.any is not None:
        item_holds = _compile_condition(cond.any)
        return lambda doc, ctx: isinstance(v := get(doc, ctx), list) and any(item_holds(i, ctx) for i in v)
    return lambda doc, ctx: (v := get(doc, ctx)) is not _MISSING and bool(v)


def _compile_first(target: str, cases: list[Case]) -> Callable[[Any, Mapping[str, Any]], Any]:
    """``value(doc, ctx)`` of the first case whose conditions hold; the sentinel when none does."""
    compiled = []
    for case in cases:
        tests = tuple(_compile_condition(w) for w in case.when or ())
        value_spec = FieldSpec.model_validate(case.model_dump(exclude={"when"}, exclude_unset=True, by_alias=True))
        compiled.append((tests, compile_mapping({target: value_spec})))

    parts = target.split(".")

    def first(doc: Any, ctx: Mapping[str, Any]) -> Any:
        for tests, value in compiled:
            if all(t(doc, ctx) for t in tests):
                out: Any = value(doc, ctx)
                for part in parts:
                    out = out.get(part, _MISSING) if isinstance(out, dict) else _MISSING
                return out
        return _MISSING

    return first


def _compile_items(entries: list[Entry]) -> Callable[[Any, Mapping[str, Any]], list[dict[str, Any]]]:
    """``value(doc, ctx)``: the mapped entries whose conditions hold, in order."""
    compiled = [
        (tuple(_compile_condition(w) for w in entry.when or ()), compile_mapping(entry.fields)) for entry in entries
    ]

    def items(doc: Any, ctx: Mapping[str, Any]) -> list[dict[str, Any]]:
        return [fields(doc, ctx) for tests, fields in compiled if all(t(doc, ctx) for t in tests)]

    return items


def _when_missing(env: dict[str, Any], i: int, spec: FieldSpec, slot: str, message: str) -> str:
    """The generated line for a missing value: the default, nothing (optional), or the error."""
    if "default" in spec.model_fields_set:
        env[f"dflt{i}"] = spec.default
        return f"        {slot} = dflt{i}"
    if spec.optional:
        return "        pass"
    env[f"msg{i}"] = message
    return f"        raise _E(msg{i})"


class _Checks:
    """The tests of one target field's values against the schema, for a mapping compiled with a target
    model: each value a branch computes is tested (``ok`` turns false when one fails), the constants
    (``const``, ``default``, ``map`` values) once, here. ``known``: what the output's writer may rely on."""

    def __init__(self, env: dict[str, Any], i: int, target: str, spec: FieldSpec, model: type[BaseModel] | None):
        found = leaf_test(model, target, str(i)) if model is not None and spec.each is None else None
        self.test: str | None = None
        if found is not None:
            self.test = found[0]
            env.update(found[1])
            holds = eval(f"lambda x: {found[0].format(v='x')}", dict(env))  # our own expression
            constants = [spec.const] if "const" in spec.model_fields_set else []
            constants += [spec.default] if "default" in spec.model_fields_set else []
            constants += list(spec.map.values()) if spec.map is not None else []
            if not all(holds(c) for c in constants):  # a constant the schema refuses: the writer checks it
                self.test = None
        always = spec.items is not None or "const" in spec.model_fields_set or not spec.optional
        self.known = Known(proven=self.test is not None and spec.items is None, always=always)

    def after(self, value: str, pad: str) -> list[str]:
        """The lines testing ``value``, a computed value of this field (none without a target model, or
        for a field whose values are all constants)."""
        if self.test is None:
            return []
        return [f"{pad}if not ({self.test.format(v=value)}):", f"{pad}    ok = False"]


def _shape(targets: list[tuple[tuple[str, ...], Known]]) -> dict[str, Known] | None:
    """The nested shape of a mapping's output, from its targets (None when a target is also a container)."""
    root: dict[str, Any] = {}
    for parts, known in targets:
        node = root
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                return None
        if parts[-1] in node:
            return None
        node[parts[-1]] = known

    def build(node: dict[str, Any]) -> dict[str, Known]:
        out = {}
        for key, value in node.items():
            if isinstance(value, dict):
                fields = build(value)
                out[key] = Known(proven=True, always=any(k.always for k in fields.values()), fields=fields)
            else:
                out[key] = value
        return out

    return build(root)


def _generate(
    specs: dict[str, FieldSpec], model: type[BaseModel] | None = None, head: Sequence[str] = ()
) -> Callable[..., Any]:
    """Generate one Python function for the whole mapping: paths are inlined as subscripts, and only the
    fields that need more than a lookup (maps, coercion, lists) call a helper. Built once per config.

    With a target ``model``: ``mapped(doc, ctx, head)`` returns the output and its JSON as ``model``'s
    (see :func:`compile_checked`); without, ``mapped(doc, ctx)`` returns the output."""
    env: dict[str, Any] = {"_M": _MISSING, "_E": MappingError}
    lines = ["def mapped(doc, ctx, head):" if model is not None else "def mapped(doc, ctx):"]
    containers: dict[tuple[str, ...], str] = {(): "out"}
    known: list[tuple[tuple[str, ...], Known]] = []
    for i, (target, spec) in enumerate(specs.items()):
        parts = tuple(target.split("."))
        for depth in range(1, len(parts)):
            containers.setdefault(parts[:depth], f"d{len(containers)}")
        holder = containers[parts[:-1]]
        slot = f"{holder}[{parts[-1]!r}]"
        checks = _Checks(env, i, target, spec, model)
        known.append((parts, checks.known))
        if spec.first is not None:
            env[f"f{i}"] = _compile_first(target, spec.first)
            lines += [
                f"    raw = f{i}(doc, ctx)",
                "    if raw is None or raw is _M:",
                _when_missing(env, i, spec, slot, f"{target}: no case of 'first' holds"),
                "    else:",
                f"        {slot} = raw",
                *checks.after("raw", "        "),
            ]
            continue
        if spec.items is not None:
            env[f"l{i}"] = _compile_items(spec.items)
            lines.append(f"    {slot} = l{i}(doc, ctx)")
            continue
        if spec.path is None:
            env[f"c{i}"] = spec.const
            lines.append(f"    {slot} = c{i}")
            continue
        from_context, steps = _parse_path(spec.path)
        env[f"g{i}"] = compile_path(spec.path)
        subscript = ("ctx" if from_context else "doc") + "".join(f"[{step!r}]" for step in steps)
        lines += [
            "    try:",
            f"        raw = {subscript}",
            "    except (KeyError, IndexError, TypeError):",
            f"        raw = g{i}(doc, ctx)",
            "    if raw is None or raw is _M:",
            _when_missing(env, i, spec, slot, f"{target}: missing {spec.path!r}"),
        ]
        plain = spec.map is None and spec.each is None and spec.type is None
        expr, consts = _scaling(spec, i)
        if plain and not consts:
            lines += ["    else:", f"        {slot} = raw", *checks.after("raw", "        ")]
            continue
        env[f"p{i}"] = _compile_post(target, spec)
        if plain:
            env.update(consts)
            env[f"big{i}"] = f"{target}: the value at {spec.path!r} is too large for a number"
            lines += [
                "    elif type(raw) is float or type(raw) is int:",
                "        try:",
                f"            {slot} = raw = {expr}",
                "        except OverflowError:",  # an int past any float: free unless raised
                f"            raise _E(big{i}, 'non_finite') from None",
                *checks.after("raw", "        "),
            ]
        # the other common cases inlined, the rest (and every error) left to the helper: a text found in
        # the map (a text is its own key text; one not in it, the default), a text that reads as a number
        # (what a regex group holds)
        if spec.map is not None:
            env[f"vm{i}"] = spec.map
            if "default" in spec.model_fields_set:
                lines += ["    elif type(raw) is str:", f"        {slot} = vm{i}[raw] if raw in vm{i} else dflt{i}"]
            else:
                lines += [f"    elif type(raw) is str and raw in vm{i}:", f"        {slot} = vm{i}[raw]"]
        elif spec.each is None and spec.type in (None, "float"):
            env.update(consts)
            lines += [
                "    elif type(raw) is str:",
                "        try:",
                "            raw = float(raw)",
                "        except ValueError:",
                f"            {slot} = raw = p{i}(raw, ctx)",
                "        else:",
                f"            {slot} = raw = {expr}",
                *checks.after("raw", "        "),
            ]
        # a map's helper yields a map value or the default, constants tested once
        after = [] if spec.map is not None else checks.after("raw", "        ")
        lines += ["    else:", f"        {slot} = raw = p{i}(raw, ctx)", *after]
    prologue = [f"    {name} = {{}}" for name in containers.values()]
    if model is not None:
        prologue.append("    ok = True")
    epilogue = []
    for prefix, name in sorted(containers.items(), key=lambda kv: -len(kv[0])):
        if prefix:
            parent = containers[prefix[:-1]]
            epilogue += [f"    if {name}:", f"        {parent}[{prefix[-1]!r}] = {name}"]
    result = "out"
    if model is not None:
        shape = _shape(known)
        try:
            env["_W"] = KnownJson(model, shape, head).write if shape is not None else None
        except TypeError:  # a mapping of the head's fields, or of what the schema does not have
            env["_W"] = None
        result = "out, (_W(out, head) if ok else None)" if env["_W"] is not None else "out, None"
    source = "\n".join([lines[0], *prologue, *lines[1:], *epilogue, f"    return {result}", ""])
    exec(compile(source, "<fleetmesh mapping>", "exec"), env)
    fn: Callable[..., Any] = env["mapped"]
    fn.source = source  # type: ignore[attr-defined]
    return fn


class CompiledMapping:
    """A mapping compiled into one generated function; call it with ``(document, context)`` to get a nested dict."""

    __slots__ = ("_fn", "targets")

    def __init__(self, spec: MappingSpec | Mapping[str, Any]):
        specs = _specs(spec)
        self.targets = tuple(specs)
        self._fn = _generate(specs)

    def __call__(self, doc: Any, ctx: Mapping[str, Any] | None = None) -> dict[str, Any]:
        return self._fn(doc, ctx if ctx is not None else _EMPTY)

    @property
    def source(self) -> str:
        """The generated Python source (for debugging a mapping)."""
        return self._fn.source  # type: ignore[attr-defined,no-any-return]


_EMPTY: Mapping[str, Any] = {}


def merge_fields(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    """Mapped fields ``new`` over ``old``, nested dicts merged key by key; neither is changed."""
    if not old:
        return dict(new)
    out = dict(old)
    for key, value in new.items():
        prev = out.get(key)
        out[key] = merge_fields(prev, value) if isinstance(value, dict) and isinstance(prev, dict) else value
    return out


def _specs(spec: MappingSpec | Mapping[str, Any]) -> dict[str, FieldSpec]:
    if isinstance(spec, MappingSpec):
        return spec.root
    if all(isinstance(v, FieldSpec) for v in spec.values()):
        return dict(spec)
    return MappingSpec.model_validate(spec).root


def compile_mapping(spec: MappingSpec | Mapping[str, Any]) -> CompiledMapping:
    """Compile a mapping spec (validated model or plain dict) once, at config load."""
    return CompiledMapping(spec)


def compile_checked(
    spec: MappingSpec | Mapping[str, Any], model: type[BaseModel], head: Sequence[str] = ()
) -> Callable[[Any, Mapping[str, Any], dict[str, Any]], tuple[dict[str, Any], bytes | None]]:
    """Compile a mapping into schema ``model``: ``mapped(document, context, head)`` returns the output
    (the same as :func:`compile_mapping`'s) and the JSON of ``model`` made of ``head`` (a dict of the
    model's first fields, named ``head`` here, checked), the output and the defaults; None instead of
    the JSON when a value the mapping computed is not one the JSON holds as it is (see
    :func:`~fleetmesh.gateway.lang.encoded.leaf_test`: the values are tested as they are mapped, the
    constants once, here), or when the mapping's output cannot be written so (a target of ``head``, or
    one ``model`` does not have): the model (or :class:`~fleetmesh.gateway.lang.encoded.DirectJson`)
    decides then. The JSON is written by a :class:`~fleetmesh.gateway.lang.encoded.KnownJson`."""
    fn: Callable[[Any, Mapping[str, Any], dict[str, Any]], tuple[dict[str, Any], bytes | None]]
    fn = _generate(_specs(spec), model, head)
    return fn


# --------------------------------------------------------------------------- templates

_EXPR_RE = re.compile(r"\$\{([^}]*)\}")


def _filter(name: str) -> Callable[[Any], Any]:
    name, _, arg = name.strip().partition(":")
    if name in UNITS:
        return lambda v: from_si(float(v), name)
    simple: dict[str, Callable[[Any], Any]] = {
        "int": lambda v: round(float(v)) if not isinstance(v, bool) else int(v),
        "float": float,
        "str": str,
        "json": lambda v: json.dumps(v, separators=(",", ":")),
        "upper": lambda v: str(v).upper(),
        "lower": lambda v: str(v).lower(),
        "round": lambda v: round(float(v), int(arg or 0)),
        "fmt": lambda v: format(v, arg),
    }
    if name == "default":
        raise ValueError("use '?' for defaults: ${path?fallback}")
    if name not in simple:
        raise ValueError(f"unknown template filter {name!r}; known: {', '.join([*simple, *UNITS])}")
    return simple[name]


def _compile_expr(expr: str) -> Callable[[Mapping[str, Any]], Any]:
    body, has_fallback, fallback = expr.partition("?")
    parts = body.split("|")
    getter = compile_path(parts[0].strip())
    filters = [_filter(p) for p in parts[1:]]
    name = parts[0].strip()

    def evaluate(ctx: Mapping[str, Any]) -> Any:
        value = getter(ctx, ctx)
        if value is _MISSING or value is None:
            if has_fallback:
                return fallback
            raise MappingError(f"template needs {name!r}, which the command does not carry")
        try:
            for f in filters:
                value = f(value)
        except (TypeError, ValueError, OverflowError) as exc:
            raise MappingError(f"template field {name!r}: {_preview(value)}: {exc}") from None
        if isinstance(value, float) and not math.isfinite(value):  # 1e306 m in mm: nothing a robot should get
            raise MappingError(f"template field {name!r} is {value}, not a finite number", "non_finite")
        return value

    return evaluate


def _split_template(text: str) -> list[str | Callable[[Mapping[str, Any]], Any]]:
    """The literal text and the compiled ``${...}`` fields of ``text``, in order (``$$`` is a literal ``$``)."""
    escaped = text.replace("$$", "\x00")
    pieces: list[str | Callable[[Mapping[str, Any]], Any]] = []
    pos = 0
    for m in _EXPR_RE.finditer(escaped):
        pieces.append(escaped[pos : m.start()].replace("\x00", "$"))
        pieces.append(_compile_expr(m.group(1)))
        pos = m.end()
    pieces.append(escaped[pos:].replace("\x00", "$"))
    return pieces


class Template:
    """A payload template: strings with ``${path|filter...}`` inside any JSON-like structure.

    A string that is exactly one ``${...}`` keeps the value's type (a number
    stays a number); otherwise values are formatted into the text. Filters:
    a unit name (convert the SI value to it: ``${pose.x|mm|int}``), ``int``,
    ``float``, ``str``, ``json``, ``upper``, ``lower``, ``round:N``, ``fmt:SPEC``.
    ``${path?text}`` gives a fallback. ``$$`` is a literal ``$``.
    """

    def __init__(self, template: Any):
        self.source = template
        self._render = self._compile(template)

    def _compile(self, node: Any) -> Callable[[Mapping[str, Any]], Any]:
        if isinstance(node, str):
            return self._compile_str(node)
        if isinstance(node, dict):
            items = [(k, self._compile(v)) for k, v in node.items()]
            return lambda ctx: {k: f(ctx) for k, f in items}
        if isinstance(node, list):
            fns = [self._compile(v) for v in node]
            return lambda ctx: [f(ctx) for f in fns]
        return lambda ctx: node

    @staticmethod
    def _compile_str(text: str) -> Callable[[Mapping[str, Any]], Any]:
        whole = _EXPR_RE.fullmatch(text.replace("$$", "\x00"))
        if whole:
            return _compile_expr(whole.group(1))
        pieces = _split_template(text)
        if len(pieces) == 1:
            const = pieces[0]
            return lambda ctx: const
        return lambda ctx: "".join(p if isinstance(p, str) else str(p(ctx)) for p in pieces)

    def render(self, ctx: Mapping[str, Any]) -> Any:
        """Fill the template from ``ctx``; raises MappingError when a value is missing."""
        return self._render(ctx)

    @classmethod
    def validate(cls, value: Any) -> Template:
        """Pydantic-friendly constructor: compile or raise ValueError with the reason."""
        return value if isinstance(value, cls) else cls(value)

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        return core_schema.no_info_plain_validator_function(
            cls.validate, serialization=core_schema.plain_serializer_function_ser_schema(lambda t: t.source)
        )

    @classmethod
    def __get_pydantic_json_schema__(cls, schema: CoreSchema, handler: GetJsonSchemaHandler) -> dict[str, Any]:
        return {"description": "A payload template: text or a JSON-like structure with ${path|filter} fields."}

    def __repr__(self) -> str:
        return f"Template({self.source!r})"


class PathTemplate(Template):
    """A URL path template (a REST command's ``path``): the text around the fields is the path, and every value
    filled in is percent-encoded as one path segment, so a value (a goal ``../../admin``, ``x?delete=1``,
    ``%2e%2e``) cannot leave its place in the path. A value that is ``.`` or ``..`` (a segment the server
    would resolve as a step up) raises MappingError."""

    @staticmethod
    def _compile_str(text: str) -> Callable[[Mapping[str, Any]], Any]:
        pieces = _split_template(text)
        if len(pieces) == 1:
            const = pieces[0]
            return lambda ctx: const
        return lambda ctx: "".join(p if isinstance(p, str) else _path_segment(p(ctx)) for p in pieces)


def _path_segment(value: Any) -> str:
    text = str(value)
    if text in (".", ".."):
        raise MappingError(f"{text!r} cannot be filled into a path: it is a step in the path, not a name")
    return quote(text, safe="")


class RegexTemplate:
    """A regex holding ``${path|filter}`` fields of the template language: the text around the fields
    is a regex, the values filled in are matched literally (for a reply that echoes a command's value)."""

    def __init__(self, source: str):
        self.source = source
        self._pieces = _split_template(source)
        self._static = re.compile(source.replace("$$", "$")) if len(self._pieces) == 1 else None

    def compile(self, ctx: Mapping[str, Any]) -> re.Pattern[str]:
        """The regex for ``ctx``; raises MappingError when ``ctx`` lacks a field."""
        if self._static is not None:
            return self._static
        return re.compile("".join(p if isinstance(p, str) else re.escape(str(p(ctx))) for p in self._pieces))

    def __repr__(self) -> str:
        return f"RegexTemplate({self.source!r})"
