"""The ``webhook`` egress: a platform's robots POSTed to its HTTP endpoint, its commands taken on ours.

Out: every ``buffer.batch`` buffered messages (or fewer, as they come) are one
``POST <url>`` with the JSON body::

    {"platform": "wms", "gateway": "site-a",
     "messages": [{"key": "fleetmesh/robot/mir/mir-1/state", "data": {...RobotState...}}, ...]}

A 2xx answer delivers the batch. A connection error, a timeout, a 408, 429
or 5xx leaves it buffered and retried with backoff, in order; so does a 401
or 403 (the platform refusing our credentials, not the content: a rotated
token must not cost the data sent until it is fixed). Any other 4xx is the
platform refusing the content: the batch is counted (``refused_by_platform``),
logged and skipped, so one bad message cannot block the feed forever.

With ``auth`` (OAuth 2.0 client credentials), the token is fetched before the
first POST, renewed before it ends, and replaced once when the platform
answers 401 (the POST is sent again once); see the REST connector's
:mod:`~fleetmesh.connectors.rest.tokens`.

``connected`` (in the gateway's stats) is true only while POSTs get answers:
it starts false, and after a failed POST the egress probes the platform with
an empty batch (``"messages": []``) under the backoff until it answers, then
delivers what was buffered meanwhile. The POSTs run on a thread of the
egress's own, never on the event loop's default executor.

In (``listen:``, optional): ``POST /commands`` with a Command (the bus's JSON)
answers with its CommandReply (200), after the gateway's command path with the
platform as issuer. When the platform has a ``token_env``, the request must
carry ``Authorization: Bearer <secret>`` (the scheme in any case, RFC 7235; 401 otherwise). The endpoint is the
gateway's HTTP server (:mod:`fleetmesh.gateway.infra.http`), bounded by ``limits``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
from typing import Any, Literal

import requests
from pydantic import BaseModel, Field, SecretStr, field_validator

from fleetmesh.connectors.rest.client import RobotClient
from fleetmesh.connectors.rest.config import OAuth2Auth, Timeouts, TlsConfig
from fleetmesh.connectors.rest.errors import RestError
from fleetmesh.connectors.rest.link import HttpPool
from fleetmesh.connectors.rest.tokens import TokenAuth
from fleetmesh.gateway.sdk import (
    Backoff,
    Egress,
    EgressConfig,
    EgressContext,
    EgressUnavailable,
    HttpLimits,
    HttpServer,
    PlatformConfig,
    Request,
    Response,
    ServerTls,
    scrubbed,
    shown_url,
)

__all__ = ["WebhookEgress", "WebhookEgressConfig"]

_RETRY = {401, 403, 408, 429}


class WebhookEgressConfig(EgressConfig):
    """A platform reached by HTTP POSTs."""

    type: Literal["webhook"] = "webhook"
    url: str = Field(..., description="Where batches are POSTed (http:// or https://).")
    headers: dict[str, SecretStr] = Field(
        default_factory=dict, description="Extra request headers, e.g. Authorization (use ${ENV})."
    )
    auth: OAuth2Auth | None = Field(
        None, description="OAuth 2.0 client credentials: a token from token_url (a full URL), sent as Bearer."
    )
    timeout: float = Field(5.0, gt=0, description="Seconds per POST.")
    verify: bool | str = Field(True, description="TLS verification: true, false, or a CA bundle path.")
    listen: str | None = Field(None, description="host:port of the command endpoint (POST /commands); none = out only.")
    max_body: int = Field(1_048_576, ge=1024, description="Largest accepted command body, bytes.")
    limits: HttpLimits = Field(default_factory=HttpLimits, description="Bounds of the command endpoint.")
    listen_tls: ServerTls | None = Field(
        None,
        description="Serve the command endpoint over HTTPS (certificate, key; client_ca: the platform presents one).",
    )

    @field_validator("url")
    @classmethod
    def _url(cls, value: str) -> str:
        if not value.startswith(("http://", "https://")):
            raise ValueError(f"bad webhook URL {value!r}: expected http:// or https://")
        return value

    @field_validator("auth")
    @classmethod
    def _token_url(cls, value: OAuth2Auth | None) -> OAuth2Auth | None:
        if value is not None and not value.token_url.startswith(("http://", "https://")):
            raise ValueError(f"token_url {value.token_url!r} must be a full http(s):// URL here")
        return value

    @field_validator("listen")
    @classmethod
    def _listen(cls, value: str | None) -> str | None:
        if value is not None:
            host, sep, port = value.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
                raise ValueError(f"bad listen address {value!r}: expected host:port, e.g. 127.0.0.1:8088")
        return value


class WebhookEgress(Egress[WebhookEgressConfig]):
    """POSTs batches to the platform; serves ``POST /commands`` when ``listen`` is set."""

    type_name = "webhook"
    Config = WebhookEgressConfig

    def __init__(self, platform: PlatformConfig, config: WebhookEgressConfig, context: EgressContext):
        super().__init__(platform, config, context)
        self.session = requests.Session()
        self.session.headers.update({k: v.get_secret_value() for k, v in config.headers.items()})
        self.session.headers["Content-Type"] = "application/json"
        self.tokens: TokenAuth | None = None
        if config.auth is not None:
            # the token is a RobotClient's (one fetch, renewal and refusal for robots and platforms alike);
            # its session makes only the token requests, the POSTs stay on this one
            fetcher = RobotClient(
                config.url,
                auth=config.auth,
                timeouts=Timeouts(connect=config.timeout, read=config.timeout),
                tls=TlsConfig(verify=config.verify is not False),
            )
            fetcher.session.verify = config.verify
            assert isinstance(fetcher.session.auth, TokenAuth)
            self.tokens = self.session.auth = fetcher.session.auth
            self._fetcher = fetcher
        self.pool = HttpPool(1, f"webhook-{platform.id}")
        self.refused_by_platform = 0
        self.server: HttpServer | None = None
        self.port: int | None = None
        self._down = asyncio.Event()
        self._down.set()  # unknown until the platform answers once

    def encode(self, key: str, model: BaseModel) -> list[tuple[str, bytes]]:
        return [(key, model.__pydantic_serializer__.to_json(model, exclude_none=True))]

    async def open(self) -> None:
        if self.config.listen:
            host, _, port = self.config.listen.rpartition(":")
            self.server = HttpServer(
                self._handle,
                host=host,
                port=int(port),
                limits=self.config.limits,
                max_body=self.config.max_body,
                name=f"webhook {self.platform.id}",
                log=self.log,
                ssl=self.config.listen_tls.context() if self.config.listen_tls else None,
                log_interval=self.context.ratelog.interval,
                browsers=False,  # the platform's client sends commands; a web page must not (security.md, 23)
            )
            self.port = await self.server.start()
            scheme = "https" if self.config.listen_tls else "http"
            self.log.info("platform %s commands on %s://%s:%d/commands", self.platform.id, scheme, host, self.port)
        self.spawn(self._probe(), "probe")

    async def deliver(self, items: list[tuple[str, bytes]]) -> None:
        try:
            resp = await self._post(items)
        except EgressUnavailable as exc:
            self.up(False, str(exc))
            self._down.set()
            raise
        if resp.status_code >= 300:
            self.refused_by_platform += len(items)
            self.context.ratelog.warning(
                "refused",
                "platform %s refused %d messages: HTTP %d %s",
                self.platform.id,
                len(items),
                resp.status_code,
                resp.text[:200],
            )

    async def _post(self, items: list[tuple[str, bytes]]) -> requests.Response:
        """One POST of ``items`` (none: a probe); EgressUnavailable when the platform gave no usable answer."""
        body = b"".join(
            [
                b'{"platform":',
                json.dumps(self.platform.id).encode(),
                b',"gateway":',
                json.dumps(self.context.gateway_id).encode(),
                b',"messages":[',
                b",".join(b'{"key":' + json.dumps(k).encode() + b',"data":' + p + b"}" for k, p in items),
                b"]}",
            ]
        )
        cfg = self.config
        try:
            # a token fetch runs inside the POST, so the bound covers it too
            resp = await self.pool.run(lambda: self._send(body), timeout=4 * cfg.timeout + 1)
        except requests.RequestException as exc:
            raise EgressUnavailable(
                f"POST {shown_url(cfg.url)}: {type(exc).__name__}: {scrubbed(str(exc), cfg.url)}"
            ) from exc
        except RestError as exc:  # the pool's timeout, or no token
            raise EgressUnavailable(f"POST {shown_url(cfg.url)}: {scrubbed(str(exc), cfg.url)}") from exc
        if resp.status_code >= 500 or resp.status_code in _RETRY:
            why = " (our credentials refused)" if resp.status_code in (401, 403) else ""
            raise EgressUnavailable(f"POST {shown_url(cfg.url)}: HTTP {resp.status_code}{why}")
        return resp

    def _send(self, body: bytes) -> requests.Response:
        """The POST, sent once more with a fresh token when the platform refused the one it carried."""
        cfg = self.config
        resp = self.session.post(cfg.url, data=body, timeout=cfg.timeout, verify=cfg.verify)
        tokens = self.tokens
        if resp.status_code == 401 and tokens is not None and tokens.refused(resp.request.headers.get(tokens.header)):
            resp.close()
            resp = self.session.post(cfg.url, data=body, timeout=cfg.timeout, verify=cfg.verify)
        return resp

    async def _probe(self) -> None:
        """While the platform is down (or not yet heard from): an empty batch under the backoff until it answers."""
        backoff = Backoff(self.config.backoff)
        while True:
            await self._down.wait()
            try:
                await self._post([])
            except EgressUnavailable as exc:
                self.up(False, str(exc))
                self.context.ratelog.warning(
                    "probe", "platform %s unreachable (%d buffered): %s", self.platform.id, len(self.buffer), exc
                )
                await backoff.wait()
                continue
            backoff.reset()
            self._down.clear()
            self.up(True, f"posting to {shown_url(self.config.url)}")

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "refused_by_platform": self.refused_by_platform}

    async def close_transport(self) -> None:
        if self.server is not None:
            await self.server.close()
            self.server = None
        self.pool.close()
        self.session.close()
        if self.tokens is not None:
            self._fetcher.close()

    # ------------------------------------------------------------------ commands in

    async def _handle(self, req: Request) -> Response:
        if req.path.rstrip("/") != "/commands":
            return Response.error(404, "POST commands to /commands")
        if req.method != "POST":
            return Response.error(405, "use POST")
        if self.platform.token_env:
            secret = self.platform.secret()
            given = req.credentials("Bearer")
            if secret is None or given is None or not hmac.compare_digest(given, secret.encode()):
                self.context.ratelog.warning(
                    "auth", "refused a command for %s: bad or missing bearer token", self.platform.id
                )
                return Response.error(401, "bad or missing bearer token")
        result = await self.context.command(req.body)
        return Response.json(200, result.model_dump(mode="json", exclude_none=True))
