"""Lazy exports of a package's public names (PEP 562): each is imported on first use.

A package's ``__init__`` (or the SDK) lists what it exports as ordinary ``from ... import ...``
statements under ``if TYPE_CHECKING:``. Type checkers read them as they are; at run time nothing
is imported until a name is first asked for, when :func:`lazy_exports`'s ``__getattr__`` finds
that name's import among those statements (read from the module's source once) and runs it. So
loading every plugin's entry point, which any ``fleetmesh`` command does first, imports none of
the connectors, and a command imports only what it uses.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import sys
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["lazy_exports"]


def _imports(source: str, package: str) -> dict[str, tuple[str, str]] | None:
    """Each name the ``if TYPE_CHECKING:`` block of ``source`` imports -> (module, name there);
    None when there is no such block."""
    tree = ast.parse(source)
    guard = next((n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"), None)
    if guard is None:
        return None
    out: dict[str, tuple[str, str]] = {}
    for node in guard.body:
        if isinstance(node, ast.ImportFrom):
            module = (
                importlib.util.resolve_name("." * node.level + (node.module or ""), package)
                if node.level
                else node.module
            )
            for alias in node.names:
                out[alias.asname or alias.name] = (module or "", alias.name)
    return out


def lazy_exports(module_name: str, file: str) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the module ``module_name`` whose source is ``file``: assign
    them at the module's end (``__getattr__, __dir__ = lazy_exports(__name__, __file__)``)."""

    @cache
    def sources() -> dict[str, tuple[str, str]]:
        # relative imports are relative to a package's own name, to a module's parent
        package = module_name if Path(file).name == "__init__.py" else module_name.rpartition(".")[0]
        found = _imports(Path(file).read_text(encoding="utf-8"), package)
        if found is None:
            raise ImportError(
                f"{module_name}: lazy exports, but no 'if TYPE_CHECKING:' block of imports to take them from"
            )
        return found

    def getattr_(name: str) -> Any:
        source = sources().get(name)
        if source is None:
            raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
        module = importlib.import_module(source[0])
        try:
            value = getattr(module, source[1])
        except AttributeError:  # a submodule not imported yet (``from pkg import submodule``)
            value = importlib.import_module(f"{source[0]}.{source[1]}")
        setattr(sys.modules[module_name], name, value)  # later lookups do not come here again
        return value

    def dir_() -> list[str]:
        return sorted({*vars(sys.modules[module_name]), *sources()})

    return getattr_, dir_
