"""Credentials that are fetched, not configured: OAuth 2.0 client credentials and a robot's login call.

A :class:`TokenAuth` is the ``requests`` auth of a robot's session. Before a request it makes sure it
holds a token that has not expired (fetching one, under a lock, when it has none or when its lifetime
is nearly over), and puts it into the request's header. When a robot answers 401 anyway (a token
revoked early, a robot that restarted), :meth:`TokenAuth.refused` drops that token and the client asks
again once, with a fresh one.

The exchange itself is :class:`~fleetmesh.connectors.rest.client.RobotClient`'s (same TLS, timeouts,
size limit and cut-off as every other request); this module builds the request and reads the answer.
A token is taken only when it can be sent in a header as it is: visible ASCII, no spaces, at most
:data:`MAX_TOKEN` characters (a robot or an identity provider that answers with a line break would
otherwise write headers of its own into every later request).
"""

from __future__ import annotations

import base64
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote, urlencode

import orjson
import requests
from requests.auth import AuthBase

from fleetmesh.connectors.rest.config import LoginAuth, OAuth2Auth
from fleetmesh.connectors.rest.errors import BadResponse
from fleetmesh.gateway.sdk import MappingError, compile_mapping

__all__ = ["MAX_TOKEN", "Token", "TokenAuth", "TokenRequest", "read_token", "token_request"]

MAX_TOKEN = 8192
"""Longest token taken, characters (a JWT with many claims is a few kB)."""
FAILED_FOR = 1.0
"""Seconds a failed fetch answers for the next ones: threads that waited for it fail with its error
instead of each trying again (a token endpoint that hangs would hold every robot's thread in turn)."""
MAX_LIFETIME = 366 * 86400.0
"""Longest lifetime believed, seconds; a longer one is kept this long (a 401 still ends it sooner)."""


@dataclass(frozen=True, slots=True)
class TokenRequest:
    """The request that fetches a token: ``url`` is a full URL or a path below the robot's base URL."""

    method: str
    url: str
    body: bytes
    headers: dict[str, str]


@dataclass(frozen=True, slots=True)
class Token:
    """A token and when to stop using it (``time.monotonic()``; None: until a robot refuses it)."""

    value: str
    renew_at: float | None


def token_request(auth: OAuth2Auth | LoginAuth) -> TokenRequest:
    """The request for a new token under ``auth``."""
    if isinstance(auth, OAuth2Auth):
        form: dict[str, str] = {"grant_type": "client_credentials"}
        if auth.scope:
            form["scope"] = auth.scope
        form.update(auth.params)
        headers = {"Content-Type": "application/x-www-form-urlencoded"}
        secret = auth.client_secret.get_secret_value()
        if auth.client_auth == "basic":
            # RFC 6749 2.3.1: both parts form-encoded before they are joined
            pair = f"{quote(auth.client_id, safe='')}:{quote(secret, safe='')}".encode()
            headers["Authorization"] = "Basic " + base64.b64encode(pair).decode()
        else:
            form["client_id"] = auth.client_id
            form["client_secret"] = secret
        return TokenRequest("POST", auth.token_url, urlencode(form).encode(), headers)
    values = {k: v.get_secret_value() for k, v in auth.body.items()}
    if auth.form:
        return TokenRequest(
            auth.method, auth.url, urlencode(values).encode(), {"Content-Type": "application/x-www-form-urlencoded"}
        )
    body = orjson.dumps(values) if values or auth.method != "GET" else b""
    return TokenRequest(auth.method, auth.url, body, {"Content-Type": "application/json"} if body else {})


def read_token(auth: OAuth2Auth | LoginAuth, doc: Any, where: str) -> tuple[str, float | None]:
    """(token, lifetime in seconds or None) from the decoded answer ``doc`` of ``where``; :class:`BadResponse`
    when it carries no usable token or a lifetime that is not a positive number of seconds."""
    if isinstance(auth, OAuth2Auth):
        if not isinstance(doc, dict):
            raise BadResponse(f"token answer of {where} is not a JSON object")
        kind = doc.get("token_type")
        if not isinstance(kind, str) or kind.lower() != "bearer":
            raise BadResponse(f"token answer of {where}: token_type {_shown(kind)} is not Bearer")
        value, lifetime = doc.get("access_token"), doc.get("expires_in")
        lifetime_name = "expires_in"
    else:
        try:
            fields = compile_mapping({"token": auth.token, **({"ttl": auth.expires_in} if auth.expires_in else {})})(
                doc
            )
        except MappingError as exc:
            raise BadResponse(f"token answer of {where}: {exc}") from None
        value, lifetime = fields.get("token"), fields.get("ttl", auth.lifetime)
        lifetime_name = "its lifetime"
    if not isinstance(value, str) or not value:
        raise BadResponse(f"token answer of {where} carries no token")
    if len(value) > MAX_TOKEN or not value.isascii() or not value.isprintable() or " " in value:
        raise BadResponse(
            f"token answer of {where}: the token is not one header-safe word of at most {MAX_TOKEN} characters"
        )
    return value, _lifetime(lifetime, where, lifetime_name)


def _lifetime(raw: Any, where: str, name: str) -> float | None:
    if raw is None:
        return None
    seconds: float | None = None
    if isinstance(raw, int | float) and not isinstance(raw, bool):
        seconds = float(raw)
    elif isinstance(raw, str) and len(raw) < 32:  # some providers send "3600"
        try:
            seconds = float(raw)
        except ValueError:
            seconds = None
    if seconds is None or not math.isfinite(seconds) or seconds <= 0:
        raise BadResponse(f"token answer of {where}: {name} {_shown(raw)} is not a positive number of seconds")
    return min(seconds, MAX_LIFETIME)


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


class TokenAuth(AuthBase):
    """The ``requests`` auth that sends a fetched token (module docstring).

    ``fetch`` returns a new token and its lifetime (seconds or None); it runs under this object's lock,
    so threads that find no valid token wait for one fetch rather than each making their own.
    ``header`` and ``scheme`` say how the token is sent (``Authorization: Bearer <token>``, or
    ``X-Token: <token>`` with an empty scheme); ``renew_before`` seconds before the end of its lifetime
    (at most half of it) a token is fetched anew.
    """

    def __init__(
        self,
        fetch: Callable[[], tuple[str, float | None]],
        *,
        header: str = "Authorization",
        scheme: str = "Bearer",
        renew_before: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.fetch = fetch
        self.header = header
        self.scheme = scheme
        self.renew_before = renew_before
        self.clock = clock
        self.fetches = 0
        self._token: Token | None = None
        self._failed: tuple[float, Exception] | None = None
        self._lock = threading.Lock()

    def current(self) -> str:
        """A token that has not expired, fetched when there is none (raises what ``fetch`` raises, and
        for :data:`FAILED_FOR` seconds after a failed fetch, that fetch's error)."""
        with self._lock:
            token = self._token
            if token is None or (token.renew_at is not None and self.clock() >= token.renew_at):
                if self._failed is not None and self.clock() - self._failed[0] < FAILED_FOR:
                    raise self._failed[1]
                try:
                    self._token = token = self._fetch()
                except Exception as exc:
                    self._failed = (self.clock(), exc)
                    raise
                self._failed = None
            return token.value

    def _fetch(self) -> Token:
        self._token = None  # a failed fetch leaves no expired token behind
        started = self.clock()
        value, lifetime = self.fetch()
        self.fetches += 1
        renew_at = None if lifetime is None else started + lifetime - min(self.renew_before, lifetime / 2)
        return Token(value, renew_at)

    def header_value(self, token: str) -> str:
        """What the header carries for ``token``."""
        return f"{self.scheme} {token}" if self.scheme else token

    def refused(self, sent: str | None) -> bool:
        """A robot answered 401 to a request whose header carried ``sent``: drop that token if it is the
        one held. True when the request is worth one more try with the token held next (fetched anew when
        it was this one); False when the request carried no token of this auth."""
        if sent is None:
            return False
        with self._lock:
            if self._token is not None and self.header_value(self._token.value) == sent:
                self._token = None
        return True

    def __call__(self, r: requests.PreparedRequest) -> requests.PreparedRequest:
        r.headers[self.header] = self.header_value(self.current())
        return r
