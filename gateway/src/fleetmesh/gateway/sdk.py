"""The plugin SDK: the one surface connector, service and egress plugins import from the gateway.

``from fleetmesh.gateway.sdk import Connector, ConnectorConfig, hookimpl, ...``. Everything else in
``fleetmesh.gateway`` is internal: it may change without notice (see gateway/README.md). Schemas come
from :mod:`fleetmesh.schemas`; test helpers from :mod:`fleetmesh.gateway.testing`. docs/plugins.md
shows how the pieces fit together.

Plugin hooks
    hookimpl              marks a plugin's hook functions (``fleetmesh_connectors``, ``fleetmesh_services``, ...)
    lazy_exports          a plugin package's ``__init__`` exports, imported on first use (keeps loading plugins cheap)

Connectors
    Connector             base class of connector plugins (``type_name``, ``Config``, ``start``, ``stop``, ``command``)
    ConnectorContext      what the runtime gives a connector: robots, publishing, counted rejections, logs
    RobotHandle           one robot as the bus sees it: its keys, presence, last state and counters
    RobotRefused          ``context.robot()`` would not make a robot of an id (already counted)
    command_context       the values a command template reads (``${pose.x}``, ``${command.id}``)
    reply                 a CommandReply for a command (accepted, rejected, failed, ...)

Services
    Service               base class of service plugins: ``run`` serves until cancelled, restarted on a crash
    ServiceContext        what the runtime gives a running service: the bus, gateway section, counters, log

Egresses (re-publishing to a platform in its own protocol)
    Egress                base class of egress plugins (``encode``, ``open``, ``deliver``, ``close_transport``)
    EgressContext         what the runtime gives an egress: platform, buffer, command path
    EgressConfig          fields every egress block has; an egress plugin's ``Config`` extends it
    BufferConfig          the platform's disk buffer block
    Stream                the kinds an egress may re-publish (state, presence, telemetry, map)
    EgressError           root of the egress errors
    EgressUnavailable     the platform cannot be reached now; what was being delivered stays buffered
    PlatformConfig        a platform block: id, credentials, read/command permissions, egress
    Selector              ``<fleet>/<robot>`` patterns with Zenoh wildcards, matched per robot
    check_selectors       a list of such patterns, validated (a config validator's body)

Config bases and validation
    StrictModel           pydantic base of config blocks: unknown keys are errors
    ConnectorConfig       base of a connector plugin's ``Config`` (``type``, ``fleet``, mapping, limits)
    ServiceConfig         base of a service plugin's ``Config``
    BusConfig             how to join the Zenoh bus (mode, listen, connect)
    ConnectorError        root of every connector's errors; its ``category`` is the failure counter's key
    ConfigError           a config file is invalid; ``issues`` lists every problem with its position
    ConfigFile            a field naming a file (certificate, CA bundle): relative to the config, a regular file
    ConfigIssue           one positioned problem (file:line:col, path, message)
    SourceMap             config paths to file positions, from :func:`load_yaml`
    load_yaml             a plugin's own YAML file (a profile) into data and its SourceMap, ``${ENV}`` and ``!include``
    validation_issues     a pydantic ValidationError as positioned ConfigIssues (secrets shown as written)

Mapping language
    compile_mapping       a mapping (target -> FieldSpec) compiled into one function
    compile_path          a dotted source path (``a.b[0].c``) compiled into a getter
    merge_fields          mapped fields over earlier ones, nested dicts merged key by key
    CompiledMapping       what :func:`compile_mapping` returns: ``(document, context)`` -> nested dict
    FieldSpec             how one target field is computed from a source document
    MappingSpec           a whole mapping (target -> FieldSpec) as a config field
    MappingError          a source document does not fit a mapping (missing path, unmapped value, bad type)
    Template              a payload template: ``${path|filter}`` inside any JSON-like structure
    StateMapping          a connector's ``state:`` mapping, its targets checked against RobotState at load
    located_error         problems found in config values, as a ValidationError placed at their file:line:col
    RegexTemplate         a regex holding ``${path|filter}`` fields (a line protocol's patterns)
    PathTemplate          a URL path template: each value filled in percent-encoded as one segment

Normalizers
    StateNormalizer       a document -> a validated RobotState through a state mapping
    TelemetryNormalizer   a document -> one Telemetry message per configured stream, as JSON
    ReadingSpec           a telemetry reading: a FieldSpec plus the unit symbol to publish
    TelemetrySpec         a ``telemetry:`` block (stream -> reading -> ReadingSpec)
    EncodedTelemetry      a Telemetry message's JSON and its stream name (published without a model)

Maps (the grid codec)
    GridDecoder           a ``map:`` section's GridFormat, compiled once: documents in, OccupancyGrids out
    GridFormat            where a map document holds its grid and how it is encoded (base of ``map:``)
    MapPublisher          one robot's map stream: decodes documents, rejects bad ones (counted)
    Decoded               what ``MapPublisher.prepare`` made of a document: a grid, a rejection, or nothing new
    MapError              a map document that cannot become a grid (``category``: its counter key)
    ImageOptions          how image pixels become cells (a ROS map YAML's mode, negate, thresholds)
    image_cells           an image's pixels -> int8 cells, as nav2's map_server reads them
    NewestPerKey          slow work (a map's decoding) off the loop, per key one running and only the newest waiting

Motion limits
    MotionLimits          what a command may ask of a robot model (speeds, duration, area)
    Area                  a rectangle in the robot's map frame (where a goal pose may lie)

Resilience and logging
    Backoff               delays for successive failures; ``reset()`` after a success
    BackoffConfig         retry pacing: ``initial * factor**n``, capped at ``maximum``, jittered
    Poller                runs fetches on drift-corrected schedules, one task per target, backoff while down
    PollTarget            one robot's fetch on one interval (``offset``, ``timeout``), its counts; ``poll_once()``
    Reachability          one polled robot across its targets: failures via its RobotHandle, its backoff
    SessionReach          a poller per connection: ``end_after`` unanswered polls in a row end its run
    SessionEnded          what ends a SessionReach's run by default (its polls went unanswered)
    RateLimitedLog        logs each distinct key at most once per interval, then how many were suppressed
    shown_url             a URL as logs and errors show it: no user:password, its query's values as ``***``
    scrubbed              a library's message about a URL without what ``shown_url`` hides

Keys
    keys                  the bus's key expressions (``keys.robot``, ``keys.state``, ``keys.parse_robot_key``, ...)

HTTP (the shared server) and TLS
    HttpServer            the gateway's HTTP/1.1 server (h11 under asyncio) around one request handler
    Request               one HTTP request
    Response              one HTTP response
    HttpLimits            bounds of one HTTP endpoint: connections, sizes and times
    HttpError             raised by a handler to answer ``status`` with ``{"error": message}``
    ServerTls             serve HTTPS with a certificate and key; with ``client_ca``, mutual TLS

Bus and consumers (services and tools reading the bus)
    Bus                   one Zenoh session used from asyncio: publish, subscribe, query, liveliness
    Message               a received sample, copied out of Zenoh's objects
    encoding_for          the encoding a schema model is published with
    zenoh_config          a Zenoh config from a BusConfig (for a plugin's own session)
    FleetClient           reads robots and sends commands over a Bus
    RobotTable            the latest state and presence of every robot, rendered as text

Site frames
    apply_transform       a pose in a transform's source frame, in its target frame (site.apply)
    invert_transform      the transform from a target frame back to its source frame (site.invert)
    compose_transforms    ``a`` after ``b`` (site.compose)
    registration_fault    why a SiteRegistration sample is to be ignored (another key, not finite, future), or None

Plugin commands (``fleetmesh <command>``)
    add_bus_options       the ``-e/-l/--mode`` options of ``fleetmesh watch``, for a plugin's command
    bus_config_from_args  the BusConfig those options give
    seconds               an argparse ``type`` for a time in seconds: finite, above 0, at most a year
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fleetmesh.gateway.lazyload import lazy_exports

# Imported on first use (fleetmesh.gateway.lazyload): a plugin's entry point imports only
# ``hookimpl``, and a command only what it uses, not the whole gateway.
if TYPE_CHECKING:
    from fleetmesh.gateway import keys
    from fleetmesh.gateway.backoff import Backoff, BackoffConfig
    from fleetmesh.gateway.cli import add_bus_options, bus_config_from_args, seconds
    from fleetmesh.gateway.client import FleetClient
    from fleetmesh.gateway.config import validation_issues
    from fleetmesh.gateway.configmodels import (
        BufferConfig,
        BusConfig,
        ConnectorConfig,
        EgressConfig,
        PlatformConfig,
        ServiceConfig,
        Stream,
        StrictModel,
        check_selectors,
    )
    from fleetmesh.gateway.contracts.connector import (
        Connector,
        ConnectorContext,
        RobotHandle,
        RobotRefused,
        command_context,
        reply,
    )
    from fleetmesh.gateway.contracts.egress import Egress, EgressContext, EgressError, EgressUnavailable
    from fleetmesh.gateway.contracts.hookspecs import hookimpl
    from fleetmesh.gateway.contracts.maps import Decoded, MapPublisher
    from fleetmesh.gateway.contracts.poller import Poller, PollTarget, Reachability, SessionEnded, SessionReach
    from fleetmesh.gateway.contracts.service import Service, ServiceContext
    from fleetmesh.gateway.errors import ConnectorError
    from fleetmesh.gateway.infra.bus import Bus, Message, encoding_for, zenoh_config
    from fleetmesh.gateway.infra.http import HttpError, HttpLimits, HttpServer, Request, Response
    from fleetmesh.gateway.infra.newest import NewestPerKey
    from fleetmesh.gateway.infra.routing import Selector
    from fleetmesh.gateway.infra.site import apply as apply_transform
    from fleetmesh.gateway.infra.site import compose as compose_transforms
    from fleetmesh.gateway.infra.site import invert as invert_transform
    from fleetmesh.gateway.infra.site import registration_fault
    from fleetmesh.gateway.lang.encoded import EncodedTelemetry
    from fleetmesh.gateway.lang.gridcodec import (
        GridDecoder,
        GridFormat,
        ImageOptions,
        MapError,
        image_cells,
    )
    from fleetmesh.gateway.lang.mapping import (
        CompiledMapping,
        FieldSpec,
        MappingError,
        MappingSpec,
        PathTemplate,
        RegexTemplate,
        Template,
        compile_mapping,
        compile_path,
        merge_fields,
    )
    from fleetmesh.gateway.lang.normalize import (
        ReadingSpec,
        StateNormalizer,
        TelemetryNormalizer,
        TelemetrySpec,
    )
    from fleetmesh.gateway.lang.targets import StateMapping, located_error
    from fleetmesh.gateway.limits import Area, MotionLimits
    from fleetmesh.gateway.ratelimit import RateLimitedLog
    from fleetmesh.gateway.redact import scrubbed, shown_url
    from fleetmesh.gateway.tls import ConfigFile, ServerTls
    from fleetmesh.gateway.watch import RobotTable
    from fleetmesh.gateway.yamlsource import ConfigError, ConfigIssue, SourceMap, load_yaml


__all__ = [  # grouped in the module docstring
    "Area",
    "Backoff",
    "BackoffConfig",
    "BufferConfig",
    "Bus",
    "BusConfig",
    "CompiledMapping",
    "ConfigError",
    "ConfigFile",
    "ConfigIssue",
    "Connector",
    "ConnectorConfig",
    "ConnectorContext",
    "ConnectorError",
    "Decoded",
    "Egress",
    "EgressConfig",
    "EgressContext",
    "EgressError",
    "EgressUnavailable",
    "EncodedTelemetry",
    "FieldSpec",
    "FleetClient",
    "GridDecoder",
    "GridFormat",
    "HttpError",
    "HttpLimits",
    "HttpServer",
    "ImageOptions",
    "MapError",
    "MapPublisher",
    "MappingError",
    "MappingSpec",
    "Message",
    "MotionLimits",
    "NewestPerKey",
    "PathTemplate",
    "PlatformConfig",
    "PollTarget",
    "Poller",
    "RateLimitedLog",
    "Reachability",
    "ReadingSpec",
    "RegexTemplate",
    "Request",
    "Response",
    "RobotHandle",
    "RobotRefused",
    "RobotTable",
    "Selector",
    "ServerTls",
    "Service",
    "ServiceConfig",
    "ServiceContext",
    "SessionEnded",
    "SessionReach",
    "SourceMap",
    "StateMapping",
    "StateNormalizer",
    "Stream",
    "StrictModel",
    "TelemetryNormalizer",
    "TelemetrySpec",
    "Template",
    "add_bus_options",
    "apply_transform",
    "bus_config_from_args",
    "check_selectors",
    "command_context",
    "compile_mapping",
    "compile_path",
    "compose_transforms",
    "encoding_for",
    "hookimpl",
    "image_cells",
    "invert_transform",
    "keys",
    "lazy_exports",
    "load_yaml",
    "located_error",
    "merge_fields",
    "registration_fault",
    "reply",
    "scrubbed",
    "seconds",
    "shown_url",
    "validation_issues",
    "zenoh_config",
]

__getattr__, __dir__ = lazy_exports(__name__, __file__)
