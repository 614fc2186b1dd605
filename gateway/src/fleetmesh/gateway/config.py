"""The gateway's YAML config: models, loading and validation with file positions.

One file holds the bus, the connectors (a list; ``type`` names the plugin),
the platforms and their permissions, and the services. Every error names the
file, line and column, the path (``connectors[2].mapping.pose.x``) and what
was expected; :func:`load_config` raises :class:`ConfigError` with all of them.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fleetmesh.gateway.backoff import BackoffConfig
from fleetmesh.gateway.limits import MotionLimits
from fleetmesh.gateway.tls import ServerTls
from fleetmesh.gateway.yamlsource import (
    ConfigError,
    ConfigIssue,
    SourceMap,
    include_file,
    load_yaml,
)

if TYPE_CHECKING:
    from fleetmesh.gateway.plugins import Registry

__all__ = [
    "BusConfig",
    "ConfigError",
    "ConnectorConfig",
    "GatewayConfig",
    "GatewaySection",
    "LoadedConfig",
    "MetricsConfig",
    "ReloadSection",
    "ServiceConfig",
    "load_config",
    "validation_issues",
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
        16, ge=0, le=10_000,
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

    watch: bool = Field(False, description="Also reload when the config file or a file it includes changes "
                                           "(polled; the CLI flag --watch-config turns it on too).")
    interval: float = Field(1.0, gt=0, le=3600, description="Seconds between two looks at the files; a change is "
                                                            "applied once the files stayed the same for one more.")


class GatewaySection(StrictModel):
    """The gateway itself."""

    id: str = Field("gateway", pattern=_NAME_RE, description="Gateway id, used in fleetmesh/gateway/<id>/... keys.")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")
    log_format: Literal["text", "json"] = Field(
        "text", description="text, or json: one object a line (time, level, logger, connector, robot, category, "
                            "message); see docs/deployment.md.")
    log_interval: float = Field(10.0, gt=0, description="Seconds between repeats of the same warning (rate limit).")
    command_timeout: float = Field(30.0, gt=0, description="Default seconds before a command replies 'timeout'.")
    restart: BackoffConfig = Field(
        default_factory=lambda: BackoffConfig(initial=1.0, maximum=60.0),
        description="Backoff for restarting a connector that crashed.",
    )
    reload: ReloadSection = Field(default_factory=ReloadSection,
                                  description="Config reload: watch the files (see docs/deployment.md).")
    sites: list[str] = Field(
        default_factory=list,
        description="Site frames (see docs/site.md): a move_to whose pose.frame_id names one is refused until the "
                    "robot is registered there; sites seen in registrations on the bus count too.")


class PublishPolicy(StrictModel):
    """When a connector publishes what its robots report."""

    on_change: bool = Field(
        False, description="Publish a RobotState or Telemetry only when it differs from the last one at its key "
                           "(the timestamp aside), or when the heartbeat is due.")
    heartbeat: float = Field(
        10.0, gt=0, description="With on_change: seconds after which an unchanged message is published anyway.")


class ConnectorConfig(StrictModel):
    """Fields every connector block has; each plugin's ``Config`` extends this."""

    file_keys: ClassVar[tuple[str, ...]] = ()
    """Keys (dotted, ``*`` for every entry) whose text value names a YAML file holding the value: the
    loader reads it as if written ``!include FILE``, so errors inside name the file's own lines."""

    type: str = Field(..., description="Connector plugin type, as listed by `fleetmesh plugins`.")
    name: str | None = Field(None, pattern=_NAME_RE, description="Connector name (default: its type and index).")
    fleet: str = Field("default", pattern=_NAME_RE, description="Fleet of the robots this connector serves.")
    vendor: str | None = Field(None, description="Vendor reported in every RobotState.")
    model: str | None = Field(None, description="Robot model reported in every RobotState.")
    offline_after: int = Field(3, ge=1, description="Consecutive failures before a robot is published offline.")
    backoff: BackoffConfig = Field(default_factory=BackoffConfig, description="Reconnect and retry pacing while down.")
    publish: PublishPolicy = Field(default_factory=PublishPolicy, description="Every message, or only changes.")
    max_robots: int = Field(
        10_000, ge=1, le=1_000_000,
        description="Most robots this connector serves, configured or learned from ids on the wire; a message "
                    "naming one more is rejected (counted under rejected.max_robots, logged once per interval).")
    limits: MotionLimits = Field(
        default_factory=MotionLimits,
        description="What a command may ask of these robots (speeds, duration, goal area); checked before the "
                    "connector sees it, a command beyond them is rejected saying why.")


class ServiceConfig(StrictModel):
    """Fields every service block has; each service's ``Config`` extends this."""

    type: str = Field(..., description="Service type, as listed by `fleetmesh plugins`.")
    name: str | None = Field(None, pattern=_NAME_RE, description="Service name (default: its type).")


class MetricsConfig(StrictModel):
    """The operations endpoint: Prometheus ``/metrics``, ``/healthz`` and ``/readyz`` on one listener."""

    listen: str = Field("127.0.0.1:9464", pattern=r"^(\[[0-9A-Fa-f:.]+\]|[^:\s]+):\d{1,5}$",
                        description="host:port to serve on (loopback by default; port 0 picks a free one).")
    per_robot: bool = Field(False, description="Also export per-robot series (a label per robot: many series "
                                               "on a large fleet).")
    tls: ServerTls | None = Field(None, description="Serve HTTPS (certificate, key, optional client certificates).")
    max_loop_lag: float = Field(5.0, gt=0, description="/healthz fails when the event loop fell this many seconds "
                                                       "behind within the last lag_window.")
    lag_window: float = Field(30.0, gt=0, description="Seconds the worst event-loop lag is remembered.")
    egress_stall_after: float = Field(60.0, gt=0, description="/readyz fails when an egress holds messages and "
                                                              "delivered none for this many seconds.")


class GatewayConfig(StrictModel):
    """The whole file, before the plugin blocks are validated by their own models."""

    gateway: GatewaySection = Field(default_factory=GatewaySection)
    bus: BusConfig = Field(default_factory=BusConfig)
    metrics: MetricsConfig | None = Field(None, description="Metrics, health and readiness over HTTP (off when absent).")
    connectors: list[dict[str, Any]] = Field(default_factory=list, description="Connector blocks.")
    services: list[dict[str, Any]] = Field(default_factory=list, description="Service blocks.")
    platforms: list[dict[str, Any]] = Field(default_factory=list, description="Platforms and their permissions.")


@dataclass
class LoadedConfig:
    """A validated config: the top level, and each plugin block as its plugin's Config."""

    path: Path
    gateway: GatewaySection
    bus: BusConfig
    connectors: list[ConnectorConfig] = field(default_factory=list)
    services: list[ServiceConfig] = field(default_factory=list)
    platforms: list[Any] = field(default_factory=list)
    source: SourceMap | None = None
    metrics: MetricsConfig | None = None


def _describe(err: Any, model: type[BaseModel] | None, given: Any) -> str:
    """The message of one pydantic error; ``given`` is the value as it may be shown."""
    kind = err["type"]
    if kind == "extra_forbidden":
        return "unknown key" + _known_keys(err, model)
    if kind == "missing":
        return "required key is missing"
    msg = err["msg"]
    if kind == "value_error":
        msg = msg.removeprefix("Value error, ")
    elif given is not None and not isinstance(given, dict | list):
        shown = repr(given)
        msg = f"{msg} (got {shown if len(shown) <= 80 else shown[:77] + '...'})"
    return msg


def _known_keys(err: Any, model: type[BaseModel] | None) -> str:
    """For an unknown key, the keys that would have been accepted there."""
    if model is None:
        return ""
    node: Any = model
    for part in err["loc"][:-1]:
        if isinstance(part, int) or not (isinstance(node, type) and issubclass(node, BaseModel)):
            continue
        f = node.model_fields.get(str(part))
        if f is None:
            return ""
        ann = f.annotation
        node = next((a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)), ann)
    if isinstance(node, type) and issubclass(node, BaseModel):
        return f"; expected one of: {', '.join(node.model_fields)}"
    return ""


def validation_issues(
    exc: ValidationError, smap: SourceMap, prefix: tuple[Any, ...] = (), model: type[BaseModel] | None = None
) -> list[ConfigIssue]:
    """Turn a pydantic ValidationError into ConfigIssues positioned with ``smap``; a value that came from
    the environment is shown as written (``${NAME}``), never as its value."""
    issues = []
    for err in exc.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p in ("function-after", "root")))
        path = (*prefix, *loc)
        issues.append(smap.issue(path, _describe(err, model, smap.written(path, err.get("input")))))
    return issues


def _file_refs(node: Any, parts: list[str], at: tuple[Any, ...] = ()) -> Iterable[tuple[tuple[Any, ...], str]]:
    """The text values at the dotted key ``parts`` (``*``: every entry) under ``node``, with their paths."""
    if not parts:
        if isinstance(node, str):
            yield at, node
        return
    head, rest = parts[0], parts[1:]
    if isinstance(node, dict):
        for key in (node if head == "*" else [head] if head in node else []):
            yield from _file_refs(node[key], rest, (*at, key))


def _include_files(block: dict[str, Any], keys: tuple[str, ...], path: tuple[Any, ...], smap: SourceMap,
                   issues: list[ConfigIssue], files: dict[str, Any]) -> dict[str, Any]:
    """``block`` with the file named at each of ``keys`` read in place (see ConnectorConfig.file_keys)."""
    for key in keys:
        for at, ref in list(_file_refs(block, key.split("."))):
            base = Path(smap.locate((*path, *at))[0]).parent
            if not (base / ref).exists() and Path(ref).exists():
                ref = str(Path(ref).resolve())  # as before: a path relative to the working directory
            try:
                value = include_file(smap, (*path, *at), ref, anywhere=True, **files)
            except ConfigError as exc:
                issues.extend(exc.issues)
                continue
            block = _replaced(block, at, value)
    return block


def _replaced(node: dict[str, Any], at: tuple[Any, ...], value: Any) -> dict[str, Any]:
    """A copy of ``node`` with the value at ``at`` replaced (the loaded data itself is not changed)."""
    out = dict(node)
    out[at[0]] = value if len(at) == 1 else _replaced(node[at[0]], at[1:], value)
    return out


def _validate_blocks(
    blocks: list[dict[str, Any]],
    kind: str,
    table: dict[str, type[Any]],
    smap: SourceMap,
    issues: list[ConfigIssue],
    files: dict[str, Any] | None = None,
) -> list[Any]:
    out = []
    names: dict[str, int] = {}
    for i, block in enumerate(blocks):
        path = (kind, i)
        typ = block.get("type")
        if typ is None:
            issues.append(smap.issue(path, f"missing 'type'; installed {kind}: {', '.join(sorted(table)) or 'none'}"))
            continue
        cls = table.get(typ)
        if cls is None:
            issues.append(
                smap.issue((*path, "type"), f"no {kind[:-1]} plugin {typ!r}; installed: {', '.join(sorted(table)) or 'none'}")
            )
            continue
        keys = getattr(cls.Config, "file_keys", ())
        if keys:
            before = len(issues)
            block = _include_files(block, keys, path, smap, issues, files or {})
            if len(issues) > before:
                continue
        try:
            cfg = cls.Config.model_validate(block, context={"config_dir": Path(smap.file).parent})
        except ValidationError as exc:
            issues.extend(validation_issues(exc, smap, path, cls.Config))
            continue
        if cfg.name is None:
            cfg.name = typ if not any(b.get("type") == typ for b in blocks[:i] + blocks[i + 1 :]) else f"{typ}-{i}"
        if cfg.name in names:
            issues.append(smap.issue((*path, "name"), f"name {cfg.name!r} already used by {kind}[{names[cfg.name]}]"))
        names[cfg.name] = i
        out.append(cfg)
    return out


def _validate_platforms(
    blocks: list[dict[str, Any]], reg: Registry, smap: SourceMap, issues: list[ConfigIssue]
) -> list[Any]:
    """Each platform block as a PlatformConfig, its ``egress`` block validated by the egress plugin's Config."""
    from fleetmesh.gateway.routing import PlatformConfig

    out: list[Any] = []
    ids: dict[str, int] = {}
    for i, block in enumerate(blocks):
        path: tuple[Any, ...] = ("platforms", i)
        block = dict(block)
        egress = block.pop("egress", None)
        ok = True
        if egress is not None:
            egress_path = (*path, "egress")
            table = reg.egresses
            typ = egress.get("type") if isinstance(egress, dict) else None
            if not isinstance(egress, dict):
                issues.append(smap.issue(egress_path, "egress must be a mapping with a 'type'"))
                ok = False
            elif typ is None or typ not in table:
                where = egress_path if typ is None else (*egress_path, "type")
                what = "missing 'type'" if typ is None else f"no egress plugin {typ!r}"
                issues.append(smap.issue(where, f"{what}; installed: {', '.join(sorted(table)) or 'none'}"))
                ok = False
            else:
                cls = table[typ].Config
                try:
                    egress = cls.model_validate(egress)
                except ValidationError as exc:
                    issues.extend(validation_issues(exc, smap, egress_path, cls))
                    ok = False
        try:
            platform = PlatformConfig.model_validate(block)
        except ValidationError as exc:
            issues.extend(validation_issues(exc, smap, path, PlatformConfig))
            continue
        if platform.id in ids:
            issues.append(smap.issue((*path, "id"), f"platform {platform.id!r} already defined at platforms[{ids[platform.id]}]"))
        if platform.uncredentialed and not platform.insecure:
            issues.append(smap.issue((*path, "command"), (
                f"platform {platform.id!r} may command robots without credentials: any peer could send its id; "
                "set token_env (the variable holding its secret), or insecure: true on a closed test bus")))
        ids[platform.id] = i
        if ok:
            platform.egress = egress
            out.append(platform)
    return out


def load_config(path: str | Path, registry: Registry | None = None, text: str | None = None, *,
                env: Mapping[str, str] | None = None,
                include_dirs: Iterable[str | Path] | None = None) -> LoadedConfig:
    """Load and validate a gateway config file; raises ConfigError listing every problem.

    ``env`` is what ``${NAME}`` reads (default: the process environment); ``include_dirs`` are
    folders besides the file's own that ``!include`` may read (see :func:`load_yaml`).
    """
    from fleetmesh.gateway.plugins import registry as default_registry

    reg = registry or default_registry()
    data, smap = load_yaml(path, env=env, text=text, include_dirs=include_dirs)
    if not isinstance(data, dict):
        raise ConfigError([smap.issue((), "the config must be a mapping (key: value) at the top level")])
    issues: list[ConfigIssue] = []
    try:
        top = GatewayConfig.model_validate(data, context={"config_dir": Path(smap.file).parent})
    except ValidationError as exc:
        issues.extend(validation_issues(exc, smap, model=GatewayConfig))
        # keep validating the plugin blocks, so that one run reports every problem
        blocks: dict[str, Any] = {
            k: [b for b in data[k] if isinstance(b, dict)] if isinstance(data.get(k), list) else []
            for k in ("connectors", "services", "platforms")
        }
        top = GatewayConfig.model_construct(gateway=GatewaySection(), bus=BusConfig(), **blocks)
    files = {"env": env, "include_dirs": include_dirs}
    connectors = _validate_blocks(top.connectors, "connectors", reg.connectors, smap, issues, files)
    services = _validate_blocks(top.services, "services", reg.services, smap, issues)
    platforms = _validate_platforms(top.platforms, reg, smap, issues)
    if issues:
        raise ConfigError(issues)
    return LoadedConfig(Path(path), top.gateway, top.bus, connectors, services, platforms, smap, top.metrics)


def config_json_schema(registry: Registry) -> dict[str, Any]:
    """JSON Schema of the whole config file, every installed plugin's block included."""
    from fleetmesh.gateway.routing import PlatformConfig

    schema = GatewayConfig.model_json_schema()
    defs = schema.setdefault("$defs", {})

    def items(table: dict[str, type[Any]]) -> dict[str, Any]:
        variants = []
        for typ, cls in sorted(table.items()):
            sub = cls.Config.model_json_schema(ref_template="#/$defs/{model}")
            defs.update(sub.pop("$defs", {}))
            sub.setdefault("properties", {})["type"] = {"const": typ, "description": f"The {typ} plugin."}
            title = f"{cls.Config.__name__}_{typ}"
            defs[title] = sub
            variants.append({"$ref": f"#/$defs/{title}"})
        return {"oneOf": variants} if variants else {"type": "object"}

    schema["properties"]["connectors"]["items"] = items(registry.connectors)
    schema["properties"]["services"]["items"] = items(registry.services)
    plat = PlatformConfig.model_json_schema(ref_template="#/$defs/{model}")
    defs.update(plat.pop("$defs", {}))
    egress_items = items(registry.egresses)
    plat.setdefault("properties", {})["egress"] = {
        "anyOf": [egress_items, {"type": "null"}],
        "description": plat.get("properties", {}).get("egress", {}).get("description", "")}
    defs["PlatformConfig"] = plat
    schema["properties"]["platforms"]["items"] = {"$ref": "#/$defs/PlatformConfig"}
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "fleetmesh gateway config"
    return schema
