"""The fleetmesh common schema: every message that crosses the bus.

All quantities are SI: metres, radians, seconds, metres per second, radians per
second; battery charge in percent (0-100); timestamps are timezone-aware UTC.
Every model carries ``schema_version`` so consumers can refuse what they do not
understand. Every number is finite: NaN and infinities are refused wherever
they appear (in free-form ``extra`` and ``params`` too), and so are integers
too large for a double, so nothing that JSON cannot write (or that its
readers would turn into an infinity) reaches the bus or a robot. A custom
action's ``params`` hold no text that reads as such a number either.
"""

from __future__ import annotations

import base64
import enum
import math
import sys
import zlib
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    model_validator,
)

SCHEMA_VERSION: Literal["1.0"] = "1.0"

MAX_FREE_DEPTH = 32
"""Deepest nesting of the free-form ``extra`` and ``params`` values."""

MAX_GRID_CELLS = 100_000_000
"""Most cells (``width * height``) an :class:`OccupancyGrid` may have: 100 MB of cells."""


def utcnow() -> datetime:
    """The current time as an aware UTC datetime."""
    return datetime.now(UTC)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, use_enum_values=False, allow_inf_nan=False)


_FLOAT_MAX = sys.float_info.max


def _double_sized(value: int) -> int:
    """Refuse an integer no double can hold: most JSON readers would make it an infinity."""
    if not -_FLOAT_MAX <= value <= _FLOAT_MAX:
        raise ValueError(f"an integer of {len(str(abs(value)))} digits is not a finite number")
    return value


DoubleInt = Annotated[int, AfterValidator(_double_sized)]
"""An integer within the range of a double (about ±1.8e308)."""
Reason = Annotated[str, AfterValidator(lambda value: value[:500])]
"""A reason in words, cut at 500 characters: it is carried on into replies, logs and pages."""


_NON_FINITE_WORDS = frozenset({"nan", "inf", "infinity"})


def _reads_as_non_finite(text: str) -> bool:
    """Whether a robot's number parser could read ``text`` as NaN or an infinity: ``nan``, ``inf``,
    ``Infinity`` (any case, signed, padded; C's ``nan(...)`` too), or a number past any double (``1e999``,
    ``0x1p2000``). A text protocol (a TCP line, a text payload) cannot tell such a text from the number."""
    word = text.strip().lower().lstrip("+-")
    if word in _NON_FINITE_WORDS or word.startswith("nan("):
        return True
    if not word or not (word[0].isdigit() or word[0] == "."):
        return False
    try:
        return math.isinf(float.fromhex(text) if word.startswith("0x") else float(text))
    except OverflowError:
        return True
    except ValueError:
        return False


def _finite_tree(value: dict[str, Any], texts: bool = False) -> dict[str, Any]:
    """Refuse a non-finite float (or an integer past any double) anywhere inside a free-form value, with
    ``texts`` a text that reads as one too, and nesting past MAX_FREE_DEPTH (walked without recursion: the
    value may come straight from a robot)."""
    # the common case in one pass: a flat object of texts, booleans and finite numbers (anything else,
    # a nested value or one refused, takes the walk, which says what is wrong)
    for v in value.values():
        t = type(v)
        if t is str:
            if not texts or not _reads_as_non_finite(v):
                continue
        elif t is bool or v is None:
            continue
        elif t is float:
            if v - v == 0.0:  # false for a NaN or an infinity
                continue
        elif t is int and -_FLOAT_MAX <= v <= _FLOAT_MAX:
            continue
        break
    else:
        return value
    stack: list[tuple[Any, int, str]] = [(value, 1, "")]
    while stack:
        node, depth, where = stack.pop()
        if isinstance(node, float):
            if not math.isfinite(node):
                raise ValueError(f"{where}{node} is not a finite number")
        elif isinstance(node, int) and not isinstance(node, bool):
            _double_sized(node)
        elif isinstance(node, str):
            if texts and _reads_as_non_finite(node):
                raise ValueError(f"{where}the text {node[:40]!r} reads as a number that is not a finite number")
        elif isinstance(node, dict | list | tuple):
            if depth > MAX_FREE_DEPTH:
                raise ValueError(f"nested deeper than {MAX_FREE_DEPTH} levels")
            items = node.items() if isinstance(node, dict) else enumerate(node)
            stack.extend((v, depth + 1, f"{where[:-2]}{'.' if where else ''}{str(k)[:40]}: ") for k, v in items)
    return value


FreeForm = Annotated[dict[str, Any], AfterValidator(_finite_tree)]
"""A free-form JSON object: any keys and values, but finite numbers and bounded nesting."""

CommandParams = Annotated[dict[str, Any], AfterValidator(lambda v: _finite_tree(v, texts=True))]
"""A custom action's free-form parameters: as :data:`FreeForm`, and no text that reads as a number that is
not finite (``"nan"``, ``"-Infinity"``, ``"1e999"``): a connector fills params into text (a TCP line, a text
payload) where the robot reads a number."""


class Pose(_Model):
    """A planar pose in a named frame."""

    x: float = Field(0.0, description="Position along x, metres.")
    y: float = Field(0.0, description="Position along y, metres.")
    theta: float = Field(0.0, description="Heading, radians, counter-clockwise from +x.")
    frame_id: str | None = Field(None, description="Map or frame the pose is expressed in.")


class Velocity(_Model):
    """Planar velocity in the robot frame."""

    linear: float = Field(0.0, description="Forward speed, metres per second.")
    lateral: float = Field(0.0, description="Sideways speed, metres per second (holonomic bases).")
    angular: float = Field(0.0, description="Yaw rate, radians per second.")


class Battery(_Model):
    """Battery condition."""

    percent: float | None = Field(None, ge=0, le=100, description="State of charge, percent 0-100.")
    charging: bool | None = Field(None, description="True while charging.")
    voltage: float | None = Field(None, description="Pack voltage, volts, when known.")


class OperationalState(enum.StrEnum):
    """Operational state: the union of MassRobotics ``operationalState`` and Open-RMF ``RobotMode``."""

    IDLE = "idle"
    MOVING = "moving"
    CHARGING = "charging"
    DOCKING = "docking"
    PAUSED = "paused"
    WAITING = "waiting"
    MANUAL = "manual"
    ERROR = "error"
    EMERGENCY_STOP = "emergency_stop"
    OFFLINE = "offline"
    UNKNOWN = "unknown"


class Severity(enum.StrEnum):
    """How serious an error is."""

    INFO = "info"
    WARNING = "warning"
    FATAL = "fatal"


class RobotError(_Model):
    """An error or warning the robot reports."""

    code: str = Field(..., description="Vendor error code or type.")
    severity: Severity = Field(Severity.WARNING, description="info, warning or fatal.")
    message: str = Field("", description="Human-readable description.")


class RobotState(_Model):
    """The normalized state of one robot at one instant."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    robot_id: str = Field(..., description="Robot identifier, unique within its fleet.")
    fleet: str = Field(..., description="Fleet the robot belongs to.")
    vendor: str | None = Field(None, description="Manufacturer.")
    model: str | None = Field(None, description="Robot model.")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the state was observed, UTC.")
    pose: Pose | None = Field(None, description="Current pose, metres and radians.")
    site_pose: Pose | None = Field(
        None,
        description="The pose in the site frame (``frame_id`` = the site), added by the gateway once the "
        "robot's map is registered; absent while it is not (never guessed).",
    )
    velocity: Velocity | None = Field(None, description="Current velocity, m/s and rad/s.")
    battery: Battery | None = Field(None, description="Battery condition.")
    operational_state: OperationalState = Field(OperationalState.UNKNOWN, description="What the robot is doing.")
    errors: list[RobotError] = Field(default_factory=list, description="Active errors and warnings.")
    task_id: str | None = Field(None, description="Current task, order or mission id.")
    extra: FreeForm = Field(default_factory=dict, description="Vendor fields with no home in the schema.")


class Reading(_Model):
    """One named measurement."""

    name: str = Field(..., description="What is measured, e.g. 'pm2_5' or 'temperature'.")
    value: float | DoubleInt | bool | str | None = Field(..., description="The value, in ``unit``.")
    unit: str | None = Field(None, description="Unit symbol (SI or UCUM), e.g. 'degC', 'ug/m3', '%'.")


class Telemetry(_Model):
    """Named readings from a robot or a sensor (a sensor is a first-class device)."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    robot_id: str = Field(..., description="Device identifier, unique within its fleet.")
    fleet: str = Field(..., description="Fleet the device belongs to.")
    name: str = Field(..., description="Telemetry stream name (the last key segment).")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the readings were taken, UTC.")
    readings: list[Reading] = Field(default_factory=list, description="The readings.")


class MoveTo(_Model):
    """Drive to a pose."""

    type: Literal["move_to"] = Field("move_to", description="Action discriminator.")
    pose: Pose = Field(..., description="Target pose, metres and radians.")


class MoveToGoal(_Model):
    """Drive to a goal the robot knows by name."""

    type: Literal["move_to_goal"] = Field("move_to_goal", description="Action discriminator.")
    goal: str = Field(..., description="Named goal, station or node id.")


class Waypoint(_Model):
    """One stop of a route: a pose, a node the robot knows by id, or both."""

    node_id: str | None = Field(None, min_length=1, description="Node or station id, when the stop has one.")
    pose: Pose | None = Field(None, description="Where the stop is, metres and radians.")

    @model_validator(mode="after")
    def _somewhere(self) -> Waypoint:
        if self.node_id is None and self.pose is None:
            raise ValueError("a waypoint needs a node_id, a pose or both")
        return self


class FollowRoute(_Model):
    """Drive through several stops in order; done when the last one is reached."""

    type: Literal["follow_route"] = Field("follow_route", description="Action discriminator.")
    waypoints: list[Waypoint] = Field(..., min_length=1, max_length=1000, description="The stops, in order.")


class InitPosition(_Model):
    """Tell the robot where it is (localize it)."""

    type: Literal["init_position"] = Field("init_position", description="Action discriminator.")
    pose: Pose = Field(..., description="The robot's pose, metres and radians.")
    node_id: str | None = Field(None, min_length=1, description="The node the robot stands on, when known.")


class Teleop(_Model):
    """Command a velocity for a short time."""

    type: Literal["velocity"] = Field("velocity", description="Action discriminator.")
    linear: float = Field(0.0, description="Forward speed, m/s.")
    angular: float = Field(0.0, description="Yaw rate, rad/s.")
    duration: float = Field(0.5, gt=0, description="How long to apply it, seconds.")


class Pause(_Model):
    """Pause the current task."""

    type: Literal["pause"] = Field("pause", description="Action discriminator.")


class Resume(_Model):
    """Resume after a pause."""

    type: Literal["resume"] = Field("resume", description="Action discriminator.")


class Cancel(_Model):
    """Cancel the current task."""

    type: Literal["cancel"] = Field("cancel", description="Action discriminator.")


class Dock(_Model):
    """Go to the charger."""

    type: Literal["dock"] = Field("dock", description="Action discriminator.")
    station: str | None = Field(None, description="Charging station, if the robot needs one named.")


class Custom(_Model):
    """A vendor action by name."""

    type: Literal["custom"] = Field("custom", description="Action discriminator.")
    name: str = Field(..., description="Action name, as the connector's config knows it.")
    params: CommandParams = Field(
        default_factory=dict,
        description="Action parameters: finite numbers, and no text that reads as NaN or an infinity ('nan', '1e999').",
    )


Action = Annotated[
    MoveTo | MoveToGoal | Teleop | Pause | Resume | Cancel | Dock | Custom | FollowRoute | InitPosition,
    Field(discriminator="type"),
]

ACTION_NAMES: tuple[str, ...] = (
    "move_to",
    "move_to_goal",
    "velocity",
    "pause",
    "resume",
    "cancel",
    "dock",
    "custom",
    "follow_route",
    "init_position",
)


def action_name(action: BaseModel) -> str:
    """The name connectors key command templates by: the type, or a custom action's own name."""
    if isinstance(action, Custom):
        return action.name
    return str(getattr(action, "type", ""))


class Command(_Model):
    """A request for one robot to do something."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    id: str = Field(..., min_length=1, description="Command id, unique per issuer; echoed in the reply.")
    robot_id: str = Field(..., description="Target robot.")
    fleet: str = Field(..., description="Target robot's fleet.")
    action: Action = Field(..., description="What to do.")
    issuer: str | None = Field(None, description="Platform id of the sender; set by the gateway's router when known.")
    deadline: AwareDatetime | None = Field(None, description="Reply 'timeout' if not done by then, UTC.")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the command was issued, UTC.")


class CommandStatus(enum.StrEnum):
    """Outcome of a command."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    TIMEOUT = "timeout"
    UNREACHABLE = "unreachable"


class CommandReply(_Model):
    """The answer to one Command."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    id: str = Field(..., description="The command's id.")
    robot_id: str | None = Field(None, description="The target robot.")
    fleet: str | None = Field(None, description="The target robot's fleet.")
    status: CommandStatus = Field(..., description="accepted, rejected, succeeded, failed, timeout or unreachable.")
    message: str = Field("", description="Why, in words; the robot's own message when it has one.")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the reply was made, UTC.")


class GridEncoding(enum.StrEnum):
    """How ``OccupancyGrid.data`` is encoded."""

    INT8_ZLIB_BASE64 = "int8+zlib+base64"


class OccupancyGrid(_Model):
    """An occupancy-grid map, in the ROS ``nav_msgs/OccupancyGrid`` convention.

    Cells are int8 row-major starting at the origin cell (row 0 is the lowest y):
    -1 unknown, 0 free, 100 occupied, values between are probabilities in percent.
    ``data`` holds those bytes zlib-compressed and base64-encoded; a grid has at most
    100,000,000 cells (``width * height``).
    """

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    map_id: str = Field(..., description="Map identifier.")
    robot_id: str | None = Field(None, description="Robot that built the map, if any.")
    fleet: str | None = Field(None, description="That robot's fleet.")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the map was last updated, UTC.")
    resolution: float = Field(..., gt=0, description="Cell size, metres per cell.")
    origin: Pose = Field(default_factory=Pose, description="Pose of cell (0, 0)'s outer corner in the world frame.")
    width: int = Field(..., ge=0, description="Cells along x.")
    height: int = Field(..., ge=0, description="Cells along y.")
    encoding: GridEncoding = Field(GridEncoding.INT8_ZLIB_BASE64, description="Encoding of ``data``.")
    data: str = Field(..., description="The cells, encoded as ``encoding`` says.")

    @model_validator(mode="after")
    def _bounded(self) -> OccupancyGrid:
        if self.width * self.height > MAX_GRID_CELLS:
            raise ValueError(f"a {self.width}x{self.height} grid is over {MAX_GRID_CELLS:,} cells")
        return self

    @classmethod
    def from_cells(cls, cells: bytes, **fields: Any) -> OccupancyGrid:
        """Build a grid from raw int8 cell bytes (row-major, row 0 lowest y)."""
        width, height = fields["width"], fields["height"]
        if len(cells) != width * height:
            raise ValueError(f"{len(cells)} cells for a {width}x{height} grid")
        data = base64.b64encode(zlib.compress(cells, 6)).decode("ascii")
        return cls(data=data, **fields)

    def cells(self) -> bytes:
        """The raw int8 cell bytes (row-major, row 0 lowest y).

        Raises ValueError when ``data`` does not decode to exactly ``width * height`` cells; it
        never inflates more than one cell past that (a few kB of zlib can hold gigabytes).
        """
        expected = self.width * self.height
        inflater = zlib.decompressobj()
        try:
            raw = inflater.decompress(base64.b64decode(self.data), expected + 1)
        except (ValueError, zlib.error) as exc:
            raise ValueError(f"grid {self.map_id!r}: data is not base64 zlib: {exc}") from None
        if len(raw) > expected:
            raise ValueError(f"grid {self.map_id!r}: more than {expected} cells for {self.width}x{self.height}")
        if not inflater.eof:
            raise ValueError(f"grid {self.map_id!r}: data is truncated ({len(raw)} cells decoded)")
        if len(raw) != expected:
            raise ValueError(f"grid {self.map_id!r}: {len(raw)} cells for {self.width}x{self.height}")
        return raw


class PresenceStatus(enum.StrEnum):
    """Whether a device is reachable."""

    ONLINE = "online"
    OFFLINE = "offline"


class Presence(_Model):
    """A device came online or went offline."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    robot_id: str = Field(..., description="Device identifier.")
    fleet: str = Field(..., description="Device's fleet.")
    status: PresenceStatus = Field(..., description="online or offline.")
    reason: Reason = Field("", description="Why, e.g. 'connected', '3 polls failed: timeout'.")
    connector: str | None = Field(None, description="Name of the connector that serves the device.")
    protocol: str | None = Field(None, description="Protocol the device speaks (rest, mqtt, tcp, modbus...).")
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When the change was noticed, UTC.")


class Transform2D(_Model):
    """A rigid planar transform: a point p of the source frame is ``R(theta) p + (x, y)`` in the target."""

    x: float = Field(0.0, description="Translation along the target's x, metres.")
    y: float = Field(0.0, description="Translation along the target's y, metres.")
    theta: float = Field(0.0, description="Rotation, radians, counter-clockwise.")


class RegistrationStatus(enum.StrEnum):
    """Whether a robot's map has a verified transform into the site frame."""

    REGISTERED = "registered"
    UNREGISTERED = "unregistered"


class RegistrationSource(enum.StrEnum):
    """Where a registration's transform comes from."""

    REFERENCE = "reference"
    """The robot's map is the site frame (the operator's reference or the first well-connected map)."""
    MERGED = "merged"
    """Found and verified by map merging."""
    PINNED = "pinned"
    """Given by the operator in config (a transform or anchor points); wins over merging."""
    PERSISTED = "persisted"
    """Restored from the last run, until merging confirms or replaces it."""


class SiteRegistration(_Model):
    """How one robot's map sits in a site frame; published by the site registration service."""

    schema_version: Literal["1.0"] = SCHEMA_VERSION
    site: str = Field(..., description="Site frame name (also the ``frame_id`` of site poses).")
    robot_id: str = Field(..., description="The robot whose map this is.")
    fleet: str = Field(..., description="That robot's fleet.")
    map_id: str | None = Field(None, description="The robot's map id the transform holds for.")
    status: RegistrationStatus = Field(..., description="registered or unregistered.")
    transform: Transform2D | None = Field(
        None, description="Robot map frame to site frame; present only when registered."
    )
    score: float | None = Field(None, ge=0, le=1, description="Verification score of the transform, 0-1.")
    source: RegistrationSource | None = Field(None, description="reference, merged, pinned or persisted.")
    since: AwareDatetime | None = Field(None, description="Since when this transform holds, UTC.")
    reason: Reason = Field(
        "",
        description="Why unregistered, or a warning on a registered one (e.g. a pinned "
        "transform the maps disagree with).",
    )
    timestamp: AwareDatetime = Field(default_factory=utcnow, description="When this was published, UTC.")


MESSAGES: dict[str, type[BaseModel]] = {
    "robot_state": RobotState,
    "telemetry": Telemetry,
    "command": Command,
    "command_reply": CommandReply,
    "occupancy_grid": OccupancyGrid,
    "presence": Presence,
    "site_registration": SiteRegistration,
}
"""Every bus message by its schema name (also the JSON Schema file name under ``schemas/``)."""
