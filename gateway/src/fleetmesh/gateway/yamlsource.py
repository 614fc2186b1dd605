"""YAML loading that remembers where every value came from, and ``${ENV}`` substitution.

:func:`load_yaml` returns plain Python data plus a :class:`SourceMap` from
config paths (``("connectors", 2, "mapping", "pose.x")``) to file positions, so
that any later validation error can name file, line and column.

Environment substitution: ``${NAME}`` or ``${NAME:-fallback}`` where NAME is
upper-case (``[A-Z_][A-Z0-9_]*``); lower-case ``${...}`` is left alone for
command templates. ``$${`` is a literal ``${``. An unset variable without a
fallback is an error at its position. Substituted values are marked so that
the config never prints them.

``!include FILE#/pointer`` takes a value from another YAML file (relative to
the including one, JSON-pointer path), so a robot model's block is written
once and reused; errors inside it name the included file's lines.
``<<: !include FILE#/pointer`` merges an included mapping under the keys
written beside it, which win.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "ConfigIssue", "SourceMap", "format_path", "load_yaml"]

_ENV_RE = re.compile(r"(?<!\$)\$\{([A-Z_][A-Z0-9_]*)(?::-([^}]*))?\}")


@dataclass(frozen=True)
class ConfigIssue:
    """One problem in a config file."""

    file: str
    line: int | None
    column: int | None
    path: str
    message: str

    def __str__(self) -> str:
        where = self.file
        if self.line is not None:
            where += f":{self.line}:{self.column}"
        return f"{where}: {self.path or '<root>'}: {self.message}" if self.path else f"{where}: {self.message}"


class ConfigError(Exception):
    """A config file is invalid; ``issues`` lists every problem found, each with its position."""

    def __init__(self, issues: list[ConfigIssue]):
        self.issues = issues
        super().__init__("\n".join(str(i) for i in issues))


def format_path(path: tuple[Any, ...]) -> str:
    """``("connectors", 2, "mapping", "pose.x")`` -> ``connectors[2].mapping.pose.x``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


@dataclass
class SourceMap:
    """Positions of the values of one YAML file, by config path."""

    file: str
    marks: dict[tuple[Any, ...], tuple[str, int, int]] = field(default_factory=dict)

    def locate(self, path: tuple[Any, ...]) -> tuple[str, int | None, int | None]:
        """File, line and column (1-based) of ``path``, or of its nearest ancestor that has one."""
        p = tuple(path)
        while True:
            if p in self.marks:
                return self.marks[p]
            if not p:
                return self.file, None, None
            p = p[:-1]

    def issue(self, path: tuple[Any, ...], message: str) -> ConfigIssue:
        """A ConfigIssue at ``path`` (in the file it came from, for included values)."""
        file, line, col = self.locate(path)
        return ConfigIssue(file, line, col, format_path(path), message)


class _Loader(yaml.SafeLoader):
    """SafeLoader without the YAML 1.1 quirks that bite configs (``on``/``off``/``no`` as booleans)."""


_Loader.yaml_implicit_resolvers = {
    k: [(tag, rx) for tag, rx in v if tag != "tag:yaml.org,2002:bool"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.copy().items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)


def _substitute(text: str, env: Mapping[str, str], path: tuple[Any, ...], smap: SourceMap, issues: list[ConfigIssue]) -> str:
    def repl(m: re.Match[str]) -> str:
        name, fallback = m.group(1), m.group(2)
        if name in env:
            return env[name]
        if fallback is not None:
            return fallback
        issues.append(smap.issue(path, f"environment variable {name} is not set"))
        return ""

    return _ENV_RE.sub(repl, text).replace("$${", "${")


def _mark(node: yaml.Node) -> tuple[str, int, int]:
    return node.start_mark.name, node.start_mark.line + 1, node.start_mark.column + 1


def _include(node: yaml.ScalarNode, path: tuple[Any, ...], smap: SourceMap, env: Mapping[str, str],
             issues: list[ConfigIssue], stack: tuple[str, ...]) -> Any:
    """``!include FILE#/json/pointer``: a value taken from another YAML file (relative to this one)."""
    ref = str(node.value)
    file_part, _, pointer = ref.partition("#")
    here = Path(node.start_mark.name)
    target = (here.parent / file_part) if not Path(file_part).is_absolute() else Path(file_part)
    if str(target.resolve()) in stack:
        issues.append(smap.issue(path, f"!include {ref!r} includes itself"))
        return None
    try:
        text = target.read_text(encoding="utf-8")
    except OSError as exc:
        issues.append(smap.issue(path, f"!include {ref!r}: cannot read {target}: {exc.strerror or exc}"))
        return None
    loader = _Loader(text)
    loader.name = str(target)  # positions of included values name the included file
    try:
        root = loader.get_single_node()
        node_at: Any = root
        for part in [p for p in pointer.split("/") if p]:
            if isinstance(node_at, yaml.MappingNode):
                node_at = next((v for k, v in node_at.value if k.value == part), None)
            elif isinstance(node_at, yaml.SequenceNode) and part.isdigit() and int(part) < len(node_at.value):
                node_at = node_at.value[int(part)]
            else:
                node_at = None
            if node_at is None:
                issues.append(smap.issue(path, f"!include {ref!r}: {target} has nothing at {pointer!r}"))
                return None
        return _build(node_at, path, loader, smap, env, issues, (*stack, str(target.resolve()))) if node_at else None
    finally:
        loader.dispose()


def _build(node: yaml.Node, path: tuple[Any, ...], loader: _Loader, smap: SourceMap,
           env: Mapping[str, str], issues: list[ConfigIssue], stack: tuple[str, ...] = ()) -> Any:
    smap.marks[path] = _mark(node)
    if node.tag == "!include" and isinstance(node, yaml.ScalarNode):
        return _include(node, path, smap, env, issues, stack)
    if isinstance(node, yaml.MappingNode):
        out: dict[Any, Any] = {}
        # `<<: !include FILE#/ptr` merges an included mapping under this one's own keys (which win)
        for key_node, value_node in [kv for kv in node.value if kv[1].tag == "!include" and kv[0].value == "<<"]:
            node.value.remove((key_node, value_node))
            base = _include(value_node, path, smap, env, issues, stack)
            if isinstance(base, dict):
                out.update(base)
            elif base is not None:
                issues.append(smap.issue(path, f"!include {value_node.value!r} merged with '<<' must be a mapping"))
        loader.flatten_mapping(node)
        merged = set(out)
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            if isinstance(key, list | dict):
                issues.append(smap.issue(path, "a mapping key must be a scalar"))
                continue
            if key in out and key not in merged:
                smap.marks[(*path, key)] = _mark(key_node)
                issues.append(smap.issue((*path, key), f"duplicate key {key!r}"))
            merged.discard(key)
            child = (*path, key)
            out[key] = _build(value_node, child, loader, smap, env, issues, stack)
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_build(item, (*path, i), loader, smap, env, issues, stack) for i, item in enumerate(node.value)]
    value = loader.construct_object(node, deep=True)
    if isinstance(value, str) and "${" in value:
        value = _substitute(value, env, path, smap, issues)
        if node.tag == "tag:yaml.org,2002:str" and getattr(node, "style", None) is None and value != node.value:
            # an unquoted scalar that was all one variable keeps YAML's typing (a port stays an int)
            resolved = loader.resolve(yaml.ScalarNode, value, (True, False))
            if resolved != "tag:yaml.org,2002:str":
                value = loader.construct_object(yaml.ScalarNode(resolved, value), deep=True)
    return value


def load_yaml(path: str | Path, env: Mapping[str, str] | None = None, text: str | None = None) -> tuple[Any, SourceMap]:
    """Parse one YAML file into plain data and its SourceMap; raises ConfigError on syntax errors."""
    name = str(path)
    smap = SourceMap(name)
    if text is None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError([ConfigIssue(name, None, None, "", f"cannot read: {exc.strerror or exc}")]) from None
    loader = _Loader(text)
    loader.name = name
    issues: list[ConfigIssue] = []
    try:
        node = loader.get_single_node()
        if node is None:
            return {}, smap
        data = _build(node, (), loader, smap, os.environ if env is None else env, issues)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (None, None)
        raise ConfigError([ConfigIssue(name, line, col, "", f"YAML syntax error: {exc.problem or exc}")]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([ConfigIssue(name, None, None, "", f"YAML error: {exc}")]) from None
    finally:
        loader.dispose()
    if issues:
        raise ConfigError(issues)
    return data, smap
