"""Mapping targets checked against the schema model they fill, when the config loads.

A state mapping's target ``battery.precent`` would pass the mapping language
and then fail every message at run time ("Extra inputs are not permitted").
:class:`StateMapping` refuses it while the config is validated, at the
target's own YAML position, with the fields that would fit and the closest
one (``did you mean 'percent'?``). Nested mappings (``each``, ``first``
cases, ``items`` entries) are checked against the model of the list's items.
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from fleetmesh.gateway.lang.mapping import FieldSpec, MappingSpec
from fleetmesh.schemas import RobotState

__all__ = ["Problem", "StateMapping", "located_error", "target_problems"]

Problem = tuple[tuple[Any, ...], str, Any]
"""A config problem: its location (relative to the model validating), the message, the value."""


def located_error(errors: list[Problem], title: str = "config") -> ValidationError:
    """A ValidationError whose errors sit at the given locations (relative to the model raising it).

    Raised from a validator, pydantic prefixes each location with the model's
    own path, so ``load_config`` can point at the offending key's YAML line.
    """
    return ValidationError.from_exception_data(
        title,
        [
            InitErrorDetails(
                type=PydanticCustomError("value_error", message.replace("{", "{{").replace("}", "}}")),
                loc=loc,
                input=value,
            )
            for loc, message, value in errors
        ],
    )


_FREE = object()  # a node below which any key is accepted (a free-form dict, Any)
_LEAF = object()  # a node with no fields (a number, a text, an enum)


def _node(annotation: Any) -> Any:
    """What a field's annotation holds: a model class, a ``list[...]`` of one, _FREE or _LEAF."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _node(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        nodes = [_node(a) for a in typing.get_args(annotation) if a is not type(None)]
        return next((n for n in nodes if n is not _LEAF), _LEAF)
    if origin is list:
        args = typing.get_args(annotation)
        return ("list", _node(args[0]) if args else _FREE)
    if annotation is Any or origin is dict or annotation is dict:
        return _FREE
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return _LEAF


def _names(model: type[BaseModel]) -> dict[str, Any]:
    out = {}
    for name, info in model.model_fields.items():
        out[name] = info.annotation
        if info.alias:
            out[info.alias] = info.annotation
    return out


def _walk(target: str, model: type[BaseModel]) -> tuple[Any, str | None]:
    """The node ``target`` lands on in ``model``, or the reason it lands nowhere."""
    node: Any = model
    done: list[str] = []
    for part in target.split("."):
        if node is _FREE:
            return _FREE, None
        if isinstance(node, tuple):
            return None, (
                f"{'.'.join(done)} is a list: map its items with 'each' (over a source list) "
                "or 'items' (entries over the document)"
            )
        if node is _LEAF:
            return None, f"{'.'.join(done)} is a single value, it has no field {part!r}"
        names = _names(node)
        if part not in names:
            where = f" of {'.'.join(done)}" if done else ""
            close = difflib.get_close_matches(part, names, n=1)
            hint = f"; did you mean {'.'.join([*done, close[0]])!r}?" if close else ""
            return None, (f"no field {part!r}{where} in {node.__name__} (known: {', '.join(node.model_fields)}){hint}")
        node = _node(names[part])
        done.append(part)
    return node, None


def target_problems(specs: Mapping[str, FieldSpec], model: type[BaseModel], loc: tuple[Any, ...] = ()) -> list[Problem]:
    """Every target of ``specs`` that names no field of ``model``, at ``(*loc, target)``; nested mappings
    (``each``, ``first`` cases, ``items`` entries) are checked against the model of the list's items."""
    problems: list[Problem] = []
    for target, spec in specs.items():
        where = (*loc, target)
        node, reason = _walk(target, model)
        if reason is not None:
            problems.append((where, reason, target))
            continue
        item = node[1] if isinstance(node, tuple) else None
        if not (isinstance(item, type) and issubclass(item, BaseModel)):
            continue
        nested: list[tuple[tuple[Any, ...], MappingSpec | None]] = [((*where, "each"), spec.each)]
        nested += [((*where, "first", i, "each"), case.each) for i, case in enumerate(spec.first or ())]
        nested += [((*where, "items", i, "fields"), entry.fields) for i, entry in enumerate(spec.items or ())]
        for sub_loc, sub in nested:
            if sub is not None:
                problems += target_problems(sub.root, item, sub_loc)
    return problems


class StateMapping(MappingSpec):
    """A mapping into RobotState (``state:`` of a connector): its targets are checked against the schema."""

    @model_validator(mode="after")
    def _check_schema(self) -> StateMapping:
        problems = target_problems(self.root, RobotState)
        if problems:
            raise located_error(problems, "state mapping")
        return self
