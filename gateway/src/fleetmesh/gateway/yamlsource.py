"""YAML loading that remembers where every value came from, and ``${ENV}`` substitution.

:func:`load_yaml` returns plain Python data plus a :class:`SourceMap` from
config paths (``("connectors", 2, "mapping", "pose.x")``) to file positions, so
that any later validation error can name file, line and column.

Environment substitution: ``${NAME}`` or ``${NAME:-fallback}`` where NAME is
upper-case (``[A-Z_][A-Z0-9_]*``); lower-case ``${...}`` is left alone for
command templates. ``$${`` is a literal ``${``. An unset variable without a
fallback is an error at its position. Substituted values are marked (in
:attr:`SourceMap.substituted`): an error about one shows the text as written
(``${NAME}``), never the value.

``!include FILE#/pointer`` takes a value from another YAML file (relative to
the including one, JSON-pointer path), so a robot model's block is written
once and reused; errors inside it name the included file's lines.
``<<: !include FILE#/pointer`` merges an included mapping under the keys
written beside it, which win. An included file must lie under the top file's
folder, or under one of the folders listed in ``FLEETMESH_INCLUDE_DIRS``
(``os.pathsep``-separated) or passed as ``include_dirs``.

Hostile files are refused with a positioned error, never a traceback: more
than :data:`MAX_NODES` values after alias expansion (an alias bomb), nesting
deeper than :data:`MAX_DEPTH`, a file past :data:`MAX_FILE_BYTES`, bytes that
are not UTF-8.
"""

from __future__ import annotations

import codecs
import contextlib
import os
import re
import stat
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "INCLUDE_DIRS_ENV",
    "MAX_DEPTH",
    "MAX_FILE_BYTES",
    "MAX_NODES",
    "ConfigError",
    "ConfigIssue",
    "SourceMap",
    "Substitution",
    "format_path",
    "include_file",
    "load_yaml",
]

_ENV_RE = re.compile(r"(?<!\$)\$\{([A-Z_][A-Z0-9_]*)(?::-([^}]*))?\}")

MAX_NODES = 250_000
"""Values a config may hold once its aliases are expanded; a real fleet's file holds a few thousand."""
MAX_DEPTH = 64
"""Deepest nesting of mappings and lists (includes count)."""
MAX_FILE_BYTES = 8 * 1024 * 1024
"""Largest config or included file read."""
MAX_INCLUDES = 16
"""Deepest chain of files including files."""
INCLUDE_DIRS_ENV = "FLEETMESH_INCLUDE_DIRS"
"""Environment variable listing further folders ``!include`` may read from."""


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

    def first(self, path: str | Path, limit: int = 10) -> str:
        """The first ``limit`` problems, one a line, and how many more there are (where a file with
        thousands would flood a log or a journal; ``fleetmesh validate`` lists them all)."""
        shown = "\n".join(str(issue) for issue in self.issues[:limit])
        more = len(self.issues) - limit
        return shown + (f"\n... and {more} more; 'fleetmesh validate {path}' lists them all" if more > 0 else "")


def format_path(path: tuple[Any, ...]) -> str:
    """``("connectors", 2, "mapping", "pose.x")`` -> ``connectors[2].mapping.pose.x``."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


@dataclass(frozen=True)
class Substitution:
    """A scalar that took environment values: its text as written, and the variables' names and values."""

    written: str
    values: tuple[tuple[str, str], ...]


# a value this short is left in messages about other fields: blanking every "1" would garble them
_MIN_REDACTED = 3


@dataclass
class SourceMap:
    """Positions of the values of one YAML file, by config path, and which of them came from the environment."""

    file: str
    marks: dict[tuple[Any, ...], tuple[str, int, int]] = field(default_factory=dict)
    substituted: dict[tuple[Any, ...], Substitution] = field(default_factory=dict)

    def locate(self, path: tuple[Any, ...]) -> tuple[str, int | None, int | None]:
        """File, line and column (1-based) of ``path``, or of its nearest ancestor that has one."""
        p = tuple(path)
        while True:
            if p in self.marks:
                return self.marks[p]
            if not p:
                return self.file, None, None
            p = p[:-1]

    def written(self, path: tuple[Any, ...], value: Any) -> Any:
        """What an error may show of the value at ``path``: the text as written when the environment gave it."""
        sub = self.substituted.get(tuple(path))
        return sub.written if sub is not None else value

    def redact(self, path: tuple[Any, ...], text: str) -> str:
        """``text`` with every environment value of ``path``, its parents and children replaced by ``${NAME}``."""
        path = tuple(path)
        for where, sub in self.substituted.items():
            if where[: len(path)] != path and path[: len(where)] != where:
                continue
            for name, value in sub.values:
                if len(value) >= _MIN_REDACTED:
                    for shown in {value, repr(value)[1:-1]}:
                        text = text.replace(shown, f"${{{name}}}")
        return text

    def issue(self, path: tuple[Any, ...], message: str) -> ConfigIssue:
        """A ConfigIssue at ``path`` (in the file it came from, for included values), environment values redacted."""
        file, line, col = self.locate(path)
        return ConfigIssue(file, line, col, format_path(path), self.redact(path, message))


class _LimitError(yaml.MarkedYAMLError):
    """A file past one of the loader's bounds, at the node where it was noticed."""

    def __init__(self, mark: yaml.Mark, problem: str):
        super().__init__(problem=problem, problem_mark=mark)


class _Loader(yaml.SafeLoader):
    """SafeLoader without the YAML 1.1 quirks that bite configs (``on``/``off``/``no`` as booleans),
    refusing nesting deeper than MAX_DEPTH while it composes (PyYAML's composer recurses)."""

    def __init__(self, stream: str):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _LimitError(self.peek_event().start_mark, f"nested deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)  # type: ignore[no-any-return]
        finally:
            self._depth -= 1


_Loader.yaml_implicit_resolvers = {
    k: [(tag, rx) for tag, rx in v if tag != "tag:yaml.org,2002:bool"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.copy().items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)


def _read_text(path: Path, regular_only: bool = False) -> str:
    """A file's text, at most MAX_FILE_BYTES of UTF-8; ConfigError (positioned for bad bytes) otherwise."""
    name = str(path)
    try:
        if regular_only and not stat.S_ISREG(path.stat().st_mode):
            raise ConfigError([ConfigIssue(name, None, None, "", "cannot read: not a regular file")])
        with path.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError([ConfigIssue(name, None, None, "", f"cannot read: {exc.strerror or exc}")]) from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError([ConfigIssue(name, None, None, "", f"larger than {MAX_FILE_BYTES} bytes")])
    if data.startswith((codecs.BOM_UTF32_LE, codecs.BOM_UTF32_BE, codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        # an editor's "Unicode" (Windows): "not UTF-8 (byte 0xff)" told the operator nothing they could do
        kind = "UTF-32" if data.startswith((codecs.BOM_UTF32_LE, codecs.BOM_UTF32_BE)) else "UTF-16"
        raise ConfigError([ConfigIssue(name, 1, 1, "", f"{kind} text (its byte-order mark): save it as UTF-8")])
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(
            [ConfigIssue(name, line, col, "", f"not UTF-8 text (byte 0x{data[exc.start]:02x})")]
        ) from None


def _position(text: str, index: int) -> tuple[int, int]:
    line = text.count("\n", 0, index) + 1
    return line, index - (text.rfind("\n", 0, index) + 1) + 1


def _compose(text: str, name: str) -> tuple[_Loader, yaml.Node | None]:
    """Parse ``text`` into its node graph; ConfigError with a position on any YAML error."""
    try:
        loader = _Loader(text)  # the reader checks every character here
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, name, text) from None
    loader.name = name
    try:
        return loader, loader.get_single_node()
    except yaml.YAMLError as exc:
        loader.dispose()
        raise _yaml_error(exc, name, text) from None


def _yaml_error(exc: yaml.YAMLError, name: str, text: str | None = None) -> ConfigError:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (None, None)
        where = mark.name if mark else name
        message = str(exc.problem) if isinstance(exc, _LimitError) else f"YAML syntax error: {exc.problem or exc}"
        return ConfigError([ConfigIssue(where, line, col, "", message)])
    if isinstance(exc, yaml.reader.ReaderError) and text is not None:
        line, col = _position(text, exc.position)
        char = exc.character if isinstance(exc.character, int) else ord(exc.character)
        return ConfigError([ConfigIssue(name, line, col, "", f"character U+{char:04X} is not allowed in YAML")])
    return ConfigError([ConfigIssue(name, None, None, "", f"YAML error: {exc}")])


_MERGE = "tag:yaml.org,2002:merge"
_PLAIN_TAGS = frozenset({"tag:yaml.org,2002:map", "tag:yaml.org,2002:seq"})


def _mark(node: yaml.Node) -> tuple[str, int, int]:
    return node.start_mark.name, node.start_mark.line + 1, node.start_mark.column + 1


class _Builder:
    """Turns node graphs into plain data, counting every value it makes (aliases expand once per use)."""

    def __init__(self, smap: SourceMap, env: Mapping[str, str], roots: Sequence[Path]):
        self.smap = smap
        self.env = env
        self.roots = roots
        self.issues: list[ConfigIssue] = []
        self.nodes = 0

    def build(self, node: yaml.Node, path: tuple[Any, ...], loader: _Loader, stack: tuple[str, ...] = ()) -> Any:
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise _LimitError(node.start_mark, f"more than {MAX_NODES} values once aliases are expanded")
        if len(path) > MAX_DEPTH:
            raise _LimitError(node.start_mark, f"nested deeper than {MAX_DEPTH} levels")
        self.smap.marks[path] = _mark(node)
        if node.tag == "!include" and isinstance(node, yaml.ScalarNode):
            return self.include(node, path, stack)
        if isinstance(node, yaml.CollectionNode) and node.tag not in _PLAIN_TAGS:
            # PyYAML's constructors would build `!!python/object {..}` or `!include [..]` as a plain mapping or
            # list: a tag that does nothing here must not look as if it did
            file, line, col = _mark(node)
            shown = node.tag if len(node.tag) <= 80 else node.tag[:77] + "..."
            self.issues.append(
                ConfigIssue(file, line, col, format_path(path), f"tag {shown} is not allowed on a mapping or list")
            )
            return None
        if isinstance(node, yaml.MappingNode):
            return self.mapping(node, path, loader, stack)
        if isinstance(node, yaml.SequenceNode):
            return [self.build(item, (*path, i), loader, stack) for i, item in enumerate(node.value)]
        value = self.scalar(loader, node, path)
        if isinstance(value, str) and "${" in value:
            value = self.substitute(loader, node, value, path)
        return value

    def mapping(self, node: yaml.MappingNode, path: tuple[Any, ...], loader: _Loader, stack: tuple[str, ...]) -> Any:
        # `<<: *anchor`, `<<: [*a, *b]` and `<<: !include FILE#/ptr` merge mappings under this one's own keys
        # (which win; among the merged, the first); built here rather than by PyYAML's flatten_mapping,
        # which copies every merged pair (a chain of merges doubles at each step) and mutates anchored nodes
        out: dict[Any, Any] = {}
        own = []
        for key_node, value_node in node.value:
            if key_node.tag != _MERGE:
                own.append((key_node, value_node))
                continue
            sources = value_node.value if isinstance(value_node, yaml.SequenceNode) else [value_node]
            for source in sources:
                base = self.build(source, path, loader, stack)
                if isinstance(base, dict):
                    for k, v in base.items():
                        out.setdefault(k, v)
                elif base is not None:
                    self.issues.append(self.smap.issue(path, "'<<' merges mappings only"))
        self.smap.marks[path] = _mark(node)
        merged = set(out)
        for key_node, value_node in own:
            if not isinstance(key_node, yaml.ScalarNode):
                self.issues.append(self.smap.issue(path, "a mapping key must be a scalar"))
                continue
            key = self.scalar(loader, key_node, path)
            if key in out and key not in merged:
                self.smap.marks[(*path, key)] = _mark(key_node)
                self.issues.append(self.smap.issue((*path, key), f"duplicate key {key!r}"))
            merged.discard(key)
            out[key] = self.build(value_node, (*path, key), loader, stack)
        return out

    def scalar(self, loader: _Loader, node: yaml.Node, path: tuple[Any, ...]) -> Any:
        try:
            return loader.construct_object(node, deep=True)
        except yaml.YAMLError:
            raise
        except Exception as exc:  # PyYAML's constructors raise what they meet: a date 2024-13-45, `!!int ''`
            file, line, col = _mark(node)
            self.issues.append(ConfigIssue(file, line, col, format_path(path), f"bad {node.tag} value: {exc}"))
            return None

    def substitute(self, loader: _Loader, node: yaml.Node, text: str, path: tuple[Any, ...]) -> Any:
        used: list[tuple[str, str]] = []

        def repl(m: re.Match[str]) -> str:
            name, fallback = m.group(1), m.group(2)
            if name in self.env:
                used.append((name, self.env[name]))
                return self.env[name]
            if fallback is not None:
                return fallback
            self.issues.append(self.smap.issue(path, f"environment variable {name} is not set"))
            return ""

        value: Any = _ENV_RE.sub(repl, text).replace("$${", "${")
        if used:
            self.smap.substituted[path] = Substitution(text, tuple(used))
        if node.tag == "tag:yaml.org,2002:str" and getattr(node, "style", None) is None and value != node.value:
            # an unquoted scalar that was all one variable keeps YAML's typing (a port stays an int)
            resolved = loader.resolve(yaml.ScalarNode, value, (True, False))
            if resolved != "tag:yaml.org,2002:str":
                # a value that does not construct stays text; the field's own validation says what it needed
                with contextlib.suppress(Exception):
                    value = loader.construct_object(yaml.ScalarNode(resolved, value), deep=True)
        return value

    def include(self, node: yaml.ScalarNode, path: tuple[Any, ...], stack: tuple[str, ...]) -> Any:
        """``!include FILE#/json/pointer``: a value taken from another YAML file (relative to this one)."""
        ref = str(node.value)
        file_part, _, pointer = ref.partition("#")
        target = Path(node.start_mark.name).parent / file_part
        try:
            resolved = target.resolve()
        except (OSError, RuntimeError) as exc:
            self.issues.append(self.smap.issue(path, f"!include {ref!r}: cannot resolve {target}: {exc}"))
            return None
        if not any(resolved.is_relative_to(root) for root in self.roots):
            self.issues.append(
                self.smap.issue(
                    path,
                    f"!include {ref!r}: {resolved} is outside the config's folder {self.roots[0]} "
                    f"(allow further folders with {INCLUDE_DIRS_ENV})",
                )
            )
            return None
        if str(resolved) in stack:
            self.issues.append(self.smap.issue(path, f"!include {ref!r} includes itself"))
            return None
        if len(stack) >= MAX_INCLUDES:
            self.issues.append(self.smap.issue(path, f"!include {ref!r}: more than {MAX_INCLUDES} nested includes"))
            return None
        try:
            text = _read_text(target, regular_only=True)
            loader, root = _compose(text, str(target))  # positions of included values name the included file
        except ConfigError as exc:
            self.issues.append(self.smap.issue(path, f"!include {ref!r}: {target} is not a usable YAML file"))
            self.issues.extend(exc.issues)
            return None
        try:
            node_at: Any = root
            for part in [p for p in pointer.split("/") if p]:
                if isinstance(node_at, yaml.MappingNode):
                    node_at = next((v for k, v in node_at.value if k.value == part), None)
                elif isinstance(node_at, yaml.SequenceNode) and part.isdigit() and int(part) < len(node_at.value):
                    node_at = node_at.value[int(part)]
                else:
                    node_at = None
                if node_at is None:
                    self.issues.append(self.smap.issue(path, f"!include {ref!r}: {target} has nothing at {pointer!r}"))
                    return None
            return self.build(node_at, path, loader, (*stack, str(resolved))) if node_at else None
        finally:
            loader.dispose()


def _include_roots(path: str | Path, env: Mapping[str, str], include_dirs: Iterable[str | Path] | None) -> list[Path]:
    extra = (
        include_dirs if include_dirs is not None else [d for d in env.get(INCLUDE_DIRS_ENV, "").split(os.pathsep) if d]
    )
    return [Path(path).parent.resolve(), *(Path(d).resolve() for d in extra)]


def include_file(
    smap: SourceMap,
    path: tuple[Any, ...],
    ref: str,
    *,
    env: Mapping[str, str] | None = None,
    include_dirs: Iterable[str | Path] | None = None,
    anywhere: bool = False,
) -> Any:
    """The value at ``path`` loaded from ``ref`` (``FILE#/pointer``) as if it were written ``!include ref``:
    relative to the file holding ``path``, its values' positions recorded in ``smap`` under ``path``.

    For a config key whose plain string names a file (a Modbus profile). ``anywhere`` lets the file lie
    outside the include folders, as such a key always could. Raises ConfigError, positioned.
    """
    env = os.environ if env is None else env
    file, line, col = smap.locate(path)
    roots = _include_roots(smap.file, env, include_dirs)
    if anywhere:
        roots.append((Path(file).parent / ref.partition("#")[0]).resolve().parent)
    mark = yaml.Mark(file, 0, (line or 1) - 1, (col or 1) - 1, None, 0)
    builder = _Builder(smap, env, roots)
    try:
        data = builder.include(yaml.ScalarNode("!include", ref, start_mark=mark), path, ())
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, file) from None
    if builder.issues:
        raise ConfigError(builder.issues)
    return data


def load_yaml(
    path: str | Path,
    env: Mapping[str, str] | None = None,
    text: str | None = None,
    include_dirs: Iterable[str | Path] | None = None,
    regular_only: bool = False,
) -> tuple[Any, SourceMap]:
    """Parse one YAML file into plain data and its SourceMap; raises ConfigError, positioned, on any problem.

    ``include_dirs``: folders besides the file's own that ``!include`` may read (default: those
    listed in ``FLEETMESH_INCLUDE_DIRS``). ``regular_only``: refuse a ``path`` that is no regular
    file (a FIFO would block the reader until a writer comes; at start one may be meant, as in
    ``fleetmesh run <(envsubst < cfg)``, an included file never is).
    """
    name = str(path)
    env = os.environ if env is None else env
    smap = SourceMap(name)
    if text is None:
        text = _read_text(Path(path), regular_only=regular_only)
    loader, node = _compose(text, name)
    try:
        if node is None:
            return {}, smap
        builder = _Builder(smap, env, _include_roots(path, env, include_dirs))
        data = builder.build(node, (), loader)
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, name) from None
    finally:
        loader.dispose()
    if builder.issues:
        raise ConfigError(builder.issues)
    return data, smap
