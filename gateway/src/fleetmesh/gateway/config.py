"""Loading the gateway's YAML config: reading, ``${ENV}`` substitution, plugin lookup, validation with positions.

The models live in :mod:`fleetmesh.gateway.configmodels` (a leaf); this module reads a file into them. One
file holds the bus, the connectors (a list; ``type`` names the plugin), the platforms and their permissions,
and the services. Every error names the file, line and column, the path (``connectors[2].mapping.pose.x``)
and what was expected; :func:`load_config` raises :class:`ConfigError` with all of them.

The plugins are passed in (a :class:`~fleetmesh.gateway.contracts.plugins.Registry`, or anything with its three
tables): loading never looks them up itself, so this module imports nothing of the plugin host or runtime.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pydantic import BaseModel, ValidationError

from fleetmesh.gateway.configmodels import (
    BusConfig,
    ConnectorConfig,
    GatewayConfig,
    GatewaySection,
    MetricsConfig,
    PlatformConfig,
    ServiceConfig,
)
from fleetmesh.gateway.errors import failure, plugin_code
from fleetmesh.gateway.yamlsource import (
    ConfigError,
    ConfigIssue,
    SourceMap,
    include_file,
    load_yaml,
)

__all__ = [
    "ConfigError",
    "LoadedConfig",
    "PluginTables",
    "config_json_schema",
    "load_config",
    "validation_issues",
]


class PluginTables(Protocol):
    """What loading needs of the plugin registry: the plugin classes by ``type``, each with its ``Config``."""

    @property
    def connectors(self) -> Mapping[str, type[Any]]: ...

    @property
    def services(self) -> Mapping[str, type[Any]]: ...

    @property
    def egresses(self) -> Mapping[str, type[Any]]: ...


@dataclass
class LoadedConfig:
    """A validated config: the top level, and each plugin block as its plugin's Config."""

    path: Path
    gateway: GatewaySection
    bus: BusConfig
    connectors: list[ConnectorConfig] = field(default_factory=list)
    services: list[ServiceConfig] = field(default_factory=list)
    platforms: list[PlatformConfig] = field(default_factory=list)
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
        node = next(
            (a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)), ann
        )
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
        for key in node if head == "*" else [head] if head in node else []:
            yield from _file_refs(node[key], rest, (*at, key))


def _include_files(
    block: dict[str, Any],
    keys: tuple[str, ...],
    path: tuple[Any, ...],
    smap: SourceMap,
    issues: list[ConfigIssue],
    files: dict[str, Any],
) -> dict[str, Any]:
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


def _plugin_validate(model: type[BaseModel], block: Any, smap: SourceMap, path: tuple[Any, ...], typ: str) -> Any:
    """``block`` validated by a plugin's Config; a ValidationError as pydantic raises it, anything else its
    validators raise (a bug: a RuntimeError, even a sys.exit()) a ConfigError at the block, not a traceback."""
    try:
        with plugin_code():
            return model.model_validate(block, context={"config_dir": Path(smap.file).parent})
    except ValidationError:
        raise
    except Exception as exc:
        raise ConfigError([smap.issue(path, f"the {typ} plugin failed to check this block: {failure(exc)}")]) from exc


def _validate_blocks(
    blocks: list[dict[str, Any]],
    kind: str,
    table: Mapping[str, type[Any]],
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
                smap.issue(
                    (*path, "type"), f"no {kind[:-1]} plugin {typ!r}; installed: {', '.join(sorted(table)) or 'none'}"
                )
            )
            continue
        keys = getattr(cls.Config, "file_keys", ())
        if keys:
            before = len(issues)
            block = _include_files(block, keys, path, smap, issues, files or {})
            if len(issues) > before:
                continue
        try:
            cfg = _plugin_validate(cls.Config, block, smap, path, typ)
        except ValidationError as exc:
            issues.extend(validation_issues(exc, smap, path, cls.Config))
            continue
        except ConfigError as exc:
            issues.extend(exc.issues)
            continue
        if cfg.name is None:
            cfg.name = typ if not any(b.get("type") == typ for b in blocks[:i] + blocks[i + 1 :]) else f"{typ}-{i}"
        if cfg.name in names:
            issues.append(smap.issue((*path, "name"), f"name {cfg.name!r} already used by {kind}[{names[cfg.name]}]"))
        names[cfg.name] = i
        out.append(cfg)
    return out


def _validate_platforms(
    blocks: list[dict[str, Any]], egresses: Mapping[str, type[Any]], smap: SourceMap, issues: list[ConfigIssue]
) -> list[PlatformConfig]:
    """Each platform block as a PlatformConfig, its ``egress`` block validated by the egress plugin's Config."""
    out: list[PlatformConfig] = []
    ids: dict[str, int] = {}
    for i, block in enumerate(blocks):
        path: tuple[Any, ...] = ("platforms", i)
        block = dict(block)
        egress = block.pop("egress", None)
        ok = True
        if egress is not None:
            egress_path = (*path, "egress")
            table = egresses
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
                    egress = _plugin_validate(cls, egress, smap, egress_path, typ)
                except ValidationError as exc:
                    issues.extend(validation_issues(exc, smap, egress_path, cls))
                    ok = False
                except ConfigError as exc:
                    issues.extend(exc.issues)
                    ok = False
        try:
            platform = PlatformConfig.model_validate(block)
        except ValidationError as exc:
            issues.extend(validation_issues(exc, smap, path, PlatformConfig))
            continue
        if platform.id in ids:
            issues.append(
                smap.issue((*path, "id"), f"platform {platform.id!r} already defined at platforms[{ids[platform.id]}]")
            )
        if platform.uncredentialed and not platform.insecure:
            issues.append(
                smap.issue(
                    (*path, "command"),
                    (
                        f"platform {platform.id!r} may command robots without credentials: any peer could send its id; "
                        "set token_env (the variable holding its secret), or insecure: true on a closed test bus"
                    ),
                )
            )
        ids[platform.id] = i
        if ok:
            platform.egress = egress
            out.append(platform)
    return out


def load_config(
    path: str | Path,
    registry: PluginTables,
    text: str | None = None,
    *,
    env: Mapping[str, str] | None = None,
    include_dirs: Iterable[str | Path] | None = None,
    regular_only: bool = False,
) -> LoadedConfig:
    """Load and validate a gateway config file; raises ConfigError listing every problem.

    ``registry`` holds the plugins whose blocks the file may name (the caller's
    :func:`fleetmesh.gateway.contracts.plugins.registry`, or a test's own); ``text`` is the file's content when
    it is not to be read from ``path``. ``env`` is what ``${NAME}`` reads (default: the process
    environment); ``include_dirs`` are folders besides the file's own that ``!include`` may read (see
    :func:`load_yaml`); ``regular_only`` refuses a ``path`` that is no regular file (a reload's).
    """
    data, smap = load_yaml(path, env=env, text=text, include_dirs=include_dirs, regular_only=regular_only)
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
    connectors = _validate_blocks(top.connectors, "connectors", registry.connectors, smap, issues, files)
    services = _validate_blocks(top.services, "services", registry.services, smap, issues)
    platforms = _validate_platforms(top.platforms, registry.egresses, smap, issues)
    if issues:
        raise ConfigError(issues)
    return LoadedConfig(Path(path), top.gateway, top.bus, connectors, services, platforms, smap, top.metrics)


def config_json_schema(registry: PluginTables) -> dict[str, Any]:
    """JSON Schema of the whole config file, every installed plugin's block included."""
    schema = GatewayConfig.model_json_schema()
    defs = schema.setdefault("$defs", {})

    def items(table: Mapping[str, type[Any]]) -> dict[str, Any]:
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
        "description": plat.get("properties", {}).get("egress", {}).get("description", ""),
    }
    defs["PlatformConfig"] = plat
    schema["properties"]["platforms"]["items"] = {"$ref": "#/$defs/PlatformConfig"}
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "fleetmesh gateway config"
    return schema
