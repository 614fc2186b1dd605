"""The config models: what every block of a gateway config file may say, apart from reading the file.

A leaf module: it imports pydantic, zenoh (to check robot selectors), :mod:`fleetmesh.schemas` and the
leaf helpers (:mod:`~fleetmesh.gateway.keys`, :mod:`~fleetmesh.gateway.backoff`,
:mod:`~fleetmesh.gateway.limits`, :mod:`~fleetmesh.gateway.tls`), never the loader
(:mod:`~fleetmesh.gateway.config`, :mod:`~fleetmesh.gateway.yamlsource`), the plugin host or the runtime,
so plugins' ``Config`` models and every layer above can import it (``tests/test_sdk.py`` checks this).
:func:`fleetmesh.gateway.config.load_config` reads a file into these models.
"""

from __future__ import annotations

import os
import re
from typing import Annotated, Any, ClassVar, Literal

import zenoh
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, SerializeAsAny, field_validator

from fleetmesh.gateway import keys
from fleetmesh.gateway.backoff import BackoffConfig
from fleetmesh.gateway.limits import MotionLimits
from fleetmesh.gateway.tls import ServerTls
from fleetmesh.schemas import ACTION_NAMES

__all__ = [
    "CUSTOM_ACTION",
    "BufferConfig",
    "BusConfig",
    "ConnectorConfig",
    "EgressConfig",
    "GatewayConfig",
    "GatewaySection",
    "MetricsConfig",
    "PlatformConfig",
    "PublishPolicy",
    "ReloadSection",
    "ServiceConfig",
    "Stream",
    "StrictModel",
    "check_selectors",
    "selector_expr",
]

_NAME_RE = r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$"


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class BusConfig(StrictModel):
    """How the gateway joins the Zenoh bus. Safe by default: loopback only, no multicast scouting."""

    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode.")
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"],
        description="Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (the default is loopback, ephemeral port).",
    )
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to (routers or peers).")
    multicast_scouting: bool = Field(False, description="Discover peers by UDP multicast (Zenoh's own default is on).")
    gossip_scouting: bool = Field(False, description="Discover peers through the peers already connected.")
    history: int = Field(
        16,
        ge=0,
        le=10_000,
        description="Samples each published key keeps for advanced subscribers to recover after a short outage "
        "(Zenoh advanced publishers); 0 = plain puts.",
    )
    zenoh: dict[str, Any] = Field(
        default_factory=dict,
        description="Raw Zenoh config merged over the above (access control, TLS, user/password); see docs/security.md.",
    )

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for ep in value:
            if not re.match(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+", ep):
                raise ValueError(f"bad endpoint {ep!r}: expected like tcp/127.0.0.1:7447")
        return value


class ReloadSection(StrictModel):
    """Reloading the config without a restart (SIGHUP always reloads)."""

    watch: bool = Field(
        False,
        description="Also reload when the config file or a file it includes changes "
        "(polled; the CLI flag --watch-config turns it on too).",
    )
    interval: float = Field(
        1.0,
        gt=0,
        le=3600,
        description="Seconds between two looks at the files; a change is "
        "applied once the files stayed the same for one more.",
    )


class GatewaySection(StrictModel):
    """The gateway itself."""

    id: str = Field(
        "gateway",
        pattern=_NAME_RE,
        max_length=keys.MAX_SEGMENT,
        description="Gateway id, used in fleetmesh/gateway/<id>/... keys.",
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")
    log_format: Literal["text", "json"] = Field(
        "text",
        description="text, or json: one object a line (time, level, logger, connector, robot, category, "
        "message); see docs/deployment.md.",
    )
    log_interval: float = Field(10.0, gt=0, description="Seconds between repeats of the same warning (rate limit).")
    command_timeout: float = Field(
        30.0, gt=0, description="Seconds before a command replies 'timeout' (a command's deadline may only shorten it)."
    )
    max_commands_per_robot: int = Field(
        16,
        ge=1,
        le=10_000,
        description="Commands one platform may have in flight to one robot at once, whichever way they came (bus, "
        "MQTT, webhook, dashboard); one more is answered 'rejected' (busy) at once, counted (commands.busy in the "
        "stats) and logged once per log_interval. Other platforms and robots are not affected.",
    )
    max_commands_per_platform: int = Field(
        4096,
        ge=1,
        le=1_000_000,
        description="Commands one platform may have in flight at once over all robots (to other gateways' "
        "robots through an egress too); one more is answered 'rejected' (busy) like the above.",
    )
    restart: BackoffConfig = Field(
        default_factory=lambda: BackoffConfig(initial=1.0, maximum=60.0),
        description="Backoff for restarting a connector that crashed.",
    )
    reload: ReloadSection = Field(
        default_factory=ReloadSection, description="Config reload: watch the files (see docs/deployment.md)."
    )
    sites: list[str] = Field(
        default_factory=list,
        description="Site frames (see docs/site.md): a move_to whose pose.frame_id names one is refused until the "
        "robot is registered there; sites seen in registrations on the bus count too.",
    )


class PublishPolicy(StrictModel):
    """When a connector publishes what its robots report."""

    on_change: bool = Field(
        False,
        description="Publish a RobotState or Telemetry only when it differs from the last one at its key "
        "(the timestamp aside), or when the heartbeat is due.",
    )
    heartbeat: float = Field(
        10.0, gt=0, description="With on_change: seconds after which an unchanged message is published anyway."
    )


class ConnectorConfig(StrictModel):
    """Fields every connector block has; each plugin's ``Config`` extends this."""

    file_keys: ClassVar[tuple[str, ...]] = ()
    """Keys (dotted, ``*`` for every entry) whose text value names a YAML file holding the value: the
    loader reads it as if written ``!include FILE``, so errors inside name the file's own lines."""

    type: str = Field(..., description="Connector plugin type, as listed by `fleetmesh plugins`.")
    name: str | None = Field(
        None, pattern=_NAME_RE, max_length=keys.MAX_SEGMENT, description="Connector name (default: its type and index)."
    )
    fleet: str = Field(
        "default",
        pattern=_NAME_RE,
        max_length=keys.MAX_SEGMENT,
        description="Fleet of the robots this connector serves.",
    )
    vendor: str | None = Field(None, description="Vendor reported in every RobotState.")
    model: str | None = Field(None, description="Robot model reported in every RobotState.")
    offline_after: int = Field(3, ge=1, description="Consecutive failures before a robot is published offline.")
    backoff: BackoffConfig = Field(default_factory=BackoffConfig, description="Reconnect and retry pacing while down.")
    publish: PublishPolicy = Field(default_factory=PublishPolicy, description="Every message, or only changes.")
    max_robots: int = Field(
        10_000,
        ge=1,
        le=1_000_000,
        description="Most robots this connector serves, configured or learned from ids on the wire; a message "
        "naming one more is rejected (counted under rejected.max_robots, logged once per interval).",
    )
    limits: MotionLimits = Field(
        default_factory=MotionLimits,
        description="What a command may ask of these robots (speeds, duration, goal area); checked before the "
        "connector sees it, a command beyond them is rejected saying why.",
    )

    def config_warnings(self) -> list[str]:
        """What this block allows that is unsafe wherever others share the network, each a sentence
        (``fleetmesh validate`` prints them, the connector logs them when it starts); none by default."""
        return []


class ServiceConfig(StrictModel):
    """Fields every service block has; each service's ``Config`` extends this."""

    type: str = Field(..., description="Service type, as listed by `fleetmesh plugins`.")
    name: str | None = Field(
        None, pattern=_NAME_RE, max_length=keys.MAX_SEGMENT, description="Service name (default: its type)."
    )


class MetricsConfig(StrictModel):
    """The operations endpoint: Prometheus ``/metrics``, ``/healthz`` and ``/readyz`` on one listener."""

    listen: str = Field(
        "127.0.0.1:9464",
        pattern=r"^(\[[0-9A-Fa-f:.]+\]|[^:\s]+):\d{1,5}$",
        description="host:port to serve on (loopback by default; port 0 picks a free one).",
    )
    per_robot: bool = Field(
        False, description="Also export per-robot series (a label per robot: many series on a large fleet)."
    )
    tls: ServerTls | None = Field(None, description="Serve HTTPS (certificate, key, optional client certificates).")
    max_loop_lag: float = Field(
        5.0,
        gt=0,
        description="/healthz fails when the event loop fell this many seconds behind within the last lag_window.",
    )
    lag_window: float = Field(30.0, gt=0, description="Seconds the worst event-loop lag is remembered.")
    egress_stall_after: float = Field(
        60.0, gt=0, description="/readyz fails when an egress holds messages and delivered none for this many seconds."
    )


class GatewayConfig(StrictModel):
    """The whole file, before the plugin blocks are validated by their own models."""

    gateway: GatewaySection = Field(default_factory=GatewaySection)
    bus: BusConfig = Field(default_factory=BusConfig)
    metrics: MetricsConfig | None = Field(
        None, description="Metrics, health and readiness over HTTP (off when absent)."
    )
    connectors: list[dict[str, Any]] = Field(default_factory=list, description="Connector blocks.")
    services: list[dict[str, Any]] = Field(default_factory=list, description="Service blocks.")
    platforms: list[dict[str, Any]] = Field(default_factory=list, description="Platforms and their permissions.")


# ---------------------------------------------------------------------- egress and platforms

Stream = Literal["state", "presence", "telemetry", "map"]
_DEFAULT_STREAMS: list[Stream] = ["state", "presence"]


class BufferConfig(BaseModel):
    """The platform's disk buffer (one SQLite file in WAL mode)."""

    model_config = ConfigDict(extra="forbid")

    path: str | None = Field(
        None,
        description="SQLite file; relative paths are relative to the config file's folder "
        "(default: fleetmesh-buffer/<gateway>-<platform>.sqlite there).",
    )
    max_rows: int = Field(100_000, ge=1, description="At most this many messages kept for the platform.")
    max_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="At most this many payload bytes kept.")
    overflow: Literal["drop_oldest", "refuse_newest"] = Field(
        "drop_oldest", description="When full: drop the oldest messages, or refuse the newest (both counted)."
    )
    flush_interval: float = Field(0.05, gt=0, le=5, description="Seconds new messages are gathered before a write.")
    batch: int = Field(200, ge=1, le=10_000, description="Messages per delivery.")


class EgressConfig(BaseModel):
    """Fields every egress block has; each egress plugin's ``Config`` extends this."""

    model_config = ConfigDict(extra="forbid")

    type: str = Field(..., description="Egress plugin type (mqtt, webhook).")
    source: Literal["local", "bus"] = Field(
        "local",
        description="local: this gateway's robots; bus: every robot on the bus (the union of all "
        "gateways; configure such an egress on one gateway only).",
    )
    streams: list[Stream] = Field(
        default_factory=lambda: list(_DEFAULT_STREAMS),
        description="What to re-publish: state, presence, telemetry, map.",
    )
    buffer: BufferConfig = Field(default_factory=BufferConfig, description="The disk buffer.")
    backoff: BackoffConfig = Field(
        default_factory=lambda: BackoffConfig(initial=0.2, maximum=10.0),
        description="Pacing of delivery retries while the platform is away.",
    )


def selector_expr(pattern: str) -> str:
    """The key expression of a robot selector: ``<fleet>/<robot>`` under ``fleetmesh/robot/``, or as written
    when it already is a whole robot key expression."""
    return pattern if pattern.startswith(f"{keys.ROBOT}/") else f"{keys.ROBOT}/{pattern}"


def check_selectors(value: list[str]) -> list[str]:
    """``value`` when every entry is a valid robot selector (``<fleet>/<robot>`` pattern or key expression)."""
    for p in value:
        try:
            zenoh.KeyExpr(selector_expr(p))
        except Exception as exc:
            raise ValueError(f"bad robot selector {p!r}: {exc}") from None
    return value


CUSTOM_ACTION = "custom:"
"""The prefix of a platform's ``actions`` entry that allows one custom action by name (``custom:calibrate``)."""


def _action_entry(entry: str) -> str:
    """``entry`` when it names an action type or one custom action (``custom:<name>``)."""
    name = entry.removeprefix(CUSTOM_ACTION)
    if entry in ACTION_NAMES or (name != entry and name and name == name.strip()):
        return entry
    raise ValueError(
        f"unknown action {entry[:100]!r}: expected one of {', '.join(ACTION_NAMES)} "
        f"(custom: every custom action), or {CUSTOM_ACTION}<name> for one custom action by its name"
    )


ActionEntry = Annotated[str, AfterValidator(_action_entry)]
"""One entry of a platform's ``actions``: an action type, or ``custom:<name>``."""


class PlatformConfig(BaseModel):
    """A platform that uses the bus: what it may read and command, its credentials, its egress."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(
        ..., pattern=_NAME_RE, max_length=keys.MAX_SEGMENT, description="Platform id, sent with its commands."
    )
    token_env: str | None = Field(
        None,
        pattern=r"^[A-Z_][A-Z0-9_]*$",
        description="Environment variable holding the platform's secret; commands must carry it.",
    )
    insecure: bool = Field(
        False,
        description="Allow `command` without `token_env`: any peer may then claim this platform's id "
        "(only for a closed test bus).",
    )
    read: list[str] = Field(default_factory=lambda: ["**"], description="Robots it may read: <fleet>/<robot> patterns.")
    command: list[str] = Field(default_factory=list, description="Robots it may command: <fleet>/<robot> patterns.")
    actions: list[ActionEntry] | None = Field(
        None,
        description="Actions it may send (default: all): action types (move_to, pause, ...; custom allows every "
        "custom action), or custom:<name> for one custom action by its exact name (custom:calibrate).",
    )
    egress: SerializeAsAny[EgressConfig] | None = Field(
        None,
        description="Re-publish its robots in its own protocol: a block whose `type` names an egress plugin "
        "(mqtt, webhook); see docs/deployment.md.",
    )
    """The egress block as its plugin's ``Config`` (an :class:`EgressConfig` subclass): the loader validates
    it by the plugin that ``type`` names; dumped with every field of that subclass (a reload compares them)."""

    _check_read = field_validator("read", "command")(classmethod(lambda cls, v: check_selectors(v)))

    @field_validator("egress", mode="before")
    @classmethod
    def _egress_validated(cls, value: Any) -> Any:
        # a plain mapping would become a bare EgressConfig that no plugin can run
        if value is not None and not isinstance(value, EgressConfig):
            raise ValueError("egress must be validated by its plugin's Config (load the file with load_config)")
        return value

    @property
    def uncredentialed(self) -> bool:
        """Whether it may command without credentials (no ``token_env``)."""
        return bool(self.command) and self.token_env is None

    def secret(self) -> str | None:
        """The platform's secret, read from the environment now."""
        return os.environ.get(self.token_env) if self.token_env else None
