"""docs/security.md's promises, against real parts: a gateway that is the site's Zenoh router with usrpwd
authentication and access control (examples/configs/secure.yaml), real client sessions, real commands."""

from __future__ import annotations

import ast
import asyncio
import contextlib
import json
import logging
import os
import re
import shutil
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any, cast

import pytest
import zenoh

from fleetmesh.gateway import keys
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.config import ConfigError, load_config
from fleetmesh.gateway.contracts.plugins import registry
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.engine.sim import SimConnector
from fleetmesh.gateway.testing import Cert, consumer_bus, free_port, make_pki, running_gateway, wait_until
from fleetmesh.schemas import Command, CommandReply, CommandStatus, Pause, Resume

from .conftest import zenoh_client

SECURE = "examples/configs/secure.yaml"
FM_TOKEN = "fm-token-7f3a9c"  # a test secret: the secrets fixture checks it never reaches a log

# Every way a key expression can name sim-0's command key without being it. The first three are the
# ones the router's ACL (a rule on fleetmesh/robot/*/*/cmd) does not match: only the gateway can refuse them.
WILDCARD_COMMAND_KEYS = [
    "fleetmesh/robot/sim/sim-0/cmd/**",
    "fleetmesh/robot/sim/sim-0/**",
    "fleetmesh/robot/sim/sim-0/c$*",
    "fleetmesh/robot/sim/**",
    "fleetmesh/robot/**/cmd",
    "fleetmesh/**",
    "**",
    "fleetmesh/robot/sim/*/cmd",
    "fleetmesh/robot/*/sim-0/cmd",
    "fleetmesh/robot/sim/sim-$*/cmd",
]


@contextlib.asynccontextmanager
async def secure_gateway(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, extra_connector: str | None = None
) -> AsyncIterator[Gateway]:
    """examples/configs/secure.yaml on a free port, users fm and dash, robots online; ``gw.endpoint``."""
    # svc: a user no policy names (another gateway, the site service's), allowed what the default allows
    (tmp_path / "users.txt").write_text("fm:fm-pass\ndash:dash-pass\nsvc:svc-pass\n")
    monkeypatch.setenv("FLEETMESH_USERS_FILE", str(tmp_path / "users.txt"))
    monkeypatch.setenv("FLEETMESH_ROUTER_PASSWORD", "gw-pass")
    monkeypatch.setenv("FM_TOKEN", FM_TOKEN)
    port = free_port()
    text = (repo / SECURE).read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    if extra_connector:
        text = text.replace("connectors:\n", f"connectors:\n  - {extra_connector}\n")
    async with running_gateway(text, path=repo / SECURE) as gw:
        gw.endpoint = f"tcp/127.0.0.1:{port}"  # type: ignore[attr-defined]
        await wait_until(
            lambda: all(c.robots and all(r.online for r in c.robots.values()) for c in gw.contexts.values()),
            message="robots online",
        )
        yield gw


def ask(
    endpoint: str, selector: str, payload: str, attachment: dict[str, Any] | None = None, user: str | None = None
) -> tuple[dict[str, str], list[str]]:
    """One get from a fresh session (as ``user``, password ``<user>-pass``): ({key: payload} of the ok replies,
    error payloads)."""
    s = zenoh_client(endpoint, user, f"{user}-pass")
    try:
        oks, errs = {}, []
        kwargs: dict[str, Any] = {"attachment": json.dumps(attachment)} if attachment else {}
        if payload:
            kwargs["payload"] = payload
        for r in s.get(selector, timeout=3, **kwargs):
            if r.ok is not None:
                oks[str(r.ok.key_expr)] = r.ok.payload.to_string()
            elif r.err is not None:
                errs.append(r.err.payload.to_string())
        return oks, errs
    finally:
        s.close()


def paused(gw: Gateway, robot: str) -> bool:
    return cast(SimConnector, gw.contexts["sim"].connector).sims[robot].paused


# ---------------------------------------------------------------------- promise 1: exact command keys only


async def test_wildcard_command_keys_are_rejected_behind_the_acl(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with secure_gateway(repo, tmp_path, monkeypatch) as gw:
        loop = asyncio.get_running_loop()
        endpoint = gw.endpoint  # type: ignore[attr-defined]
        cmd = Command(id="w1", fleet="sim", robot_id="sim-0", action=Pause()).model_dump_json()
        fm = {"platform": "fm", "token": FM_TOKEN}  # even with the fleet manager's credentials
        for selector in WILDCARD_COMMAND_KEYS:
            for user in ("dash", "fm"):
                oks, errs = await loop.run_in_executor(None, ask, endpoint, selector, cmd, fm, user)
                # the only answers are reads (latest values, counters), which the ACL governs
                reads = [zenoh.KeyExpr(c) for c in (*keys.CACHED, keys.ALL_STATS)]
                assert all(any(r.intersects(zenoh.KeyExpr(k)) for r in reads) for k in oks), (user, selector, list(oks))
                assert not paused(gw, "sim-0"), (user, selector)
                assert all(json.loads(e)["status"] == "rejected" for e in errs), (user, selector, errs)
                if selector in WILDCARD_COMMAND_KEYS[:3] or user == "fm":  # it reached the gateway: a clear no
                    assert errs and "exact key" in json.loads(errs[0])["error"], (user, selector, errs)
        stats = gw.stats_dict()["bus"]["rejected_wildcard_queries"]
        assert stats[keys.fleet_cmds("sim")] >= len(WILDCARD_COMMAND_KEYS)
        # the exact key still works for the fleet manager, and the ACL still stops the dashboard on it
        oks, _ = await loop.run_in_executor(None, ask, endpoint, keys.cmd("sim", "sim-0"), cmd, fm, "dash")
        assert oks == {} and not paused(gw, "sim-0")
        oks, _ = await loop.run_in_executor(None, ask, endpoint, keys.cmd("sim", "sim-0"), cmd, fm, "fm")
        [ok] = oks.values()
        assert CommandReply.model_validate_json(ok).status == CommandStatus.SUCCEEDED and paused(gw, "sim-0")


async def test_service_queryables_refuse_wildcards_stats_and_cache_answer_them(repo: Path, tmp_path: Path) -> None:
    config = """
        gateway: {id: gw1}
        connectors:
          - {type: sim, fleet: a, robots: 1, rate: 20}
        services:
          - {type: mapmerge, continuous: false}
    """
    async with running_gateway(config) as gw:
        await wait_until(lambda: gw.cache.get(keys.state("a", "sim-0")), message="a cached state")
        loop = asyncio.get_running_loop()
        endpoint = gw.endpoint  # type: ignore[attr-defined]

        def get(selector: str) -> tuple[dict[str, str], list[str]]:
            return ask(endpoint, selector, "{}")

        # the merge service acts (merges and answers) on its exact key only
        _, errs = await loop.run_in_executor(None, get, keys.service("mapmerge", "merge"))
        assert errs and "no maps to merge" in errs[0]
        _, errs = await loop.run_in_executor(None, get, "fleetmesh/service/**")
        assert errs and json.loads(errs[0])["status"] == "rejected" and "exact key" in errs[0]
        # reading stays a wildcard's job: every gateway's counters, every robot's latest state
        oks, _ = await loop.run_in_executor(None, get, keys.ALL_STATS)
        assert [json.loads(o)["gateway"] for o in oks.values()] == ["gw1"]
        oks, _ = await loop.run_in_executor(None, get, "fleetmesh/robot/a/**")
        assert any(json.loads(o).get("robot_id") == "sim-0" for o in oks.values())


# ---------------------------------------------------------------------- promise 2: no commanding without credentials


def test_a_platform_that_may_command_without_credentials_is_refused_at_load(tmp_path: Path) -> None:
    cfg = tmp_path / "p.yaml"
    cfg.write_text(
        "platforms:\n"
        "  - id: erp\n"
        '    command: ["agv/*"]\n'
        '  - {id: dash, read: ["**"]}\n'
        '  - {id: fm, token_env: FM_TOKEN, command: ["**"]}\n'
    )
    with pytest.raises(ConfigError) as err:
        load_config(cfg, registry())
    text = str(err.value)
    assert f"{cfg}:3:14: platforms[0].command" in text and "'erp' may command robots without credentials" in text
    assert "token_env" in text and "insecure: true" in text
    assert "platforms[1]" not in text and "platforms[2]" not in text
    run = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1 and f"{cfg}:3:14:" in run.stderr and "without credentials" in run.stderr
    cfg.write_text('platforms:\n  - {id: erp, insecure: true, command: ["agv/*"]}\n')
    assert load_config(cfg, registry()).platforms[0].insecure is True
    run = subprocess.run(
        [sys.executable, "-m", "fleetmesh.gateway.cli", "validate", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0 and "ok" in run.stdout
    assert "platform 'erp' may command without credentials (insecure: true)" in run.stdout


async def test_a_forged_platform_id_cannot_command(repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    async with secure_gateway(repo, tmp_path, monkeypatch) as gw:
        loop = asyncio.get_running_loop()
        cmd = Command(id="f1", fleet="sim", robot_id="sim-0", action=Pause()).model_dump_json()
        for creds in ({"platform": "fm"}, {"platform": "fm", "token": "guess"}, {"platform": "fm", "token": None}):
            oks, _ = await loop.run_in_executor(
                None,
                ask,
                gw.endpoint,  # type: ignore[attr-defined]
                keys.cmd("sim", "sim-0"),
                cmd,
                creds,
                "fm",
            )
            [reply] = [CommandReply.model_validate_json(p) for p in oks.values()]
            assert reply.status == CommandStatus.REJECTED and "bad credentials" in reply.message, creds
            assert not paused(gw, "sim-0")


# ---------------------------------------------------------------------- promise 3: no secret in any log


async def test_no_secret_valid_or_tried_in_any_log_line_or_reply(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("FM_TOKEN", FM_TOKEN)
    tried = "tried-token-5d1e0b"
    config = """
        connectors:
          - {type: sim, fleet: a, robots: 2, rate: 20}
        platforms:
          - {id: fm, token_env: FM_TOKEN, command: ["a/sim-0"], actions: [pause]}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        await wait_until(lambda: len(gw.contexts["sim"].robots) == 2, message="robots")
        refused = [
            await FleetClient(bus, "fm", FM_TOKEN).send("a", "sim-0", Resume()),  # an action it may not send
            await FleetClient(bus, "fm", FM_TOKEN).send("a", "sim-1", Pause()),  # a robot it may not command
            await FleetClient(bus, "fm", tried).send("a", "sim-0", Pause()),  # a wrong token
            await FleetClient(bus, "erp", tried).send("a", "sim-0", Pause()),  # an unknown platform
        ]
        for r in refused:
            assert r.status == CommandStatus.REJECTED and tried not in r.message and FM_TOKEN not in r.message, r
        # ... and a tried token sent as garbage attachment, straight over Zenoh
        await bus.get(
            keys.cmd("a", "sim-0"),
            Command(id="g", fleet="a", robot_id="sim-0", action=Pause()).model_dump_json(),
            attachment=f"not json {tried}",
        )
    text = caplog.text
    assert "refused command" in text and "from 'fm'" in text and "from 'erp'" in text  # one line per platform
    assert tried not in text and FM_TOKEN not in text


def test_the_secret_check_fails_a_test_that_logs_its_token(repo: Path, tmp_path: Path) -> None:
    """The conftest plugin itself: a test that logs an env token errors, and the report masks the token."""
    shutil.copy(repo / "tests/conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_leak.py").write_text(
        "import logging\n"
        "def test_leaks(monkeypatch):\n"
        "    monkeypatch.setenv('LEAK_TOKEN', 'leaky-value-91')\n"
        "    logging.getLogger('x').info('connecting with %s', 'leaky-value-91')\n"
        "def test_clean(monkeypatch):\n"
        "    monkeypatch.setenv('LEAK_TOKEN', 'leaky-value-91')\n"
        "    logging.getLogger('x').info('connecting with a token')\n"
    )
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--rootdir",
            str(tmp_path),
            "-o",
            "addopts=",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert "2 passed, 1 error" in run.stdout and "ERROR at teardown of test_leaks" in run.stdout, run.stdout
    assert "the secret of LEAK_TOKEN appears" in run.stdout and "connecting with ***" in run.stdout
    assert "leaky-value-91" not in run.stdout  # the report masks it too


# ---------------------------------------------------------------------- promise: reads denied by the ACL stay denied


async def test_the_dashboard_never_reads_fleet_mir_even_through_a_wider_key(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with secure_gateway(
        repo, tmp_path, monkeypatch, extra_connector="{type: sim, name: mir, fleet: mir, robots: 1, rate: 20}"
    ) as gw:
        endpoint = gw.endpoint  # type: ignore[attr-defined]
        await wait_until(lambda: gw.cache.get(keys.state("mir", "sim-0")), message="a mir state")
        loop = asyncio.get_running_loop()
        got: dict[str, list[str]] = {"dash": [], "fm": []}
        sessions = {u: await loop.run_in_executor(None, zenoh_client, endpoint, u, f"{u}-pass") for u in got}
        try:
            for user, s in sessions.items():
                for sub_key in ("fleetmesh/robot/**", "fleetmesh/robot/mir/**", "**"):
                    s.declare_subscriber(sub_key, lambda sample, u=user: got[u].append(str(sample.key_expr)))
            await wait_until(
                lambda: any("/mir/" in k for k in got["fm"]) and any("/sim/" in k for k in got["dash"]),
                message="fm sees mir, dash sees sim",
            )
            await asyncio.sleep(0.5)
            assert not [k for k in got["dash"] if "/mir/" in k]
            for selector in ("fleetmesh/robot/**", "fleetmesh/robot/mir/*/state", "**"):
                oks, _ = await loop.run_in_executor(None, ask, endpoint, selector, "", None, "dash")
                assert not [k for k in oks if "/mir/" in k], (selector, list(oks))
                assert "/mir/" in selector or [k for k in oks if "/sim/" in k], selector  # sim yes, mir never
                oks, _ = await loop.run_in_executor(None, ask, endpoint, selector, "", None, "fm")
                assert [k for k in oks if "/mir/" in k], selector

            def tokens(user: str) -> list[str]:
                return [
                    str(r.ok.key_expr)
                    for r in sessions[user].liveliness().get("fleetmesh/robot/**", timeout=2)
                    if r.ok is not None
                ]

            dash_tokens, fm_tokens = (
                await loop.run_in_executor(None, tokens, "dash"),
                await loop.run_in_executor(None, tokens, "fm"),
            )
            assert keys.robot("sim", "sim-0") in dash_tokens and keys.robot("mir", "sim-0") not in dash_tokens
            assert keys.robot("mir", "sim-0") in fm_tokens
        finally:
            for s in sessions.values():
                s.close()


# What a peer could forge to steer robots past the platform permissions: a site registration (every site command
# to sim-0 is turned through it), the robot's map (the site service registers it from that) and its state.
FORGED_KEYS = [
    keys.registration("plant", "sim", "sim-0"),
    keys.map_("sim", "sim-0"),
    keys.state("sim", "sim-0"),
    "fleetmesh/**",  # a put on a wider key reaches every subscriber it intersects
]


async def test_platforms_and_dashboards_publish_nothing_not_even_through_a_wider_key(
    repo: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async with secure_gateway(repo, tmp_path, monkeypatch) as gw:
        endpoint = gw.endpoint  # type: ignore[attr-defined]
        seen: list[tuple[str, str]] = []
        deleted: list[str] = []
        gw.bus.subscribe(
            "**",
            lambda m: deleted.append(m.key) if m.deleted else seen.append((m.key, m.payload.decode(errors="replace"))),
        )
        loop = asyncio.get_running_loop()

        def forge(user: str) -> None:
            s = zenoh_client(endpoint, user, f"{user}-pass")
            try:
                for key in FORGED_KEYS:
                    s.put(key, f"forged by {user}")
                    s.delete(key)
            finally:
                s.close()

        for user in ("dash", "fm", "svc"):
            await loop.run_in_executor(None, forge, user)
        # svc's puts and deletes arrive: the gateway would have seen the others' too
        await wait_until(
            lambda: {k for k, p in seen if p == "forged by svc"} == set(deleted) == set(FORGED_KEYS),
            message="svc's puts and deletes",
        )
        await asyncio.sleep(0.5)
        assert not [(k, p) for k, p in seen if p in ("forged by dash", "forged by fm")]
        assert sorted(deleted) == sorted(FORGED_KEYS)  # svc's deletes, none of the others'
        assert gw.cache.get(keys.state("sim", "sim-0")) is not None  # the gateway's own data still flows


# ---------------------------------------------------------------------- promise: loopback only by default


def _own_sockets() -> list[tuple[str, str, str]]:
    """(protocol, local address hex, state hex) of every TCP/UDP socket this process holds (from /proc)."""
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        with contextlib.suppress(OSError):
            link = os.readlink(fd)
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/self/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                out.append((proto, fields[1].rsplit(":", 1)[0], fields[3]))
    return out


async def test_a_default_gateway_listens_on_loopback_only_and_does_not_scout() -> None:
    config = load_config("<test>.yaml", registry(), text="connectors: [{type: sim, fleet: a, robots: 1}]\n")
    before = set(_own_sockets())
    gw = Gateway(config)
    await gw.start()
    try:
        opened = [s for s in _own_sockets() if s not in before]
    finally:
        await gw.stop()
    loopback = {"0100007F", "00000000000000000000000001000000"}
    # it listens, on loopback only (a wider bind or multicast scouting shows as 00000000 / a UDP socket)
    assert [s for s in opened if s[0] == "tcp" and s[2] == "0A" and s[1] in loopback], opened
    assert [s for s in opened if s[1] not in loopback] == []
    assert not [s for s in opened if s[0].startswith("udp")]


# ---------------------------------------------------------------------- promise: TLS with client certificates


async def test_tls_with_client_certificates_and_their_common_names_in_the_acl(tmp_path: Path) -> None:
    make_pki(tmp_path, "gateway", "fm", "dash", Cert("rogue", issuer="rogue-ca"))
    port = free_port()
    config = f"""
        bus:
          mode: router
          listen: [tls/localhost:{port}]
          zenoh:
            transport:
              link:
                tls:
                  listen_private_key: {tmp_path}/gateway.key
                  listen_certificate: {tmp_path}/gateway.pem
                  root_ca_certificate: {tmp_path}/ca.pem
                  enable_mtls: true
            access_control:
              enabled: true
              default_permission: allow
              rules:
                - {{id: no-commands, permission: deny, flows: [ingress], messages: [query],
                    key_exprs: ["fleetmesh/robot/*/*/cmd"]}}
              subjects:
                - {{id: dashboards, cert_common_names: [dash]}}
              policies:
                - {{rules: [no-commands], subjects: [dashboards]}}
        connectors:
          - {{type: sim, name: sim, fleet: sim, robots: 1, rate: 20}}
    """

    def session(tls: dict[str, Any]) -> zenoh.Session:
        conf = {
            "mode": "client",
            "connect": {"endpoints": [f"tls/localhost:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls}},
        }
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    def as_(name: str, ca: str = "ca") -> dict[str, Any]:
        return {
            "root_ca_certificate": f"{tmp_path}/{ca}.pem",
            "connect_private_key": f"{tmp_path}/{name}.key",
            "connect_certificate": f"{tmp_path}/{name}.pem",
            "enable_mtls": True,
        }

    def command(tls: dict[str, Any]) -> list[str]:
        s = session(tls)
        try:
            cmd = Command(id="t1", fleet="sim", robot_id="sim-0", action=Pause()).model_dump_json()
            return [r.ok.payload.to_string() for r in s.get(keys.cmd("sim", "sim-0"), payload=cmd, timeout=3) if r.ok]
        finally:
            s.close()

    async with running_gateway(config) as gw:
        await wait_until(
            lambda: all(r.online for r in gw.contexts["sim"].robots.values()) and gw.contexts["sim"].robots,
            message="robots online",
        )
        loop = asyncio.get_running_loop()
        for refused in (
            {"root_ca_certificate": f"{tmp_path}/ca.pem"},  # no client certificate
            as_("rogue"),  # a certificate of another CA
            {},
        ):  # trusting nobody: the gateway's certificate is unknown
            with pytest.raises(zenoh.ZError):
                await loop.run_in_executor(None, session, refused)
        assert await loop.run_in_executor(None, command, as_("dash")) == []  # the dashboard's CN may not command
        assert not paused(gw, "sim-0")
        [ok] = await loop.run_in_executor(None, command, as_("fm"))
        assert CommandReply.model_validate_json(ok).status == CommandStatus.SUCCEEDED and paused(gw, "sim-0")


# ---------------------------------------------------------------------- the promises name real tests


def test_every_promise_names_a_test_that_exists(repo: Path) -> None:
    text = (repo / "docs/security.md").read_text()
    promises = re.findall(
        r"^(\d+)\. (.*?)(?=^\d+\. |^\S|\Z)",
        text.split("## Promises", 1)[1].split("\n## ", 1)[0],
        re.MULTILINE | re.DOTALL,
    )
    assert [int(n) for n, _ in promises] == list(range(1, len(promises) + 1)) and len(promises) >= 10
    defined: dict[str, set[str]] = {}
    for number, body in promises:
        named = re.findall(r"`(tests/[\w/]+\.py)::(test_\w+)`", body)
        assert named, f"promise {number} names no test"
        for path, name in named:
            if path not in defined:
                tree = ast.parse((repo / path).read_text())
                defined[path] = {
                    n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
                }
            assert name in defined[path], f"promise {number}: {path}::{name} does not exist"
