"""Fetched credentials (``auth: {type: oauth2}`` and ``{type: login}``) against a real HTTP identity
provider and robot API: a token is fetched once and shared, renewed before its end, replaced once when
a robot refuses it, and every hostile token answer is refused before anything reaches a robot."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, unquote

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fleetmesh.connectors.rest import RestConfig
from fleetmesh.connectors.rest.client import RobotClient
from fleetmesh.connectors.rest.config import LoginAuth, OAuth2Auth
from fleetmesh.connectors.rest.errors import AuthenticationError, BadResponse, TokenRefused
from fleetmesh.connectors.rest.tokens import MAX_TOKEN, read_token
from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import WebhookPlatform, consumer_bus, free_port, running_gateway, wait_until

SECRET = "cl1ent-s3cret/with:odd+chars"
PASSWORD = "l0gin-pa55word"


class World:
    """An identity provider, a login call and a robot API on one real HTTP server.

    ``/oauth/token`` issues ``t1``, ``t2``... for client ``fleet`` with :data:`SECRET` (basic auth or in
    the form), each valid ``ttl`` seconds; ``/login`` issues ``L1``... for admin / :data:`PASSWORD`;
    ``/robots/<n>/status`` answers 200 to a token still valid and 401 to anything else. ``answer``, when
    set, is what the token endpoint sends instead (raw bytes)."""

    def __init__(self) -> None:
        self.ttl: float | None = 3600.0
        self.answer: bytes | None = None
        self.valid: dict[str, float] = {}  # token -> expiry (server clock)
        self.fetches: list[dict[str, Any]] = []
        self.refusals = 0
        self.robot_calls = 0
        self.refuse_all = False
        self.stall = 0.0
        self.batches: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        world = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, status: int, body: bytes, kind: str = "application/json") -> None:
                self.send_response(status)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                if self.path == "/oauth/token":
                    self._send(*world.token(dict(self.headers), raw))
                elif self.path == "/login":
                    self._send(*world.login(raw))
                elif self.path == "/hook":
                    status, body = world.robot(self.headers.get("Authorization"))
                    if status == 200:
                        with world.lock:
                            world.batches.append(json.loads(raw))
                    self._send(204 if status == 200 else status, b"" if status == 200 else body)
                else:
                    self._send(404, b"{}")

            def do_GET(self) -> None:
                if self.path.startswith("/robots/"):
                    key = parse_qs(self.path.partition("?")[2]).get("api_key", [None])[0]
                    self._send(
                        *world.robot(self.headers.get("Authorization") or self.headers.get("X-Auth-Token") or key)
                    )
                else:
                    self._send(404, b"{}")

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _issue(self, prefix: str) -> str:
        token = f"{prefix}{len(self.fetches) - 1}"
        self.valid[token] = time.monotonic() + (self.ttl if self.ttl is not None else 1e9)
        return token

    def token(self, headers: dict[str, str], raw: bytes) -> tuple[int, bytes]:
        with self.lock:
            form = {k: v[0] for k, v in parse_qs(raw.decode()).items()}
            basic = headers.get("Authorization", "")
            if basic.startswith("Basic "):
                user, _, secret = base64.b64decode(basic[6:]).decode().partition(":")
                client, secret = unquote(user), unquote(secret)
            else:
                client, secret = form.get("client_id", ""), form.get("client_secret", "")
            self.fetches.append({"form": form, "headers": headers, "client": client})
        if self.stall:
            time.sleep(self.stall)
        with self.lock:
            if self.answer is not None:
                return 200, self.answer
            if form.get("grant_type") != "client_credentials" or client != "fleet" or secret != SECRET:
                return 401, json.dumps({"error": "invalid_client", "error_description": "unknown client"}).encode()
            doc: dict[str, Any] = {"access_token": self._issue("t"), "token_type": "bearer"}
            if self.ttl is not None:
                doc["expires_in"] = self.ttl
            return 200, json.dumps(doc).encode()

    def login(self, raw: bytes) -> tuple[int, bytes]:
        with self.lock:
            body = json.loads(raw)
            self.fetches.append({"body": body})
            if body != {"username": "admin", "password": PASSWORD}:
                return 403, b'{"message": "wrong user or password"}'
            token = self._issue("L")
            return 200, json.dumps({"data": {"token": token, "ttl_ms": (self.ttl or 3600) * 1000}}).encode()

    def robot(self, credential: str | None) -> tuple[int, bytes]:
        with self.lock:
            self.robot_calls += 1
            token = (credential or "").removeprefix("Bearer ")
            if self.refuse_all or self.valid.get(token, 0.0) < time.monotonic():
                self.refusals += 1
                return 401, b'{"message": "token not valid"}'
            return 200, json.dumps({"battery": 81.5, "token": token}).encode()

    def revoke(self) -> None:
        with self.lock:
            self.valid.clear()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def world() -> Iterator[World]:
    w = World()
    try:
        yield w
    finally:
        w.close()


def oauth2(world: World, **kw: Any) -> OAuth2Auth:
    return OAuth2Auth(token_url=f"{world.url}/oauth/token", client_id="fleet", client_secret=SECRET, **kw)


def status(client: RobotClient) -> Any:
    return client.fetch_json("GET", "/status")


def test_one_token_is_fetched_and_sent_as_bearer_to_every_request(world):
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world, scope="robots:read"))
    assert [status(client)["token"] for _ in range(5)] == ["t0"] * 5
    assert len(world.fetches) == 1 and world.refusals == 0
    assert world.fetches[0]["form"] == {"grant_type": "client_credentials", "scope": "robots:read"}
    assert world.fetches[0]["client"] == "fleet"  # basic auth, percent-encoded parts (RFC 6749 2.3.1)


def test_client_credentials_in_the_form_and_extra_params(world):
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world, client_auth="body", params={"audience": "api"}))
    assert status(client)["battery"] == 81.5
    sent = world.fetches[0]
    assert sent["form"]["audience"] == "api" and sent["form"]["client_secret"] == SECRET
    assert "Authorization" not in sent["headers"]


def test_a_token_near_its_end_is_renewed_before_a_robot_refuses_it(world):
    world.ttl = 4.0  # seconds of margin either side: a slow moment must not make a token expire first
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world, renew_before=30))  # renews at half its life
    assert status(client)["token"] == "t0"
    time.sleep(2.4)
    assert status(client)["token"] == "t1"
    assert world.refusals == 0 and len(world.fetches) == 2


def test_a_revoked_token_is_replaced_once_and_the_request_still_succeeds(world):
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world))
    assert status(client)["token"] == "t0"
    world.revoke()
    assert status(client)["token"] == "t1"
    assert world.refusals == 1 and len(world.fetches) == 2


def test_a_robot_that_refuses_every_token_is_an_auth_failure_after_one_more_try(world):
    world.refuse_all = True
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world))
    with pytest.raises(AuthenticationError) as info:
        status(client)
    assert info.value.category == "auth" and not isinstance(info.value, TokenRefused)
    assert world.robot_calls == 2 and len(world.fetches) == 2  # no loop


def test_refused_client_credentials_say_so_without_the_secret(world):
    auth = OAuth2Auth(token_url=f"{world.url}/oauth/token", client_id="fleet", client_secret="wrong-" + SECRET)
    client = RobotClient(f"{world.url}/robots/1", auth=auth)
    with pytest.raises(TokenRefused) as info:
        status(client)
    text = str(info.value)
    assert info.value.category == "auth"
    assert "invalid_client: unknown client" in text and "/oauth/token" in text and "HTTP 401" in text
    assert SECRET not in text and "wrong-" not in text
    assert world.robot_calls == 0


HOSTILE = {
    "not JSON": b"<html>login</html>",
    "a list": b"[1, 2]",
    "no token": b'{"token_type": "bearer", "expires_in": 60}',
    "empty token": b'{"access_token": "", "token_type": "bearer"}',
    "a number as token": b'{"access_token": 12, "token_type": "bearer"}',
    "not bearer": b'{"access_token": "abc", "token_type": "mac"}',
    "no token_type": b'{"access_token": "abc"}',
    "header injection": b'{"access_token": "abc\\r\\nX-Admin: yes", "token_type": "bearer"}',
    "a space": b'{"access_token": "abc def", "token_type": "bearer"}',
    "non-ASCII": b'{"access_token": "abc\\u00e9", "token_type": "bearer"}',
    "too long": json.dumps({"access_token": "a" * (MAX_TOKEN + 1), "token_type": "bearer"}).encode(),
    "NaN lifetime": b'{"access_token": "abc", "token_type": "bearer", "expires_in": NaN}',
    "huge number": b'{"access_token": "abc", "token_type": "bearer", "expires_in": 1e999}',
    "negative lifetime": b'{"access_token": "abc", "token_type": "bearer", "expires_in": -5}',
    "zero lifetime": b'{"access_token": "abc", "token_type": "bearer", "expires_in": 0}',
    "text lifetime": b'{"access_token": "abc", "token_type": "bearer", "expires_in": "soon"}',
    "bool lifetime": b'{"access_token": "abc", "token_type": "bearer", "expires_in": true}',
    "non-UTF-8": b'{"access_token": "\xff\xfe", "token_type": "bearer"}',
    "deep": b"[" * 100_000 + b"]" * 100_000,
}


@pytest.mark.parametrize("answer", HOSTILE.values(), ids=HOSTILE.keys())
def test_hostile_token_answers_are_refused_and_nothing_reaches_the_robot(world, answer):
    world.answer = answer
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world))
    with pytest.raises(BadResponse) as info:
        status(client)
    assert "token answer" in str(info.value) or "not JSON" in str(info.value) or "UTF-8" in str(info.value)
    with pytest.raises(BadResponse):  # the next request, within FAILED_FOR, takes the same refusal
        status(client)
    assert world.robot_calls == 0 and len(world.fetches) == 1


def test_a_provider_sending_its_lifetime_as_text_is_understood(world):
    world.answer = b'{"access_token": "abc", "token_type": "Bearer", "expires_in": "3600"}'
    assert read_token(oauth2(world), json.loads(world.answer), "here") == ("abc", 3600.0)


_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=30),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12,
)
_answers = (
    st.fixed_dictionaries(
        {},
        optional={
            "access_token": _json | st.text(max_size=40),
            "token_type": st.sampled_from(["bearer", "Bearer", "mac", ""]) | _json,
            "expires_in": _json | st.floats() | st.text(max_size=8),
        },
    )
    | _json
)


@settings(max_examples=400, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=_answers)
def test_any_token_answer_gives_a_header_safe_token_or_a_clear_refusal(doc):
    for auth in (
        OAuth2Auth(token_url="/t", client_id="c", client_secret="s"),
        LoginAuth(url="/login", token="access_token", expires_in="expires_in"),
    ):
        try:
            token, lifetime = read_token(auth, doc, "fuzz")
        except BadResponse as exc:
            assert "fuzz" in str(exc)
            continue
        assert 0 < len(token) <= MAX_TOKEN and token.isascii() and token.isprintable() and " " not in token
        assert lifetime is None or 0 < lifetime < float("inf")


def test_threads_without_a_token_wait_for_one_fetch(world):
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world), pool_size=8)
    results: list[Any] = []
    threads = [threading.Thread(target=lambda: results.append(status(client)["token"])) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert results == ["t0"] * 8 and len(world.fetches) == 1


def test_a_token_endpoint_that_hangs_holds_one_thread_not_every_one_in_turn(world):
    from fleetmesh.connectors.rest.config import Timeouts
    from fleetmesh.connectors.rest.errors import RequestTimeout

    world.stall = 3.0
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world), pool_size=6, timeouts=Timeouts(read=0.5))
    errors: list[BaseException] = []

    def poll() -> None:
        try:
            status(client)
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=poll) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert len(errors) == 6 and all(isinstance(e, RequestTimeout) for e in errors)
    assert len(world.fetches) == 1  # the five that waited took the first one's failure
    world.stall = 0.0
    time.sleep(1.1)  # past FAILED_FOR: the next request fetches again
    assert status(client)["battery"] == 81.5


def test_a_robots_own_login_call_with_its_header_and_lifetime_unit(world):
    auth = LoginAuth(
        url="/login",
        body={"username": "admin", "password": PASSWORD},
        token="data.token",
        expires_in={"path": "data.ttl_ms", "unit": "ms"},
        header="X-Auth-Token",
        scheme="",
    )
    world.ttl = 4.0
    client = RobotClient(world.url, auth=auth)
    assert client.fetch_json("GET", "/robots/1/status")["token"] == "L0"
    time.sleep(2.4)  # past half of 4 s, read from the answer in milliseconds
    assert client.fetch_json("GET", "/robots/1/status")["token"] == "L1"
    assert world.refusals == 0


def test_a_refused_login_says_what_the_server_said_without_the_password(world):
    auth = LoginAuth(url="/login", body={"username": "admin", "password": "not-" + PASSWORD})
    with pytest.raises(TokenRefused) as info:
        RobotClient(world.url, auth=auth).fetch_json("GET", "/robots/1/status")
    assert "wrong user or password" in str(info.value) and "HTTP 403" in str(info.value)
    assert PASSWORD not in str(info.value) and PASSWORD not in repr(auth)


def test_the_robots_own_headers_do_not_go_to_the_token_endpoint(world):
    client = RobotClient(f"{world.url}/robots/1", auth=oauth2(world), headers={"X-Robot-Key": "k-123"})
    status(client)
    assert "X-Robot-Key" not in world.fetches[0]["headers"]


def _config(**auth: Any) -> dict[str, Any]:
    return {"type": "rest", "name": "r", "base_url": "http://127.0.0.1:1", "robots": ["a"], "auth": auth}


@pytest.mark.parametrize(
    ("auth", "words"),
    [
        ({"type": "oauth2", "token_url": "ftp://idp/t", "client_id": "c", "client_secret": "s"}, "neither"),
        (
            {
                "type": "oauth2",
                "token_url": "/t",
                "client_id": "c",
                "client_secret": "s",
                "params": {"grant_type": "x"},
            },
            "grant_type",
        ),
        ({"type": "oauth2", "token_url": "/t", "client_id": "", "client_secret": "s"}, "client_id"),
        ({"type": "login", "url": "/login", "header": "X Bad"}, "header"),
        ({"type": "login", "url": "/login\r\nX: y"}, "control"),
        ({"type": "login", "url": "/login", "lifetime": 0}, "lifetime"),
    ],
)
def test_bad_token_settings_are_config_errors(auth, words):
    with pytest.raises(ValidationError) as info:
        RestConfig.model_validate(_config(**auth))
    assert words in str(info.value)


def test_a_push_endpoint_takes_no_fetched_credentials():
    block = _config(type="basic", username="u", password="p")
    block["push"] = {"state": {"battery.percent": "b"}, "auth": {"type": "login", "url": "/login"}}
    with pytest.raises(ValidationError, match=r"push\.auth"):
        RestConfig.model_validate(block)


async def test_a_gateway_polls_three_robots_with_one_shared_token(world, monkeypatch, caplog):
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("IDP_SECRET", SECRET)
    block = {
        "type": "rest",
        "name": "cloud",
        "fleet": "cloud",
        "base_url": f"{world.url}/robots/${{n}}",
        "robots": {"count": 3, "id": "c-${n}"},
        "auth": {
            "type": "oauth2",
            "token_url": f"{world.url}/oauth/token",
            "client_id": "fleet",
            "client_secret": "${IDP_SECRET}",
        },
        "backoff": {"initial": 0.1, "maximum": 0.5},
        "endpoints": [{"path": "/status", "period": 0.1, "state": {"battery.percent": "battery"}}],
    }
    text = yaml.safe_dump({"gateway": {"id": "tok-gw", "log_interval": 0.5}, "connectors": [block]})
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def all_three() -> bool:
            states = await client.states()
            return {k.split("/")[3] for k, s in states.items() if s.battery and s.battery.percent == 81.5} == {
                "c-1",
                "c-2",
                "c-3",
            }

        await wait_until(all_three, message="three robots polled with the token")
        world.revoke()  # every robot's next poll is refused once; one new token serves them all
        before = world.robot_calls

        async def polled_again() -> bool:
            return world.robot_calls > before + 12

        await wait_until(polled_again, message="polls after the revocation")
    assert len(world.fetches) == 2  # one before, one after the revocation: shared by the three robots
    assert SECRET not in caplog.text


def _webhook_yaml(
    tmp_path: Any, url: str, auth: dict[str, Any] | None = None, headers: dict[str, str] | None = None
) -> str:
    egress: dict[str, Any] = {
        "type": "webhook",
        "url": url,
        "timeout": 1.0,
        "backoff": {"initial": 0.1, "maximum": 0.2},
        "buffer": {"path": f"{tmp_path}/wms.sqlite"},
    }
    if auth is not None:
        egress["auth"] = auth
    if headers is not None:
        egress["headers"] = headers
    doc = {
        "connectors": [{"type": "sim", "fleet": "a", "robots": 1, "rate": 20}],
        "platforms": [{"id": "wms", "read": ["a/*"], "egress": egress}],
    }
    return yaml.safe_dump(doc)


async def test_a_webhook_egress_posts_with_an_oauth2_token_through_a_revocation(world, tmp_path, monkeypatch):
    monkeypatch.setenv("WMS_SECRET", SECRET)
    auth = {
        "type": "oauth2",
        "token_url": f"{world.url}/oauth/token",
        "client_id": "fleet",
        "client_secret": "${WMS_SECRET}",
    }
    async with running_gateway(_webhook_yaml(tmp_path, f"{world.url}/hook", auth)) as gw:
        egress = gw.extensions[0]
        await wait_until(lambda: len(world.batches) >= 3, message="batches posted with the token")
        world.revoke()
        taken = len(world.batches)
        await wait_until(lambda: len(world.batches) >= taken + 3, message="batches after the revocation")
        assert egress.stats()["refused_by_platform"] == 0 and egress.stats()["connected"]
    assert len(world.fetches) == 2 and world.refusals >= 1


async def test_a_platform_refusing_our_credentials_keeps_the_batches_until_it_takes_them(tmp_path, monkeypatch):
    monkeypatch.setenv("WMS_TOKEN", "rotated-token-77")
    with WebhookPlatform(status=401) as platform:
        text = _webhook_yaml(tmp_path, platform.url, headers={"Authorization": "Bearer ${WMS_TOKEN}"})
        async with running_gateway(text) as gw:
            egress = gw.extensions[0]
            await wait_until(lambda: len(egress.buffer) > 20, message="states buffered while the platform says 401")
            assert egress.stats()["connected"] is False and egress.stats()["refused_by_platform"] == 0
            platform.status = 403
            await asyncio.sleep(0.5)
            assert egress.stats()["refused_by_platform"] == 0
            held = len(egress.buffer)
            platform.status = 204  # the credentials fixed at the platform
            await wait_until(lambda: egress.stats()["connected"] and len(egress.buffer) == 0, message="delivered")
            assert len(platform.messages) >= held and egress.stats()["refused_by_platform"] == 0


def test_a_webhooks_token_url_is_a_full_url():
    from fleetmesh.connectors.rest.webhook import WebhookEgressConfig

    with pytest.raises(ValidationError, match="full"):
        WebhookEgressConfig.model_validate(
            {
                "url": "http://127.0.0.1:1/hook",
                "auth": {"type": "oauth2", "token_url": "/t", "client_id": "c", "client_secret": "s"},
            }
        )


async def test_a_key_in_the_query_reaches_the_robot_and_no_log_line(world, monkeypatch, caplog):
    """``path: /status?api_key=${ROBOT_API_KEY}``: the robot gets the key; every failure line shows ``api_key=***``
    (the conftest's secret check fails the test on any record that holds the key)."""
    caplog.set_level(logging.DEBUG)
    key = "qk-7f3e9a1c55"
    monkeypatch.setenv("ROBOT_API_KEY", key)
    world.valid[key] = float("inf")  # the World's robot takes the key as a token
    dead = free_port()
    block = {
        "type": "rest",
        "name": "keyed",
        "fleet": "k",
        "robots": [
            {"id": "up", "base_url": f"{world.url}/robots/1"},
            {"id": "down", "base_url": f"http://127.0.0.1:{dead}"},
        ],
        "backoff": {"initial": 0.1, "maximum": 0.2},
        "offline_after": 1,
        "endpoints": [
            {"path": "/status?v=2&api_key=${ROBOT_API_KEY}", "period": 0.1, "state": {"battery.percent": "battery"}}
        ],
    }
    text = yaml.safe_dump({"gateway": {"id": "key-gw", "log_interval": 0.2}, "connectors": [block]})
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)

        async def up_polled() -> bool:
            s = (await client.states()).get("fleetmesh/robot/k/up/state")
            return s is not None and s.battery is not None and s.battery.percent == 81.5

        await wait_until(up_polled, message="the robot that takes the key")
        await wait_until(lambda: "api_key=***" in caplog.text, message="the dead robot's failures logged")
        world.valid.clear()  # now the key is refused: 401 lines name the URL too
        await wait_until(lambda: "HTTP 401" in caplog.text, message="the refusal logged")
    assert key not in caplog.text
