"""Config regexes that a robot's line could make backtrack for ever (ReDoS) are refused when the config loads.

``re`` has no time limit and runs on the event loop: ``^Status: (\\w+\\s?)+$`` against ``Status: `` and 30
``a`` and a ``!`` would stop every robot of the gateway. The fix the error names (a possessive quantifier
or an atomic group) is always accepted.
"""

from __future__ import annotations

import re
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.tcp.backtracking import catastrophic
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry

HOSTILE = r"^Status: (\w+\s?)+$"

EXPONENTIAL = [
    HOSTILE,
    r"(a+)+$",
    r"(a*)*b",
    r"(\w+\s*)*x",
    r"^(.*,)*x",
    r"(x+x+)+y",
    r"(?:\d+)+$",
    r"(a+a)+!",
    r"(\w+|\d+)*$",
    r"(?i)(A+)+$",
    r"(?=(a+)+)b",
    r"(?:a+){2,20}$",
]
LINEAR = [
    r"^Location: (?P<x>-?\d+) (?P<y>-?\d+) (?P<th>-?\d+)",
    r"^StateOfCharge: (?P<soc>[\d.]+)",
    r"^Status: (?P<s>.*)$",
    r"(\d{1,3}\.){3}\d{1,3}",
    r"(\w+\s)+$",
    r"^(foo|bar)+$",
    r"^Name: (?P<robot_id>[\w.-]+)$",
    r"(\w++\s?)+$",
    r"(?>\w+\s?)+$",
    r"([a-z]+,)+$",
    r"^(\S+\s+)*end$",
    r"(\w|\d)+$",  # one character class to re: nothing to backtrack over
]


@pytest.mark.parametrize("pattern", EXPONENTIAL)
def test_exponential_patterns_are_found(pattern: str) -> None:
    assert catastrophic(pattern) is not None


@pytest.mark.parametrize("pattern", LINEAR)
def test_ordinary_patterns_pass(pattern: str) -> None:
    assert catastrophic(pattern) is None


def load(block: dict[str, Any]) -> Any:
    return load_config("t.yaml", registry(), text=yaml.safe_dump({"connectors": [block]}))


@pytest.mark.parametrize(
    "change",
    [
        {"patterns": [{"match": HOSTILE, "state": {"task_id": {"const": "x"}}}]},
        {"poll": [{"send": "status", "until": HOSTILE}]},
        {"commands": {"move_to_goal": {"send": "goto ${goal}", "succeeded": r"^Arrived at ${goal}(\w+ ?)*$"}}},
        {"command_errors": [r"^CommandError: (\S+ ?)+$"]},
        {"session": {"fail": [HOSTILE]}},
    ],
)
def test_a_config_regex_that_can_backtrack_for_ever_is_a_load_error(
    connector_block: Any, password: str, change: dict[str, Any]
) -> None:
    block = connector_block(7171)
    block.update(change)
    with pytest.raises(ConfigError) as err:
        load(block)
    text = str(err.value)
    assert "can take for ever on a robot's line that almost matches it" in text and "t.yaml:" in text
    assert "possessive" in text


_atoms = st.sampled_from(["a", "b", r"\w", r"\d", r"\s", ".", "[a-c]", "[^,]", ",", r"\S", "(?:ab)"])
_quantifiers = st.sampled_from(["", "+", "*", "?", "{2}", "{1,3}", "{2,}", "{0,40}"])


def _possessive(pattern: str) -> str:
    """Every quantifier of a pattern built by ``patterns`` made possessive."""
    return re.sub(r"(\+|\*|(?<!\()\?|\{\d+(?:,\d*)?\})(?!\+)", r"\1+", pattern)


patterns = st.recursive(
    st.builds(lambda a, q: a + q, _atoms, _quantifiers),
    lambda inner: st.one_of(
        st.lists(inner, min_size=1, max_size=3).map("".join),
        st.builds(lambda a, b, q: f"(?:{a}|{b}){q}", inner, inner, _quantifiers),
        st.builds(lambda a, q: f"({a}){q}", inner, _quantifiers),
        st.builds(lambda a: f"(?>{a})", inner),
        st.builds(lambda a: f"(?={a})", inner),
    ),
    max_leaves=8,
)


@given(patterns)
@settings(max_examples=500, deadline=None)
def test_any_pattern_is_judged_and_its_possessive_form_passes(pattern: str) -> None:
    re.compile(pattern)
    why = catastrophic(pattern)
    assert why is None or why in (
        "a repeated part inside a repetition",
        "alternatives inside a repetition can match the same text",
    )
    assert catastrophic(_possessive(pattern)) is None


@given(st.text(max_size=30))
@settings(max_examples=300)
def test_any_text_as_a_pattern_is_judged_or_left_to_the_compiler(text: str) -> None:
    why = catastrophic(text)
    assert why is None or isinstance(why, str)
