"""Which config regexes a robot's line could make backtrack for ever (ReDoS), found when the config loads.

Python's ``re`` has no time limit, and a pattern runs on the event loop: one line
against ``^Status: (\\w+\\s?)+$`` that almost matches (``Status: aaaa...a!``,
30 characters) takes longer than the age of the universe, and every robot of
the gateway stops with it. The exponential cases are a repetition whose body
can itself match the same text in more than one way: a repeated part inside a
repetition (``(a+)+``, ``(\\w+\\s*)*``) when nothing else in the body must match
a character the inner part cannot, and alternatives inside a repetition that
can start with the same character (``(\\w|\\d)+``, ``(a|ab)*``). Those patterns
are refused with the fix: a possessive quantifier (``\\w++``) or an atomic group
(``(?>...)``), which never give back what they matched (Python 3.11).

Not found here: polynomial backtracking (``.*a.*a.*a``), bounded by the line's
``max_length``, and overlaps that only show past a repeated part's first character.
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["catastrophic"]

_parser: Any = re._parser  # type: ignore[attr-defined]
_c: Any = re._constants  # type: ignore[attr-defined]

_REPEATS = (_c.MAX_REPEAT, _c.MIN_REPEAT)
_MANY = 16
"""A repetition of more than this many times counts as unbounded (``{1,3}`` inside ``{3}`` is harmless)."""

_SAMPLE = [chr(i) for i in range(128)] + ["\u00e9", "\u0660", "\u2028", "\u3000", "\u4e00"]
"""The characters two parts are compared on: ASCII and a few others (a digit, a space, a letter elsewhere)."""


def catastrophic(pattern: str, flags: int = 0) -> str | None:
    """Why ``pattern`` can backtrack exponentially on some line, or None."""
    try:
        parsed = _parser.parse(pattern, flags)
    except re.error:
        return None  # the compile reports it
    return _walk(list(parsed), parsed.state.flags)  # with the inline flags, (?i)


def _walk(items: list[tuple[Any, Any]], flags: int) -> str | None:
    """Why some unbounded repetition among ``items`` (at any depth) is ambiguous, or None."""
    for op, av in items:
        if op in _REPEATS:
            _, high, body = av
            many = high is _c.MAXREPEAT or high > _MANY
            body = list(body)
            if many and (why := _ambiguous(body, flags)) is not None:
                return why
            if (why := _walk(body, flags)) is not None:
                return why
        elif op is _c.POSSESSIVE_REPEAT or op is _c.ATOMIC_GROUP:
            # gives back nothing once matched; what it holds is checked on its own
            body = av[2] if op is _c.POSSESSIVE_REPEAT else av
            if (why := _walk(list(body), flags)) is not None:
                return why
        else:
            for sub in _children(op, av):
                if (why := _walk(sub, flags)) is not None:
                    return why
    return None


def _children(op: Any, av: Any) -> list[list[tuple[Any, Any]]]:
    if op is _c.SUBPATTERN:
        return [list(av[3])]
    if op is _c.BRANCH:
        return [list(b) for b in av[1]]
    if op in (_c.ASSERT, _c.ASSERT_NOT):
        return [list(av[1])]
    if op is _c.GROUPREF_EXISTS:
        return [list(b) for b in av[1:] if b is not None]
    return []


def _ambiguous(body: list[tuple[Any, Any]], flags: int) -> str | None:
    """Why the body of an unbounded repetition can match one text in more than one way, or None."""
    items = _flatten(body)
    for i, (op, av) in enumerate(items):
        if op is _c.BRANCH and _branches_overlap([list(b) for b in av[1]], flags):
            return "alternatives inside a repetition can match the same text"
        if op in _REPEATS and (av[1] is _c.MAXREPEAT or av[1] > _MANY) and _can_vary([(op, av)]):
            inner = _first(list(av[2]), flags)
            others = items[:i] + items[i + 1 :]
            # the repetition's iterations can split what the inner part matched, unless the body also needs a
            # character the inner part cannot match
            if not any(_mandatory(o) and not (_first([o], flags) & inner) for o in others):
                return "a repeated part inside a repetition"
    return None


def _flatten(items: list[tuple[Any, Any]]) -> list[tuple[Any, Any]]:
    """A sequence with its non-capturing and capturing groups opened (one level of items)."""
    out: list[tuple[Any, Any]] = []
    for op, av in items:
        if op is _c.SUBPATTERN:
            out.extend(_flatten(list(av[3])))
        else:
            out.append((op, av))
    return out


def _can_vary(body: list[tuple[Any, Any]]) -> bool:
    """Whether the part can match texts of more than one length (so iterations can split a text differently)."""
    lo, hi = _width(body)
    return hi > 0 and lo != hi


def _width(items: list[tuple[Any, Any]]) -> tuple[int, int]:
    lo, hi = _parser.SubPattern(_parser.State(), list(items)).getwidth()
    return int(lo), int(hi)


def _mandatory(item: tuple[Any, Any]) -> bool:
    """Whether the item must match at least one character."""
    return _width([item])[0] > 0


def _branches_overlap(branches: list[list[tuple[Any, Any]]], flags: int) -> bool:
    firsts = [_first(b, flags) for b in branches]
    return any(a & b for i, a in enumerate(firsts) for b in firsts[i + 1 :])


def _first(items: list[tuple[Any, Any]], flags: int) -> set[str]:
    """The sample characters a match of ``items`` can start with (all of them when unsure)."""
    items = _flatten(items)
    out: set[str] = set()
    for op, av in items:
        if op in _REPEATS or op is _c.POSSESSIVE_REPEAT:
            out |= _first(list(av[2]), flags)
            if av[0] == 0:
                continue  # may match nothing: the next item starts the match as well
            return out
        if op is _c.BRANCH:
            for b in av[1]:
                out |= _first(list(b), flags)
            if all(_width(list(b))[0] > 0 for b in av[1]):
                return out
            continue
        if op in (_c.AT, _c.ASSERT, _c.ASSERT_NOT):
            continue  # width 0
        chars = _chars(op, av, flags)
        if chars is None:
            return set(_SAMPLE)
        return out | chars
    return out


_SINGLE = (_c.LITERAL, _c.NOT_LITERAL, _c.ANY, _c.IN, _c.CATEGORY)


def _chars(op: Any, av: Any, flags: int) -> set[str] | None:
    """The sample characters one single-character item matches; None when it is not one."""
    return _set_of([(op, av)], flags) if op in _SINGLE else None


def _set_of(items: list[tuple[Any, Any]], flags: int) -> set[str]:
    """The sample characters a character class matches, by running it (the compiler takes parsed items)."""
    code = _compile_items(items, flags)
    return {ch for ch in _SAMPLE if code.fullmatch(ch)}


def _compile_items(items: list[tuple[Any, Any]], flags: int) -> re.Pattern[str]:
    state = _parser.State()
    state.flags = flags
    sub = _parser.SubPattern(state, list(items))
    return re._compiler.compile(sub, flags)  # type: ignore[attr-defined,no-any-return]
