"""One robot's HTTP client: a ``requests.Session`` with its auth, TLS and timeouts.

Every call here blocks; the connector runs them on its own thread pool.
Failures come out as :mod:`fleetmesh.connectors.rest.errors` exceptions whose
messages never carry credentials.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import socket
import ssl
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import orjson
import requests
from requests.adapters import HTTPAdapter
from requests.auth import AuthBase, HTTPBasicAuth
from urllib3 import HTTPConnectionPool, HTTPSConnectionPool, PoolManager, ProxyManager
from urllib3.connection import HTTPConnection, HTTPSConnection

from fleetmesh.connectors.rest.config import (
    Auth,
    BasicAuth,
    BearerAuth,
    HeaderAuth,
    LoginAuth,
    OAuth2Auth,
    Timeouts,
    TlsConfig,
)
from fleetmesh.connectors.rest.errors import (
    AuthenticationError,
    BadEncoding,
    BadResponse,
    BodyTooLarge,
    HttpStatusError,
    RequestError,
    RequestTimeout,
    RobotUnreachable,
    TlsFailure,
    TokenRefused,
)
from fleetmesh.connectors.rest.tokens import TokenAuth, read_token, token_request
from fleetmesh.gateway.sdk import FieldSpec, MappingError, compile_mapping, scrubbed, shown_url

__all__ = ["MAX_WORDS", "Exchange", "HttpReply", "RobotClient", "clip", "decode_json", "describe_body"]

T = TypeVar("T")

USER_AGENT = "fleetmesh-connector-rest/0.1"
MAX_RESPONSE = 8 << 20
"""Default largest answer body read from a robot, bytes."""
MAX_WORDS = 300
"""Most characters of a robot's own words taken into an error, a log line or a command reply."""
_ERROR_KEYS = ("error_human", "message", "error_message", "error", "detail", "description", "reason")


class _QueryMask(logging.Filter):
    """Masks the query values in urllib3's debug line of every request (``"GET /status?api_key=..." 200``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any(isinstance(a, str) and "?" in a for a in record.args):
            record.args = tuple(
                scrubbed(a, "http://x" + a[a.index("?") :]) if isinstance(a, str) and "?" in a else a
                for a in record.args
            )
        return True


logging.getLogger("urllib3.connectionpool").addFilter(_QueryMask())


@dataclass(frozen=True, slots=True)
class HttpReply:
    """A robot's answer."""

    status: int
    body: bytes
    content_type: str
    url: str

    @property
    def ok(self) -> bool:
        """A 2xx status."""
        return 200 <= self.status < 300

    def json(self) -> Any:
        """The body as JSON (None when empty); :class:`BadResponse` when it is not JSON."""
        return decode_json(
            self.body, f"{self.url} answered {self.status} with a body that ({self.content_type or 'no content type'})"
        )


def decode_json(body: bytes, what: str = "the body") -> Any:
    """``body`` as JSON (None when blank). :class:`BadEncoding` when it is not UTF-8, :class:`BadResponse`
    when it is not JSON, which includes NaN, Infinity, numbers past a double and nesting past 1024 levels
    (none of them can become a valid state)."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        if not body.strip():
            return None
        try:
            body.decode("utf-8")
        except UnicodeDecodeError:
            raise BadEncoding(f"{what} is not UTF-8: {_snippet(body)}") from None
        raise BadResponse(f"{what} is not JSON ({exc}): {_snippet(body)}") from None


def _snippet(body: bytes, limit: int = 120) -> str:
    text = re.sub(r"\s+", " ", body[: limit * 2].decode("utf-8", "replace")).strip()
    return text[:limit] + ("..." if len(text) > limit or len(body) > limit * 2 else "")


def describe_body(reply: HttpReply, spec: FieldSpec | None = None) -> str:
    """The robot's own words in an answer: ``spec``'s field, a usual error key, or the text itself; at
    most :data:`MAX_WORDS` characters (they go into logs, errors and command replies)."""
    try:
        doc = decode_json(reply.body)
    except BadResponse:
        doc = None
    if doc is not None and spec is not None:
        try:
            value = compile_mapping({"message": spec})(doc).get("message")
        except MappingError:
            value = None
        if value not in (None, ""):
            return clip(str(value))
    if isinstance(doc, dict):
        for key in _ERROR_KEYS:
            if doc.get(key) not in (None, ""):
                return clip(str(doc[key]))
    if isinstance(doc, str):
        return clip(doc)
    return _snippet(reply.body) if reply.body.strip() else ""


def clip(text: str) -> str:
    """``text`` cut to :data:`MAX_WORDS` characters, with "..." when it was longer."""
    return text if len(text) <= MAX_WORDS else text[:MAX_WORDS] + "..."


class Exchange:
    """One blocking call on a worker thread that another thread can cut short: :meth:`cut` shuts the socket
    the call is using, or is about to use, so a robot that trickles its answer (each byte within the read
    timeout, which holds per read, not per answer) frees the thread at once."""

    __slots__ = ("_cut", "_sock")

    def __init__(self) -> None:
        self._sock: socket.socket | None = None
        self._cut = False

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on this thread, its connections' sockets watched by this exchange."""
        _current.exchange = self
        try:
            return fn(*args)
        finally:
            _current.exchange = None

    def cut(self) -> None:
        """End the call's exchange with its robot now (a call that uses no connection is not stopped)."""
        self._cut = True
        _shut(self._sock)

    def watch(self, sock: socket.socket | None) -> None:
        """``sock`` is the call's socket now (shut at once when the call was cut already)."""
        self._sock = sock
        if self._cut:  # cut() ran before the socket was known, or while it was connecting
            _shut(sock)


_current = threading.local()


def _shut(sock: socket.socket | None) -> None:
    if sock is not None:
        with contextlib.suppress(OSError):
            # the plain socket's shutdown, also under TLS: SSLSocket.shutdown drops its SSL object, which
            # the thread reading it still uses
            socket.socket.shutdown(sock, socket.SHUT_RDWR)


def _watched(conn: HTTPConnection) -> None:
    # the socket, not the connection: http.client lets go of a connection's socket (conn.sock = None)
    # while its response is still read from it
    exchange: Exchange | None = getattr(_current, "exchange", None)
    if exchange is not None:
        exchange.watch(conn.sock)


class _Connection(HTTPConnection):
    def connect(self) -> None:
        super().connect()
        _watched(self)

    def request(self, *args: Any, **kwargs: Any) -> None:
        _watched(self)
        super().request(*args, **kwargs)


class _TlsConnection(_Connection, HTTPSConnection):
    """The same watch over HTTPS (``super()`` in :class:`_Connection` reaches HTTPSConnection's)."""


class _Pool(HTTPConnectionPool):
    ConnectionCls = _Connection


class _TlsPool(HTTPSConnectionPool):
    ConnectionCls = _TlsConnection


class _Adapter(HTTPAdapter):
    """An adapter whose connections an :class:`Exchange` can cut."""

    def init_poolmanager(self, *args: Any, **kwargs: Any) -> None:
        super().init_poolmanager(*args, **kwargs)
        _cuttable(self.poolmanager)

    def proxy_manager_for(self, proxy: str, **proxy_kwargs: Any) -> Any:
        manager = super().proxy_manager_for(proxy, **proxy_kwargs)
        if type(manager) is ProxyManager:  # a SOCKS proxy's pools are its own
            _cuttable(manager)
        return manager


def _cuttable(manager: PoolManager) -> None:
    manager.pool_classes_by_scheme = {"http": _Pool, "https": _TlsPool}


class _HeaderAuth(AuthBase):
    def __init__(self, header: str, value: str):
        self.header = header
        self.value = value

    def __call__(self, r: requests.PreparedRequest) -> requests.PreparedRequest:
        r.headers[self.header] = self.value
        return r


def _requests_auth(auth: Auth | None) -> AuthBase | None:
    if isinstance(auth, BasicAuth):
        return HTTPBasicAuth(auth.username, auth.password.get_secret_value())
    if isinstance(auth, BearerAuth):
        return _HeaderAuth("Authorization", f"Bearer {auth.token.get_secret_value()}")
    if isinstance(auth, HeaderAuth):
        return _HeaderAuth(auth.name, auth.value.get_secret_value())
    return None


def _no_auth(r: requests.PreparedRequest) -> requests.PreparedRequest:
    """The auth of a token request: none (``None`` would mean the session's, the token being fetched)."""
    return r


class RobotClient:
    """Blocking HTTP to one robot, over one keep-alive Session."""

    def __init__(
        self,
        base_url: str,
        *,
        auth: Auth | None = None,
        token_auth: TokenAuth | None = None,
        headers: dict[str, str] | None = None,
        timeouts: Timeouts | None = None,
        tls: TlsConfig | None = None,
        trust_env: bool = False,
        pool_size: int = 4,
        max_response: int = MAX_RESPONSE,
    ):
        self.base_url = base_url.rstrip("/")
        self.timeouts = timeouts or Timeouts()
        tls = tls or TlsConfig()
        session = requests.Session()
        session.trust_env = trust_env
        adapter = _Adapter(pool_connections=1, pool_maxsize=pool_size, max_retries=0)
        session.mount("http://", adapter)
        session.mount("https://", adapter)
        session.headers.update({"Accept": "application/json", "User-Agent": USER_AGENT})
        session.headers.update(headers or {})
        session.auth = token_auth or self._token_auth(auth) or _requests_auth(auth)
        self._extra_headers = list(headers or {})
        session.verify = str(tls.ca_file) if tls.ca_file and tls.verify else tls.verify
        if tls.client_cert is not None:
            session.cert = (str(tls.client_cert), str(tls.client_key)) if tls.client_key else str(tls.client_cert)
        self.session = session
        self.max_response = max_response
        self._timeout = (self.timeouts.connect, self.timeouts.read)

    def _token_auth(self, auth: Auth | None) -> TokenAuth | None:
        if not isinstance(auth, OAuth2Auth | LoginAuth):
            return None
        return TokenAuth(
            lambda: self.fetch_token(auth), header=auth.header, scheme=auth.scheme, renew_before=auth.renew_before
        )

    def fetch_token(self, auth: OAuth2Auth | LoginAuth) -> tuple[str, float | None]:
        """A new token under ``auth`` and its lifetime (seconds, or None when the answer does not say).

        Raises :class:`TokenRefused` on a non-2xx answer, :class:`BadResponse` on one without a usable
        token and :class:`RequestError` when there is no answer. The connector's own ``headers`` are not
        sent: they are for the robots, and a token endpoint may be another party's."""
        req = token_request(auth)
        url = self.url(req.url)
        shown = shown_url(url)
        headers: dict[str, str | None] = {name: None for name in self._extra_headers}
        headers.update(req.headers)
        kwargs: dict[str, Any] = {
            "timeout": self._timeout,
            "allow_redirects": False,
            "stream": True,
            "headers": headers,
            "auth": _no_auth,
        }
        if req.body:
            kwargs["data"] = req.body
        reply, _ = self._send(req.method, url, shown, kwargs)
        if not reply.ok:
            raise TokenRefused(reply.status, _token_words(reply), shown)
        return read_token(auth, reply.json(), shown)

    def url(self, path: str) -> str:
        """``path`` below the base URL (a full URL is used as is)."""
        if path.startswith(("http://", "https://")):
            return path
        return self.base_url + (path if path.startswith("/") else "/" + path)

    def request(self, method: str, path: str, body: Any = None) -> HttpReply:
        """One exchange; raises :class:`RequestError` subclasses when there is no answer at all."""
        url = self.url(path)
        shown = shown_url(url)
        kwargs: dict[str, Any] = {"timeout": self._timeout, "allow_redirects": False, "stream": True}
        if isinstance(body, str | bytes):
            kwargs["data"] = body
        elif body is not None:
            kwargs["data"] = json.dumps(body, separators=(",", ":")).encode()
            kwargs["headers"] = {"Content-Type": "application/json"}
        reply, sent = self._send(method, url, shown, kwargs)
        auth = self.session.auth
        if reply.status == 401 and isinstance(auth, TokenAuth) and auth.refused(sent):
            reply, _ = self._send(method, url, shown, kwargs)  # once, with a fresh token
        return reply

    def _send(self, method: str, url: str, shown: str, kwargs: dict[str, Any]) -> tuple[HttpReply, str | None]:
        """One exchange, and the value of the token header it carried (None without a fetched token)."""
        try:
            r = self.session.request(method, url, **kwargs)
            try:
                content = self._read(r, f"{method} {shown}")
            finally:
                r.close()
        except requests.exceptions.ConnectTimeout:
            raise RequestTimeout(f"{method} {shown}: no connection within {self.timeouts.connect} s") from None
        except requests.exceptions.ReadTimeout:
            raise RequestTimeout(f"{method} {shown}: no answer within {self.timeouts.read} s") from None
        except requests.exceptions.SSLError as exc:
            raise TlsFailure(f"{method} {shown}: TLS failed: {scrubbed(_reason(exc), url)}") from None
        except requests.exceptions.ConnectionError as exc:
            raise RobotUnreachable(f"{method} {shown}: {scrubbed(_reason(exc), url)}") from None
        except requests.RequestException as exc:
            raise RequestError(f"{method} {shown}: {type(exc).__name__}: {scrubbed(_reason(exc), url)}") from None
        except RequestError:
            raise
        except Exception as exc:  # a library's surprise is this robot's failed request, never the connector's
            raise RequestError(f"{method} {shown}: unexpected {type(exc).__name__}") from None
        auth = self.session.auth
        sent = r.request.headers.get(auth.header) if isinstance(auth, TokenAuth) else None
        return HttpReply(r.status_code, content, r.headers.get("Content-Type", ""), shown), sent

    def _read(self, r: requests.Response, what: str) -> bytes:
        """The answer's body, at most ``max_response`` bytes (:class:`BodyTooLarge` past it)."""
        limit = self.max_response
        declared = r.headers.get("Content-Length", "")
        if declared.isdigit() and int(declared) > limit:
            raise BodyTooLarge(f"{what}: the answer of {int(declared)} bytes is over the {limit}-byte limit")
        chunks: list[bytes] = []
        size = 0
        for chunk in r.iter_content(65536):
            size += len(chunk)
            if size > limit:
                raise BodyTooLarge(f"{what}: the answer is over the {limit}-byte limit")
            chunks.append(chunk)
        return b"".join(chunks)

    def fetch_json(self, method: str, path: str, body: Any = None) -> Any:
        """The decoded JSON of a 2xx answer; non-2xx raise :class:`HttpStatusError`, bad bodies :class:`BadResponse`."""
        reply = self.request(method, path, body)
        check_status(reply)
        return reply.json()

    def close(self) -> None:
        """Close the Session's connections."""
        self.session.close()


def check_status(reply: HttpReply) -> None:
    """Raise :class:`AuthenticationError` (401/403) or :class:`HttpStatusError` unless ``reply`` is 2xx."""
    if reply.ok:
        return
    if reply.status in (401, 403):
        raise AuthenticationError(reply.status, describe_body(reply), reply.url)
    raise HttpStatusError(reply.status, describe_body(reply), reply.url)


def _token_words(reply: HttpReply) -> str:
    """A token endpoint's refusal in its words: OAuth's ``error: error_description`` (RFC 6749, 5.2)."""
    try:
        doc = decode_json(reply.body)
    except BadResponse:
        doc = None
    if isinstance(doc, dict) and isinstance(doc.get("error"), str) and isinstance(doc.get("error_description"), str):
        return clip(f"{doc['error']}: {doc['error_description']}")
    return describe_body(reply)


def _reason(exc: BaseException) -> str:
    """The innermost useful reason of a requests/urllib3 exception, without the URL noise."""
    text = str(exc.args[0] if exc.args else exc)
    inner = exc
    for _ in range(16):  # urllib3 nests reasons a few levels deep; never loop on a cycle
        nxt = getattr(inner, "reason", None)
        if not isinstance(nxt, BaseException):  # ssl.SSLError.reason is a string
            nxt = inner.__context__
        if nxt is None or nxt is inner:
            break
        inner = nxt
    if isinstance(inner, ssl.SSLCertVerificationError) and inner.verify_message:
        return f"certificate verify failed: {inner.verify_message}"
    if isinstance(inner, OSError) and inner.strerror:
        return str(inner.strerror)
    m = re.search(r"\[Errno -?\d+\] ([^')\]]+)", text)
    if m:
        return m.group(1)
    if "Connection aborted" in text or "RemoteDisconnected" in text:
        return "connection closed without an answer"
    return text[:200]
