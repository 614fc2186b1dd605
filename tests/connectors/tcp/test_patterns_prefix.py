"""The literal-prefix shortcut of line patterns never skips a line its regex would match."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetmesh.connectors.tcp.config import LinePattern
from fleetmesh.connectors.tcp.patterns import CompiledPatterns, literal_prefix

REGEXES = [
    r"^Status: (?P<s>.*)$",
    r"^ab?c",
    r"(?i)^foo",
    r"^x|y",
    r"Loc",
    r"(?m)^bar",
    r"^a\.b",
    r"^[ab]c",
    r"^Go+d",
    r"^(?:St)ate",
    r"^\d+",
    r"^EStop pressed",
    r"\AStart",
    r"^a{2}b",
    r"^é\u2028x",
]


@pytest.mark.parametrize(
    ("regex", "prefix"),
    [
        (r"^Status: (?P<s>.*)$", "Status: "),
        (r"^ab?c", "a"),
        (r"(?i)^foo", ""),
        (r"^x|y", ""),
        (r"Loc", ""),
        (r"(?m)^bar", ""),
        (r"^a\.b", "a.b"),
        (r"^[ab]c", ""),
        (r"^Go+d", "G"),
        (r"^EStop pressed", "EStop pressed"),
    ],
)
def test_literal_prefix(regex: str, prefix: str) -> None:
    assert literal_prefix(re.compile(regex)) == prefix


lines = st.one_of(
    st.text(max_size=12),
    st.sampled_from(REGEXES).map(lambda r: r.strip("^$\\A")),
    st.builds(
        lambda a, b: a + b,
        st.sampled_from(
            ["Status: ", "ac", "abc", "FOO", "y", "a.b", "Gooood", "aab", "State", "12", "\nbar", "Start", "é\u2028x"]
        ),
        st.text(max_size=4),
    ),
)


@settings(max_examples=500, deadline=None)
@given(lines)
def test_a_line_a_regex_matches_is_never_skipped(line: str) -> None:
    patterns = CompiledPatterns(
        [LinePattern(match=r, state={f"extra.p{i}": {"const": 1}}) for i, r in enumerate(REGEXES)]
    )
    fields, _ = patterns.apply(line, {}, robot_id="r", fleet="f", on_error=lambda detail: None)
    expected = {f"p{i}": 1 for i, r in enumerate(REGEXES) if re.search(r, line)}
    assert fields.get("extra", {}) == expected
