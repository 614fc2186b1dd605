"""The ``type: rest`` config block.

::

    - type: rest
      fleet: mir
      base_url: "http://127.0.0.1:8081/robots/${n}"      # a template over each robot's variables
      robots: {count: 50, id: "mir-${n}"}                # or a list: [mir-1, {id: mir-2, base_url: ...}]
      auth: {type: basic, username: admin, password: "${MIR_PASSWORD}"}
      endpoints:
        - path: /api/v2.0.0/status
          period: 0.5
          state: {battery.percent: battery_percentage, ...}
      commands:
        pause: {method: PUT, path: /api/v2.0.0/status, body: {state_id: 4}}

Templates (``base_url``, paths, bodies, robot ids) are the shared
:class:`~fleetmesh.gateway.lang.mapping.Template`: lower-case ``${name}`` reads a
variable, while upper-case ``${NAME}`` is the environment, substituted when the
file loads. Each robot's variables are ``robot_id``, ``fleet``, ``n`` (its
1-based number) and its own ``vars``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    SecretStr,
    field_validator,
    model_validator,
)

from fleetmesh.connectors.rest.maps import RestMapConfig
from fleetmesh.gateway.sdk import (
    ConfigFile,
    ConnectorConfig,
    FieldSpec,
    HttpLimits,
    MappingError,
    PathTemplate,
    ServerTls,
    StateMapping,
    TelemetrySpec,
    Template,
    keys,
)

__all__ = [
    "Auth",
    "BasicAuth",
    "BearerAuth",
    "CommandConfig",
    "EndpointConfig",
    "HeaderAuth",
    "LoginAuth",
    "OAuth2Auth",
    "PushConfig",
    "RestConfig",
    "RobotEntry",
    "RobotRange",
    "RobotTarget",
    "StaticAuth",
    "Timeouts",
    "TlsConfig",
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


# --------------------------------------------------------------------------- auth


class BasicAuth(_Strict):
    """HTTP basic authentication."""

    type: Literal["basic"] = "basic"
    username: str = Field(..., description="User name.")
    password: SecretStr = Field(..., description="Password; give it as ${ENV_VAR}.")


class BearerAuth(_Strict):
    """``Authorization: Bearer <token>``."""

    type: Literal["bearer"] = "bearer"
    token: SecretStr = Field(..., description="The token; give it as ${ENV_VAR}.")


class HeaderAuth(_Strict):
    """A custom header carrying a key, e.g. ``X-Api-Key``."""

    type: Literal["header"] = "header"
    name: str = Field(..., pattern=r"^[A-Za-z0-9!#$%&'*+.^_`|~-]+$", description="Header name.")
    value: SecretStr = Field(..., description="Header value; give it as ${ENV_VAR}.")


class OAuth2Auth(_Strict):
    """OAuth 2.0 client credentials (RFC 6749, section 4.4): an access token from ``token_url``, sent as
    ``Authorization: Bearer``. It is fetched before the first request, again shortly before it expires
    (its ``expires_in``), and once more when a robot answers 401 (a token revoked early)."""

    header: ClassVar[str] = "Authorization"
    """How the token is sent (fixed here; a ``login`` sets its own)."""
    scheme: ClassVar[str] = "Bearer"

    type: Literal["oauth2"] = "oauth2"
    token_url: str = Field(
        ..., min_length=1, description="The token endpoint: a full URL, or a path below each robot's base URL."
    )
    client_id: str = Field(..., min_length=1, description="Client id.")
    client_secret: SecretStr = Field(..., description="Client secret; give it as ${ENV_VAR}.")
    scope: str | None = Field(None, description="Scopes asked for, space-separated.")
    params: dict[str, str] = Field(
        default_factory=dict, description="More form fields of the token request (e.g. audience)."
    )
    client_auth: Literal["basic", "body"] = Field(
        "basic", description="How the client authenticates: HTTP basic (the standard's default), or in the form."
    )
    renew_before: float = Field(
        30.0, ge=0, le=3600, description="Seconds before a token's end at which a new one is fetched."
    )

    @field_validator("token_url")
    @classmethod
    def _token_url(cls, value: str) -> str:
        return _url_or_path(value)

    @field_validator("params")
    @classmethod
    def _own_fields(cls, value: dict[str, str]) -> dict[str, str]:
        taken = {"grant_type", "scope", "client_id", "client_secret"} & set(value)
        if taken:
            raise ValueError(f"params may not set {sorted(taken)[0]!r}: it has its own setting")
        return value


class LoginAuth(_Strict):
    """A token from a login call (a robot's own ``/login``, or a fleet server's): ``method url`` with
    ``body``, the token read from the JSON answer at ``token``, sent in ``header`` after ``scheme``.
    A new login happens when the token's lifetime ends (``expires_in`` in the answer, or ``lifetime``)
    and once when a robot answers 401."""

    type: Literal["login"] = "login"
    url: str = Field(..., min_length=1, description="The login call: a path below each robot's base URL, or a URL.")
    method: Literal["POST", "PUT", "GET"] = Field("POST", description="Its HTTP method.")
    body: dict[str, SecretStr] = Field(
        default_factory=dict, description="Its body fields (JSON, or a form), e.g. username and password as ${ENV}."
    )
    form: bool = Field(False, description="Send the body as a form (application/x-www-form-urlencoded).")
    token: FieldSpec = Field(
        default_factory=lambda: FieldSpec(path="token"), description="Where the answer has the token."
    )
    expires_in: FieldSpec | None = Field(
        None, description="Where the answer has the token's lifetime, seconds (or with a unit)."
    )
    lifetime: float | None = Field(
        None, gt=0, description="Seconds a token lives when the answer does not say (default: until refused)."
    )
    header: str = Field(
        "Authorization", pattern=r"^[A-Za-z0-9!#$%&'*+.^_`|~-]+$", description="The header that carries the token."
    )
    scheme: str = Field(
        "Bearer", pattern=r"^[A-Za-z0-9!#$%&'*+.^_`|~-]*$", description="Written before the token ('' for none)."
    )
    renew_before: float = Field(
        30.0, ge=0, le=3600, description="Seconds before a token's end at which a new login happens."
    )

    @field_validator("url")
    @classmethod
    def _login_url(cls, value: str) -> str:
        return _url_or_path(value)


def _url_or_path(value: str) -> str:
    if "://" in value and not value.startswith(("http://", "https://")):
        raise ValueError(f"{value!r} is neither an http(s):// URL nor a path")
    if any(c.isspace() or not c.isprintable() for c in value):
        raise ValueError("a URL has no spaces or control characters")
    return value


StaticAuth = Annotated[BasicAuth | BearerAuth | HeaderAuth, Field(discriminator="type")]
"""Credentials given in full in the config (what a pushing robot must present is one of these)."""

Auth = Annotated[BasicAuth | BearerAuth | HeaderAuth | OAuth2Auth | LoginAuth, Field(discriminator="type")]
"""One of the authentication schemes, chosen by ``type``."""


# --------------------------------------------------------------------------- transport


class Timeouts(_Strict):
    """Seconds to wait for a robot."""

    connect: float = Field(2.0, gt=0, description="To open a connection.")
    read: float = Field(5.0, gt=0, description="Between bytes of an answer.")
    total: float | None = Field(None, gt=0, description="For a whole exchange (default connect + read + 1).")

    @property
    def overall(self) -> float:
        """The deadline of one whole exchange."""
        return self.total if self.total is not None else self.connect + self.read + 1.0


class TlsConfig(_Strict):
    """TLS for https:// robots."""

    verify: bool = Field(True, description="Check the robot's certificate (turning it off is for labs only).")
    ca_file: ConfigFile | None = Field(None, description="CA bundle (PEM) that signs the robots' certificates.")
    client_cert: ConfigFile | None = Field(None, description="Client certificate (PEM), for mutual TLS.")
    client_key: ConfigFile | None = Field(None, description="Client key (PEM), when not inside client_cert.")

    @model_validator(mode="after")
    def _key_needs_cert(self) -> TlsConfig:
        if self.client_key is not None and self.client_cert is None:
            raise ValueError("client_key needs client_cert")
        return self


# --------------------------------------------------------------------------- polling and commands

HttpMethod = Literal["GET", "POST", "PUT", "PATCH", "DELETE"]


class EndpointConfig(_Strict):
    """One resource polled periodically and mapped into the state and/or telemetry."""

    name: str | None = Field(None, description="Name in logs (default: the path).")
    path: Template = Field(..., description="Path below the robot's base_url (a template), or a full URL.")
    method: Literal["GET", "POST"] = Field("GET", description="HTTP method of the poll.")
    body: Template | None = Field(None, description="JSON body of a POST poll (a template).")
    period: float = Field(1.0, gt=0, le=86400, description="Seconds between polls.")
    state: StateMapping | None = Field(None, description="Mapping into RobotState (merged with the other endpoints').")
    telemetry: TelemetrySpec = Field(default_factory=dict, description="Telemetry streams: name -> reading -> spec.")
    replace: bool = Field(False, description="Drop the fields the other sources mapped when this one is read.")

    @model_validator(mode="after")
    def _maps_something(self) -> EndpointConfig:
        if self.state is None and not self.telemetry:
            raise ValueError("an endpoint needs 'state' or 'telemetry' (or both)")
        return self

    @property
    def label(self) -> str:
        """How logs name this endpoint."""
        return self.name or str(self.path.source)


class CommandConfig(_Strict):
    """How one action becomes an HTTP request, and how the answer becomes a reply."""

    method: HttpMethod = Field("POST", description="HTTP method.")
    path: PathTemplate = Field(
        ...,
        description="Path below base_url (a template over the command's fields; each value filled in is "
        "percent-encoded as one path segment).",
    )
    body: Template | None = Field(None, description="JSON body (a template); none for no body.")
    success: list[int] = Field(
        default_factory=lambda: [200, 201, 202, 204], description="Status codes that mean the robot took the command."
    )
    outcome: Literal["accepted", "succeeded"] = Field(
        "succeeded", description="What a success means: done ('succeeded') or queued ('accepted')."
    )
    message: FieldSpec | None = Field(None, description="Where the success reply's JSON has the message.")
    error_message: FieldSpec | None = Field(
        None,
        description="Where a refusal's JSON has the robot's message (default: error_human, message, error, detail).",
    )

    @field_validator("success")
    @classmethod
    def _codes(cls, value: list[int]) -> list[int]:
        if not value or any(not 100 <= c <= 599 for c in value):
            raise ValueError("give at least one status code, each 100-599")
        return value


# --------------------------------------------------------------------------- robots


class RobotEntry(_Strict):
    """One robot in a ``robots`` list (a plain string is the id alone)."""

    id: str = Field(..., description="Robot id (a template over n and vars).")
    base_url: str | None = Field(None, description="This robot's base URL (a template; default the connector's).")
    vars: dict[str, Any] = Field(default_factory=dict, description="Template variables of this robot.")
    auth: Auth | None = Field(None, description="Credentials of this robot (default the connector's).")


class RobotRange(_Strict):
    """``count`` robots numbered from ``start``, all from one template."""

    count: int = Field(..., ge=1, le=100_000, description="How many robots.")
    start: int = Field(1, description="Number (n) of the first robot.")
    id: str = Field("robot-${n}", description="Robot id template, e.g. mir-${n}.")
    vars: dict[str, Any] = Field(default_factory=dict, description="Template variables shared by all.")


@dataclass
class RobotTarget:
    """One robot resolved from the config: id, base URL, variables, credentials."""

    id: str
    n: int
    base_url: str | None
    vars: dict[str, Any] = field(default_factory=dict)
    auth: BasicAuth | BearerAuth | HeaderAuth | OAuth2Auth | LoginAuth | None = None


# --------------------------------------------------------------------------- push


class PushConfig(_Strict):
    """An HTTP endpoint in the gateway that robots POST their state to."""

    host: str = Field("127.0.0.1", description="Bind address (0.0.0.0 to accept robots on the network).")
    port: int = Field(8090, ge=0, le=65535, description="Port (0 picks a free one).")
    path: str = Field(
        "/push", pattern=r"^/[^?#]*$", description="POST <path>/<robot_id>, or <path> with the id in the body."
    )
    robot_id: FieldSpec | None = Field(None, description="Where the body carries the robot id (default: the path).")
    state: StateMapping | None = Field(None, description="Mapping of a pushed document into RobotState.")
    telemetry: TelemetrySpec = Field(default_factory=dict, description="Telemetry streams of a pushed document.")
    auth: StaticAuth | None = Field(None, description="Credentials a pushing robot must present.")
    accept_unknown: bool = Field(False, description="Accept robots that are not in 'robots'.")
    stale_after: float = Field(
        10.0, gt=0, description="Seconds without a push that count as one failure (push-only robots)."
    )
    max_body: int = Field(1 << 20, ge=1024, description="Largest body accepted, bytes.")
    limits: HttpLimits = Field(
        default_factory=HttpLimits, description="Connections, head size and times (slow or idle clients are cut off)."
    )
    tls: ServerTls | None = Field(
        None, description="Serve HTTPS (certificate, key; client_ca: robots present certificates)."
    )

    @model_validator(mode="after")
    def _maps_something(self) -> PushConfig:
        if self.state is None and not self.telemetry:
            raise ValueError("push needs 'state' or 'telemetry' (or both)")
        return self


# --------------------------------------------------------------------------- the block


class RestConfig(ConnectorConfig):
    """Robots with an HTTP/JSON API: polled endpoints, commands as requests, optional push endpoint."""

    type: Literal["rest"] = "rest"
    base_url: str | None = Field(None, description="Base URL of every robot (a template over its variables).")
    robots: list[str | RobotEntry] | RobotRange = Field(
        default_factory=list, description="The robots: a list or a range."
    )
    auth: Auth | None = Field(None, description="Credentials sent to every robot.")
    headers: dict[str, str] = Field(default_factory=dict, description="Extra headers sent with every request.")
    timeouts: Timeouts = Field(default_factory=Timeouts, description="Connect, read and total timeouts.")
    tls: TlsConfig = Field(default_factory=TlsConfig, description="Certificate checks for https:// robots.")
    trust_env: bool = Field(False, description="Use proxies, netrc and CA settings from the environment.")
    workers: int | None = Field(None, ge=1, le=512, description="Threads doing HTTP (default: sized for the robots).")
    max_response: int = Field(
        8 << 20, ge=1024, description="Largest answer body read from a robot, bytes (past it: rejected as too_large)."
    )
    endpoints: list[EndpointConfig] = Field(default_factory=list, description="What to poll, each with its period.")
    commands: dict[str, CommandConfig] = Field(default_factory=dict, description="Action name -> request.")
    push: PushConfig | None = Field(None, description="Accept pushed states on an HTTP endpoint.")
    map: RestMapConfig | None = Field(None, description="Where the robots serve their own maps, fetched on change.")

    _targets: list[RobotTarget] = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _resolve(self) -> RestConfig:
        self._targets = resolve_robots(self)
        if not self._targets and not (self.push and self.push.accept_unknown):
            raise ValueError("no robots: list them in 'robots' (or accept pushes from any with push.accept_unknown)")
        if self.endpoints or self.commands or self.map is not None:
            missing = [t.id for t in self._targets if t.base_url is None]
            if missing:
                raise ValueError(f"robot {missing[0]!r} has no base_url: set base_url on the connector or the robot")
        for i, ep in enumerate(self.endpoints):
            for t in self._targets[:1] if isinstance(self.robots, RobotRange) else self._targets:
                try:
                    ep.path.render(t.vars)
                    if ep.body is not None:
                        ep.body.render(t.vars)
                except MappingError as exc:
                    raise ValueError(f"endpoints[{i}] for robot {t.id!r}: {exc}") from None
        if not self.endpoints and self.push is None:
            raise ValueError("nothing to read: give 'endpoints' to poll, or 'push'")
        if self.map is not None:
            self.map.endpoint_index([e.label for e in self.endpoints], [str(e.path.source) for e in self.endpoints])
        return self

    @property
    def targets(self) -> list[RobotTarget]:
        """The configured robots, resolved."""
        return self._targets


def _render(text: str, variables: dict[str, Any], what: str) -> str:
    try:
        return str(Template(text).render(variables))
    except (MappingError, ValueError) as exc:
        raise ValueError(f"{what} {text!r}: {exc}") from None


def resolve_robots(cfg: RestConfig) -> list[RobotTarget]:
    """Expand ``robots`` into targets, rendering ids and base URLs; ValueError on a clash or a bad template."""
    entries: list[tuple[int, str, str | None, dict[str, Any], Any]] = []
    if isinstance(cfg.robots, RobotRange):
        r = cfg.robots
        entries = [(n, r.id, None, dict(r.vars), None) for n in range(r.start, r.start + r.count)]
    else:
        for i, item in enumerate(cfg.robots, start=1):
            if isinstance(item, str):
                entries.append((i, item, None, {}, None))
            else:
                entries.append((i, item.id, item.base_url, dict(item.vars), item.auth))
    out: list[RobotTarget] = []
    seen: set[str] = set()
    for n, id_text, url_text, extra, auth in entries:
        variables: dict[str, Any] = {"n": n, "fleet": cfg.fleet, **extra}
        robot_id = _render(id_text, variables, "robot id")
        try:
            keys.check_segment(robot_id, "robot id")
        except ValueError as exc:
            raise ValueError(str(exc)) from None
        if robot_id in seen:
            raise ValueError(f"robot id {robot_id!r} appears twice")
        seen.add(robot_id)
        variables["robot_id"] = robot_id
        url_source = url_text if url_text is not None else cfg.base_url
        base_url = _render(url_source, variables, "base_url").rstrip("/") if url_source else None
        if base_url is not None and not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url of {robot_id!r} must start with http:// or https:// (got {base_url!r})")
        out.append(RobotTarget(robot_id, n, base_url, variables, auth or cfg.auth))
    return out
