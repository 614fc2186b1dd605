"""The tcp connector's config block: roles, framing, session script, polls, patterns, commands.

Everything is validated when the config loads (regexes compile, struct formats
parse, mapping paths name a regex group or a struct field), so a typo is a
``file:line:col`` error at startup, never a surprise at the first message.
"""

from __future__ import annotations

import codecs
import ipaddress
import re
import struct
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    SecretStr,
    field_validator,
    model_validator,
)

from fleetmesh.connectors.tcp.backtracking import catastrophic
from fleetmesh.gateway.sdk import (
    ConnectorConfig,
    MappingSpec,
    StateMapping,
    TelemetrySpec,
    Template,
    located_error,
)

__all__ = [
    "BinaryFraming",
    "CommandSpec",
    "FrameMapping",
    "IdentifyConfig",
    "KeepaliveConfig",
    "LineFraming",
    "LinePattern",
    "ListenConfig",
    "PollConfig",
    "RobotEntry",
    "ScriptStep",
    "SessionConfig",
    "StructField",
    "TcpConfig",
    "peer_address",
]

_ID_RE = r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$"
_PLACEHOLDER_RE = re.compile(r"\$\{[^}]*\}")

_Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def peer_address(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """The address of a peer's host text (an IPv4 address mapped into IPv6, as a dual-stack socket reports
    it, as the IPv4 one); None for a text that is no address."""
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return None
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        return addr.ipv4_mapped
    return addr


def _network(text: str) -> _Network | None:
    """``10.0.0.21`` or ``10.0.0.0/24`` (or IPv6) as a network; None for anything else (a host name)."""
    try:
        net = ipaddress.ip_network(text, strict=False)
    except ValueError:
        return None
    if isinstance(net, ipaddress.IPv6Network) and net.prefixlen == 128 and net.network_address.ipv4_mapped:
        return ipaddress.ip_network(net.network_address.ipv4_mapped)
    return net


def _peer_host(key: str) -> _Network | None:
    """The host of an ``identify.peers`` key (``host`` or ``host:port``, ``[v6]:port``) as a network."""
    net = _network(key)
    if net is None and ":" in key:
        net = _network(key.rsplit(":", 1)[0].removeprefix("[").removesuffix("]"))
    return net


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


def _regex(value: str, what: str = "regex") -> re.Pattern[str]:
    try:
        compiled = re.compile(value)
    except re.error as exc:
        raise ValueError(f"bad {what} {value!r}: {exc}") from None
    if (why := catastrophic(value)) is not None:
        raise ValueError(
            f"{what} {value!r} can take for ever on a robot's line that almost matches it ({why}): make the "
            "repeated part possessive (\\w++ instead of \\w+) or atomic ((?>...)), or match less"
        )
    return compiled


def _regex_template(value: str) -> str:
    """Check a pattern that may hold ``${...}`` fields (filled, escaped, per command)."""
    _regex(_PLACEHOLDER_RE.sub("x", value), "pattern")
    return value


def _one_or_many(value: Any) -> Any:
    return [value] if isinstance(value, str) else value


def _source_roots(spec: MappingSpec) -> list[tuple[str, str]]:
    """(target, first path step) of every field that reads the document (not ``$context`` or ``const``)."""
    out = []
    for target, field in spec.root.items():
        if field.path is not None and not field.path.startswith("$"):
            out.append((target, re.split(r"[.\[]", field.path.strip(), maxsplit=1)[0].strip()))
    return out


def _check_sources(spec: MappingSpec | None, known: set[str], where: str) -> None:
    if spec is None:
        return
    for target, root in _source_roots(spec):
        if root not in known:
            raise ValueError(f"{target}: path {root!r} is not {where}; known: {', '.join(sorted(known)) or 'none'}")


def _check_telemetry(spec: TelemetrySpec | None, known: set[str], where: str) -> None:
    for stream, readings in (spec or {}).items():
        _check_sources(MappingSpec.model_validate(dict(readings.items())), known, f"{where} (telemetry {stream})")


# --------------------------------------------------------------------------- framing


class LineFraming(_Strict):
    """Text lines. ``\\r\\n`` and ``\\n`` terminators each accept either on input."""

    type: Literal["lines"] = "lines"
    terminator: str = Field("\r\n", min_length=1, max_length=8, description="Line terminator (sent after every line).")
    max_length: int = Field(
        8192,
        ge=16,
        le=16 * 1024 * 1024,
        description="Longest accepted line, bytes; longer ones are dropped and counted.",
    )
    encoding: str = Field("utf-8", description="Text encoding; undecodable lines are dropped and counted.")

    @field_validator("encoding")
    @classmethod
    def _codec(cls, value: str) -> str:
        try:
            codecs.lookup(value)
        except LookupError:
            raise ValueError(f"unknown encoding {value!r}") from None
        return value


class StructField(_Strict):
    """One packed field: a name and one struct item (``i``, ``H``, ``f``, ``8s``; ``4x`` padding has no name)."""

    name: str | None = Field(None, description="Field name the mapping reads (none for padding).")
    format: str = Field(..., description="One struct format item, without byte order.")


class BinaryFraming(_Strict):
    """Packed binary frames: length-prefixed (``header``) or fixed-size (no header), decoded by struct.

    The body is either ``fields`` (with ``byte_order``) or ``format`` + ``names``.
    """

    type: Literal["binary"]
    header: str | None = Field(
        None, description="Struct format of the length header (e.g. '!H'); none: fixed-size frames."
    )
    header_names: list[str] = Field(default_factory=list, description="Names of the header values (default: 'length').")
    length: str | int = Field(0, description="The header value that holds the length: its name or index.")
    length_includes_header: bool = Field(False, description="Whether that length counts the header itself.")
    max_length: int = Field(65536, ge=1, le=16 * 1024 * 1024, description="Longest accepted body, bytes.")
    byte_order: Literal["<", ">", "!", "=", "@"] = Field("<", description="Byte order of the body fields.")
    fields: list[StructField] | None = Field(None, description="The body, field by field.")
    format: str | None = Field(None, description="The body as one struct format (with byte order), with 'names'.")
    names: list[str] | None = Field(None, description="Names of the values of 'format', in order ('_' skips one).")

    _body: struct.Struct = PrivateAttr()
    _names: tuple[str | None, ...] = PrivateAttr()
    _header: struct.Struct | None = PrivateAttr(None)
    _header_names: tuple[str, ...] = PrivateAttr(())
    _length_index: int = PrivateAttr(0)

    @model_validator(mode="after")
    def _layout(self) -> BinaryFraming:
        if (self.fields is None) == (self.format is None):
            raise ValueError("give the body as either 'fields' or 'format' (with 'names')")
        if self.fields is not None:
            fmt: str = self.byte_order
            names: list[str | None] = []
            for f in self.fields:
                n = _count(self.byte_order + f.format, f"field {f.name or f.format!r}")
                if n > 1:
                    raise ValueError(f"field {f.name!r}: format {f.format!r} holds {n} values; give one per field")
                if n == 1 and not f.name:
                    raise ValueError(f"field with format {f.format!r} needs a name")
                if n == 0 and f.name:
                    raise ValueError(f"field {f.name!r}: format {f.format!r} is padding and holds no value")
                fmt += f.format
                if n:
                    names.append(f.name)
        else:
            assert self.format is not None
            fmt = self.format if self.format[:1] in "<>!=@" else self.byte_order + self.format
            n = _count(fmt, "format")
            names = list(self.names or [])
            if len(names) != n:
                raise ValueError(f"format {self.format!r} holds {n} values but {len(names)} names are given")
        self._body = struct.Struct(fmt)
        self._names = tuple(None if nm == "_" else nm for nm in names)
        if self.header is not None:
            self._header = struct.Struct(self.header)
            hn = _count(self.header, "header")
            self._header_names = tuple(self.header_names or (["length"] if hn == 1 else []))
            if len(self._header_names) != hn:
                raise ValueError(f"header {self.header!r} holds {hn} values; name them all in 'header_names'")
            if isinstance(self.length, int):
                if not 0 <= self.length < hn:
                    raise ValueError(f"length index {self.length} is outside the header's {hn} values")
                self._length_index = self.length
            elif self.length in self._header_names:
                self._length_index = self._header_names.index(self.length)
            else:
                raise ValueError(f"length {self.length!r} is not a header name ({', '.join(self._header_names)})")
            sample = self._header.unpack(bytes(self._header.size))[self._length_index]
            if isinstance(sample, bool) or not isinstance(sample, int):
                raise ValueError(f"header value {self._header_names[self._length_index]!r} is not an integer length")
        elif self.header_names:
            raise ValueError("'header_names' needs a 'header'")
        if self._body.size > self.max_length:
            raise ValueError(f"the body is {self._body.size} bytes, beyond max_length {self.max_length}")
        return self

    @property
    def value_names(self) -> set[str]:
        """Every name a frame mapping can read: body names and header names."""
        return {n for n in self._names if n} | set(self._header_names)


def _count(fmt: str, what: str) -> int:
    try:
        s = struct.Struct(fmt)
    except struct.error as exc:
        raise ValueError(f"bad struct {what} {fmt!r}: {exc}") from None
    return len(s.unpack(bytes(s.size)))


def _framing_type(value: Any) -> Any:
    if isinstance(value, dict) and "type" not in value:
        return {**value, "type": "lines"}
    return value


Framing = Annotated[LineFraming | BinaryFraming, Field(discriminator="type")]


# --------------------------------------------------------------------------- session


class ScriptStep(_Strict):
    """One login step: wait for a line (or prompt) matching ``expect``, or ``send`` a line.

    What is sent is held as a secret (never logged, never printed): give it as
    ``${ENV_VAR}``, substituted when the config loads.
    """

    expect: str | None = Field(None, description="Regex a line (or an unterminated prompt) must match.")
    send: SecretStr | None = Field(None, description="Line to send (a secret: use ${ENV_VAR}).")
    timeout: float | None = Field(None, gt=0, description="Seconds for this 'expect' (default: the session's).")

    @model_validator(mode="after")
    def _one(self) -> ScriptStep:
        if (self.expect is None) == (self.send is None):
            raise ValueError("a step has exactly one of 'expect' or 'send'")
        if self.expect is not None:
            _regex(self.expect, "expect regex")
        if self.timeout is not None and self.send is not None:
            raise ValueError("'timeout' only applies to an 'expect' step")
        return self


class KeepaliveConfig(_Strict):
    """Keeping a quiet connection alive, and noticing when it is dead."""

    send: str | None = Field(None, description="Line sent every 'period' (e.g. 'echo').")
    period: float = Field(30.0, gt=0, description="Seconds between keepalive lines; also the TCP keepalive idle time.")
    tcp: bool = Field(True, description="Enable TCP keepalive probes on the socket.")
    idle_timeout: float | None = Field(None, gt=0, description="Nothing received for this long: reconnect.")


class SessionConfig(_Strict):
    """How a connection is opened and kept: the login script, keepalive, timeouts."""

    connect_timeout: float = Field(5.0, gt=0, description="Seconds to open the TCP connection.")
    timeout: float = Field(5.0, gt=0, description="Default seconds per 'expect' step, and per blocked write.")
    login: list[ScriptStep] = Field(default_factory=list, description="Steps run after connecting, in order.")
    fail: list[str] = Field(
        default_factory=list,
        description="Regexes that, during the login, mean it was refused (e.g. 'Invalid password').",
    )
    keepalive: KeepaliveConfig = Field(default_factory=KeepaliveConfig)

    _fail: list[re.Pattern[str]] = PrivateAttr(default_factory=list)

    @field_validator("fail", mode="before")
    @classmethod
    def _many(cls, value: Any) -> Any:
        return _one_or_many(value)

    @model_validator(mode="after")
    def _compile(self) -> SessionConfig:
        self._fail = [_regex(p, "fail regex") for p in self.fail]
        return self


# --------------------------------------------------------------------------- data


class PollConfig(_Strict):
    """A query sent on a period; its reply is collected until ``until`` matches, ``count`` lines came, a
    ``quiet`` gap, or ``timeout``, whichever is first."""

    send: str = Field(..., min_length=1, description="The query line (e.g. 'status').")
    period: float = Field(1.0, gt=0, description="Seconds between queries.")
    until: str | None = Field(None, description="Regex of the reply's last line.")
    quiet: float | None = Field(
        None,
        gt=0,
        description="The reply ends after this many seconds without a line (default 0.25 without 'until' or 'count').",
    )
    count: int | None = Field(None, ge=1, description="The reply ends after this many lines (or frames).")
    timeout: float = Field(5.0, gt=0, description="The reply ends after this long; no line at all is a failure.")

    _until: re.Pattern[str] | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _compile(self) -> PollConfig:
        if self.until is not None:
            self._until = _regex(self.until, "until regex")
        elif self.quiet is None and self.count is None:
            self.quiet = 0.25
        return self


class LinePattern(_Strict):
    """Lines matching ``match`` (searched, so anchor with ``^``) feed its named groups to the mappings.

    The document a mapping reads is the match's named groups plus ``line``
    (the whole line).
    """

    match: str = Field(..., description="Regex; its named groups are the fields the mapping reads.")
    state: StateMapping | None = Field(None, description="Mapping from the groups to RobotState fields.")
    telemetry: TelemetrySpec | None = Field(None, description="Telemetry streams from the groups.")

    _regex: re.Pattern[str] = PrivateAttr()

    @model_validator(mode="after")
    def _compile(self) -> LinePattern:
        self._regex = _regex(self.match)
        if self.state is None and not self.telemetry:
            raise ValueError("a pattern needs a 'state' or 'telemetry' mapping")
        known = {*self._regex.groupindex, "line"}
        _check_sources(self.state, known, "a group of the pattern")
        _check_telemetry(self.telemetry, known, "a group of the pattern")
        return self


class FrameMapping(_Strict):
    """What every decoded binary frame feeds (its document: the named struct values)."""

    state: StateMapping | None = Field(None, description="Mapping from the frame's fields to RobotState.")
    telemetry: TelemetrySpec | None = Field(None, description="Telemetry streams from the frame's fields.")


class CommandSpec(_Strict):
    """How one action becomes a line, and which lines decide its reply.

    Patterns are regexes that may hold ``${...}`` fields of the command
    (``Arrived at ${goal}``); filled values are regex-escaped. Outcome order per
    line: rejected, failed, succeeded, accepted. With no ``succeeded`` (and no
    ``accepted``) pattern the command succeeds once its line is written.
    """

    send: Template = Field(..., description="Line template, e.g. 'goto ${goal}'.")
    succeeded: list[str] = Field(default_factory=list, description="Patterns of success.")
    failed: list[str] = Field(default_factory=list, description="Patterns of failure (reply 'failed').")
    rejected: list[str] = Field(default_factory=list, description="Patterns of refusal (reply 'rejected').")
    accepted: list[str] = Field(
        default_factory=list,
        description="Patterns of acceptance: the reply at timeout is 'accepted', not 'timeout' "
        "(or at once, without 'succeeded').",
    )
    timeout: float = Field(30.0, gt=0, description="Seconds to wait for an outcome.")
    busy: Literal["preempt", "reject"] = Field(
        "preempt", description="While another command is outstanding: take over (it replies 'failed') or refuse."
    )

    @model_validator(mode="before")
    @classmethod
    def _short(cls, value: Any) -> Any:
        return {"send": value} if isinstance(value, str) else value

    @field_validator("succeeded", "failed", "rejected", "accepted", mode="before")
    @classmethod
    def _many(cls, value: Any) -> Any:
        return _one_or_many(value)

    @field_validator("succeeded", "failed", "rejected", "accepted")
    @classmethod
    def _patterns(cls, value: list[str]) -> list[str]:
        return [_regex_template(v) for v in value]

    @field_validator("send")
    @classmethod
    def _text(cls, value: Any) -> Any:
        if not isinstance(value.source, str):
            raise ValueError("'send' is one line of text")
        return value


# --------------------------------------------------------------------------- roles


class RobotEntry(_Strict):
    """One robot: its id, and where to dial it (client mode) or where it dials in from (server mode)."""

    id: str = Field(..., pattern=_ID_RE, description="Robot id on the bus.")
    host: str | None = Field(
        None,
        description="Client mode: the host to dial. Server mode: the address or network (10.0.0.0/24) the robot "
        "dials in from; a handshake line claiming its id from anywhere else is refused.",
    )
    port: int | None = Field(None, ge=1, le=65535, description="Port to dial (client mode).")


class ListenConfig(_Strict):
    """Where robots dial in (server mode)."""

    host: str = Field("127.0.0.1", description="Address to bind (loopback by default).")
    port: int = Field(..., ge=0, le=65535, description="Port to listen on (0: any free one).")


class IdentifyConfig(_Strict):
    """How a robot that dialed in is recognized: its peer address, or a handshake line."""

    peers: dict[str, str] = Field(default_factory=dict, description="Peer 'host' or 'host:port' -> robot id.")
    line: str | None = Field(None, description="Regex of a line the robot sends first, with a (?P<robot_id>...) group.")
    timeout: float = Field(10.0, gt=0, description="Seconds to wait for the handshake line.")
    max_pending: int = Field(
        64,
        ge=1,
        le=65536,
        description="Connections waiting for their handshake line at once; past it the one waiting longest is "
        "closed (connections that never say who they are cannot use up the gateway's file descriptors).",
    )
    insecure: bool = Field(
        False,
        description="Let the login send its secrets to robots identified by the handshake line alone (no "
        "robots[].host or identify.peers entry saying where they dial in from): anyone who sends a robot's "
        "line is sent them. Only on a closed test network.",
    )

    _line: re.Pattern[str] | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _compile(self) -> IdentifyConfig:
        for peer, rid in self.peers.items():
            if not re.match(_ID_RE, rid):
                raise ValueError(f"peers[{peer!r}]: bad robot id {rid!r}")
        if self.line is not None:
            self._line = _regex(self.line, "identify regex")
            if "robot_id" not in self._line.groupindex:
                raise ValueError("the identify regex needs a (?P<robot_id>...) group")
        return self


class TcpConfig(ConnectorConfig):
    """Robots over TCP: line (ARCL-style) or packed binary protocols, as a client or a server."""

    type: Literal["tcp"] = "tcp"
    mode: Literal["client", "server"] = Field("client", description="client: dial each robot; server: robots dial in.")
    robots: list[RobotEntry] = Field(
        default_factory=list, description="The robots (server mode: those allowed; none listed = any identified one)."
    )
    listen: ListenConfig | None = Field(None, description="Server mode: where to listen.")
    identify: IdentifyConfig = Field(default_factory=IdentifyConfig, description="Server mode: who dialed in.")
    framing: Annotated[Framing, Field(default_factory=LineFraming, description="Lines or binary frames.")]
    session: SessionConfig = Field(default_factory=SessionConfig, description="Connection, login, keepalive.")
    poll: list[PollConfig] = Field(default_factory=list, description="Queries sent on a period.")
    patterns: list[LinePattern] = Field(default_factory=list, description="Line patterns and what they feed.")
    frames: FrameMapping | None = Field(None, description="Binary framing: what each frame feeds.")
    coalesce: bool = Field(
        True,
        description="Lines that arrive together (one read) make one state update; "
        "false: one per line. Commands and telemetry see every line.",
    )
    commands: dict[str, CommandSpec] = Field(default_factory=dict, description="Action name -> command.")
    command_errors: list[str] = Field(
        default_factory=list,
        description="Patterns that reject the outstanding command when the "
        "error line is its reply, not a keepalive's or a poll's "
        "(e.g. '^CommandError:').",
    )

    _claim_from: dict[str, list[_Network]] = PrivateAttr(default_factory=dict)

    @field_validator("framing", mode="before")
    @classmethod
    def _default_type(cls, value: Any) -> Any:
        return _framing_type(value)

    @field_validator("command_errors", mode="before")
    @classmethod
    def _many(cls, value: Any) -> Any:
        return _one_or_many(value)

    @field_validator("command_errors")
    @classmethod
    def _patterns(cls, value: list[str]) -> list[str]:
        return [_regex_template(v) for v in value]

    @model_validator(mode="after")
    def _roles(self) -> TcpConfig:
        ids = [r.id for r in self.robots]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"robot ids listed twice: {', '.join(dupes)}")
        if self.mode == "client":
            if not self.robots:
                raise ValueError("client mode needs 'robots' with a host and port each")
            missing = [r.id for r in self.robots if r.host is None or r.port is None]
            if missing:
                raise ValueError(f"client mode: robots {', '.join(missing)} need a 'host' and a 'port'")
            if self.listen is not None:
                raise ValueError("'listen' is for server mode (mode: server)")
        else:
            if self.listen is None:
                raise ValueError("server mode needs 'listen' (host and port)")
            ident = self.identify
            if not ident.peers and ident.line is None:
                raise ValueError("server mode needs 'identify' with 'peers' or a handshake 'line'")
            if self.robots:
                unknown = sorted(set(ident.peers.values()) - set(ids))
                if unknown:
                    raise ValueError(f"identify.peers names robots that are not listed: {', '.join(unknown)}")
        return self

    @model_validator(mode="after")
    def _claims(self) -> TcpConfig:
        """Server mode: where each robot may dial in from, and no login secret for a claim from anywhere."""
        if self.mode != "server":
            return self
        problems: list[tuple[tuple[Any, ...], str, Any]] = []
        claim_from: dict[str, list[_Network]] = {}
        for i, entry in enumerate(self.robots):
            if entry.host is None:
                continue
            net = _network(entry.host)
            if net is None:
                claim_from.setdefault(entry.id, [])  # refused below already: no second problem for it
                problems.append(
                    (
                        ("robots", i, "host"),
                        f"server mode: {entry.host!r} is not an IP address or network (the address robot "
                        f"{entry.id!r} dials in from, compared with the peer's; e.g. 10.0.0.21 or 10.0.0.0/24)",
                        entry.host,
                    )
                )
            else:
                claim_from.setdefault(entry.id, []).append(net)
        for key, rid in self.identify.peers.items():
            if (net := _peer_host(key)) is not None:
                claim_from.setdefault(rid, []).append(net)
        self._claim_from = claim_from
        if self.identify.line is not None and self._login_sends() and not self.identify.insecure:
            fix = "or identify.insecure: true on a closed test network"
            if not self.robots:
                problems.append(
                    (
                        ("identify", "line"),
                        "the login sends a secret to whoever sends this line, from anywhere: list the robots with "
                        f"the address each dials in from (robots[].host, or identify.peers), {fix}",
                        self.identify.line,
                    )
                )
            for i, entry in enumerate(self.robots):
                if entry.id not in claim_from:
                    problems.append(
                        (
                            ("robots", i),
                            f"the login sends a secret to whoever claims robot {entry.id!r} by the handshake line, "
                            f"from anywhere: give its 'host' (the address or network it dials in from), {fix}",
                            entry.id,
                        )
                    )
        if problems:
            raise located_error(problems, "tcp server")
        return self

    def _login_sends(self) -> bool:
        # every sent line is held as a secret (a password, a user name): which came from ${ENV} is not known here
        return any(step.send is not None for step in self.session.login)

    def may_claim(self, robot_id: str, host: str) -> bool:
        """Server mode: whether a handshake line claiming ``robot_id`` is accepted from the peer ``host``
        (a robot with no ``robots[].host`` nor ``identify.peers`` entry may dial in from anywhere)."""
        nets = self._claim_from.get(robot_id)
        if nets is None:
            return True
        addr = peer_address(host)
        return addr is not None and any(addr in net for net in nets)

    def config_warnings(self) -> list[str]:
        """``identify.insecure`` letting the login's secrets go to a claim from anywhere."""
        if self.identify.insecure and self._login_sends() and self.claims_from_anywhere:
            return ["identify.insecure: the login's secrets go to anyone who sends a robot's handshake line"]
        return []

    @property
    def claims_from_anywhere(self) -> bool:
        """Server mode: whether some robot may be claimed by the handshake line from any address."""
        if self.mode != "server" or self.identify.line is None:
            return False
        return not self.robots or any(entry.id not in self._claim_from for entry in self.robots)

    @model_validator(mode="after")
    def _encodable(self) -> TcpConfig:
        encoding = "latin-1" if isinstance(self.framing, BinaryFraming) else self.framing.encoding
        sends = [("poll", p.send) for p in self.poll]
        sends += [("session.keepalive.send", self.session.keepalive.send or "")]
        sends += [("session.login", s.send.get_secret_value()) for s in self.session.login if s.send is not None]
        # binary framing writes the bytes as they are (no terminator): a 0x0a byte is just a byte there
        breaks = () if isinstance(self.framing, BinaryFraming) else ("\n", "\r", self.framing.terminator)
        for where, text in sends:
            try:
                text.encode(encoding)
            except UnicodeEncodeError:
                raise ValueError(f"{where}: a line that is not {encoding} text") from None
            if any(b in text for b in breaks):  # a password read from a file with its newline, say
                raise ValueError(f"{where}: a line holding a line break or the terminator (the robot reads two)")
        return self

    @model_validator(mode="after")
    def _framing_fits(self) -> TcpConfig:
        if isinstance(self.framing, BinaryFraming):
            if self.patterns or self.commands or self.command_errors:
                raise ValueError("binary framing takes 'frames', not line 'patterns' or 'commands'")
            if self.frames is None:
                raise ValueError("binary framing needs 'frames' (what each decoded frame feeds)")
            if any(step.expect is not None for step in self.session.login) or self.session.fail:
                raise ValueError("binary framing: the login can only 'send'")
            if any(p.until is not None for p in self.poll):
                raise ValueError("binary framing: a poll reply ends on 'quiet' or 'timeout', not 'until'")
            if self.mode == "server" and self.identify.line is not None:
                raise ValueError("binary framing: identify robots by 'peers', not a handshake line")
            known = self.framing.value_names
            _check_sources(self.frames.state, known, "a field of the frame")
            _check_telemetry(self.frames.telemetry, known, "a field of the frame")
        elif self.frames is not None:
            raise ValueError("'frames' is for binary framing; lines feed 'patterns'")
        return self
