"""The rest block's validation: both robot forms, templates, auth and secrets, clear errors."""

from __future__ import annotations

import textwrap

import pytest

from fleetmesh.connectors.rest.config import BasicAuth, RestConfig
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry

from .conftest import EXAMPLE, PASSWORD

BASE = """
connectors:
  - type: rest
    fleet: f
{body}
"""
STATUS = """    endpoints:
      - path: /status/${robot_id}
        state: {battery.percent: battery}
"""


def load(body: str):
    return load_config("t.yaml", registry(), text=BASE.format(body=textwrap.indent(textwrap.dedent(body), "    ")))


def test_example_validates_with_the_password_from_the_environment():
    cfg = load_config(EXAMPLE, registry())
    rest = cfg.connectors[0]
    assert isinstance(rest, RestConfig)
    assert [t.id for t in rest.targets] == ["mir-1", "mir-2", "mir-3"]
    assert rest.targets[1].base_url == "http://127.0.0.1:8081/robots/2"
    assert isinstance(rest.auth, BasicAuth) and rest.auth.password.get_secret_value() == PASSWORD
    assert PASSWORD not in repr(rest) and PASSWORD not in rest.model_dump_json()


def test_example_needs_the_password(monkeypatch):
    monkeypatch.delenv("MIR_PASSWORD")
    with pytest.raises(
        ConfigError, match=r"mir.yaml:\d+:\d+: connectors\[0\].auth.password: environment variable MIR_PASSWORD"
    ):
        load_config(EXAMPLE, registry())


def test_robot_list_with_own_urls_vars_and_auth(monkeypatch):
    monkeypatch.setenv("AMR_TOKEN", "tok")
    cfg = load(
        textwrap.dedent("""
        base_url: "http://10.0.0.${octet}:8080"
        robots:
          - {id: amr-a, vars: {octet: 21}}
          - {id: amr-b, base_url: "https://amr-b.local/api", auth: {type: bearer, token: "${AMR_TOKEN}"}}
    """)
        + textwrap.dedent(STATUS)
    ).connectors[0]
    a, b = cfg.targets
    assert (a.id, a.n, a.base_url) == ("amr-a", 1, "http://10.0.0.21:8080")
    assert b.base_url == "https://amr-b.local/api" and b.auth.token.get_secret_value() == "tok"
    assert a.auth is None


def test_range_form():
    cfg = load(
        textwrap.dedent("""
        base_url: "http://127.0.0.1:8081/robots/${n}"
        robots: {count: 200, start: 0, id: "r${n|fmt:03d}"}
    """)
        + textwrap.dedent(STATUS)
    ).connectors[0]
    assert len(cfg.targets) == 200
    assert cfg.targets[7].id == "r007" and cfg.targets[7].base_url.endswith("/robots/7")


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("robots: [a, a]\nbase_url: http://x\n" + textwrap.dedent(STATUS), "robot id 'a' appears twice"),
        ("robots: [a]\n" + textwrap.dedent(STATUS), "robot 'a' has no base_url"),
        ("robots: [a]\nbase_url: http://h/${nope}\n" + textwrap.dedent(STATUS), "template needs 'nope'"),
        ("robots: [a]\nbase_url: ftp://h\n" + textwrap.dedent(STATUS), "must start with http://"),
        ("robots: [a b]\nbase_url: http://h\n" + textwrap.dedent(STATUS), "not a valid key segment"),
        ("robots: [a]\nbase_url: http://h\n", "nothing to read"),
        ("robots: [a]\nbase_url: http://h\nendpoints: [{path: /s}]\n", "needs 'state' or 'telemetry'"),
        ("robots: [a]\nbase_url: http://h\npoll_every: 3\n" + textwrap.dedent(STATUS), "unknown key"),
        ("robots: [a]\nbase_url: http://h\nauth: {type: digest}\n" + textwrap.dedent(STATUS), "auth"),
        ("robots: [a]\nbase_url: http://h\ntls: {ca_file: /no/such.pem}\n" + textwrap.dedent(STATUS), "no such file"),
        (
            "robots: [a]\nbase_url: http://h\ncommands: {pause: {path: /p, success: [99]}}\n" + textwrap.dedent(STATUS),
            "each 100-599",
        ),
        (
            "robots: [a]\nbase_url: http://h\nendpoints: [{path: /s, state: {pose.x: {path: x, unit: furlong}}}]\n",
            "unknown unit 'furlong'",
        ),
    ],
)
def test_errors_are_clear_and_positioned(body, message):
    with pytest.raises(ConfigError) as info:
        load(body)
    text = str(info.value)
    assert message in text, text
    assert text.startswith("t.yaml:")


def test_push_only_fleet_needs_no_base_url():
    cfg = load("""
        robots: [a, b]
        push: {port: 0, state: {battery.percent: battery}}
    """).connectors[0]
    assert cfg.push.host == "127.0.0.1" and [t.base_url for t in cfg.targets] == [None, None]
