"""Generates docs/config-reference.md from the config models, so the reference can't drift.

``python -m fleetmesh.gateway.docgen docs/config-reference.md`` writes it; a
test fails when the committed file differs from what the installed plugins'
models say.
"""

from __future__ import annotations

import inspect
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from fleetmesh.gateway.configmodels import BusConfig, GatewaySection, MetricsConfig, PlatformConfig
from fleetmesh.gateway.contracts.plugins import Registry, registry
from fleetmesh.gateway.lang.mapping import FieldSpec

__all__ = ["render"]


def _type_name(ann: Any) -> str:
    origin = typing.get_origin(ann)
    args = typing.get_args(ann)
    if origin in (typing.Union, types.UnionType):
        return " \\| ".join(_type_name(a) for a in args)
    if origin is typing.Literal:
        return " \\| ".join(f"`{a}`" for a in args)
    if origin in (list, tuple, set):
        return f"list[{', '.join(_type_name(a) for a in args if a is not Ellipsis)}]"
    if origin is dict:
        return f"map[{_type_name(args[0])}, {_type_name(args[1])}]" if args else "map"
    if origin is typing.Annotated:
        return _type_name(args[0])
    if ann is type(None):
        return "null"
    return getattr(ann, "__name__", str(ann)).replace("SecretStr", "secret")


def _default(field: FieldInfo) -> str:
    if field.is_required():
        return "**required**"
    if field.default_factory is not None:
        try:
            value = field.default_factory()  # type: ignore[call-arg]
        except TypeError:
            return "(computed)"
    else:
        value = field.default
    if value is PydanticUndefined:
        return ""
    if isinstance(value, BaseModel):
        return "(see below)" if type(value).model_fields else "{}"
    if hasattr(value, "root"):
        return "(built in)"
    text = repr(value) if not isinstance(value, str) else json.dumps(value)
    return f"`{text}`" if len(text) < 60 else "(built in)"


def _nested_models(ann: Any) -> list[type[BaseModel]]:
    out: list[type[BaseModel]] = []
    stack = [ann]
    while stack:
        a = stack.pop()
        if isinstance(a, type) and issubclass(a, BaseModel) and a is not FieldSpec:
            out.append(a)
        stack.extend(typing.get_args(a))
    return out


def _table(model: type[BaseModel], seen: set[type[BaseModel]], level: int, title: str) -> list[str]:
    lines = [f"{'#' * level} {title}", ""]
    doc = " ".join(inspect.cleandoc(model.__doc__ or "").split("\n\n")[0].split())
    if doc:
        lines += [doc, ""]
    lines += ["| key | type | default | description |", "|---|---|---|---|"]
    nested = []
    for name, field in model.model_fields.items():
        key = field.alias or name
        desc = (field.description or "").replace("|", "\\|").replace("\n", " ")
        lines.append(f"| `{key}` | {_type_name(field.annotation)} | {_default(field)} | {desc} |")
        for sub in _nested_models(field.annotation):
            if sub not in seen:
                seen.add(sub)
                nested.append((key, sub))
    lines.append("")
    for key, sub in nested:
        lines += _table(sub, seen, min(level + 1, 5), f"`{key}`: {sub.__name__}")
    return lines


def render(reg: Registry) -> str:
    """The whole reference as markdown, every plugin of ``reg`` included."""
    seen: set[type[BaseModel]] = set()
    out = [
        "# Config reference",
        "",
        "Generated from the config models by `python -m fleetmesh.gateway.docgen docs/config-reference.md`;",
        "a test fails when it drifts. How to write a config, and the mapping language, are in",
        "[config.md](config.md). `fleetmesh schema config` prints the same as a JSON Schema.",
        "",
    ]
    out += _table(GatewaySection, seen, 2, "`gateway:`")
    out += _table(BusConfig, seen, 2, "`bus:`")
    out += _table(MetricsConfig, seen, 2, "`metrics:`")
    out += _table(PlatformConfig, seen, 2, "`platforms[]`")
    for kind, table in (
        ("connectors[]", reg.connectors),
        ("services[]", reg.services),
        ("platforms[].egress", reg.egresses),
    ):
        for typ, cls in sorted(table.items()):
            config = getattr(cls, "Config", None)
            if config is None:
                continue
            out += _table(config, seen, 2, f"`{kind}` with `type: {typ}`")
    out += _table(FieldSpec, set(), 2, "Mapping field spec (every connector's `state:`/`telemetry:` entries)")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":  # pragma: no cover
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/config-reference.md")
    target.write_text(render(registry()), encoding="utf-8")
    print(target)
