"""The ``massrobotics`` egress block: where the platform listens, and what the robots' identity reports say.

RobotState has no manufacturer serial number, footprint or speed limit; the
identity report needs them. They come, later over earlier, from

1. built-in defaults (manufacturerName: the robot's vendor, else its fleet;
   robotModel: its model, else ``unknown``; robotSerialNumber: its robot id),
2. ``identity:`` (every robot),
3. the first ``groups:`` entry whose ``robots`` patterns select the robot
   (its ``identity`` fields, then its ``mapping``: the shared mapping language
   over the robot's RobotState as JSON, ``$fleet`` and ``$robot_id`` in the
   context).
"""

from __future__ import annotations

import uuid
from typing import Any, Literal

from pydantic import AnyUrl, Field, SecretStr, field_validator

from fleetmesh.gateway.sdk import ConfigFile, EgressConfig, MappingSpec, StrictModel, check_selectors

__all__ = ["Envelope", "Identity", "IdentityGroup", "MassRoboticsEgressConfig"]


class Envelope(StrictModel):
    """A box, metres (baseRobotEnvelope, cargoMaxVolume)."""

    x: float = Field(..., gt=0, allow_inf_nan=False, description="Length, m.")
    y: float = Field(..., gt=0, allow_inf_nan=False, description="Width, m.")
    z: float | None = Field(None, ge=0, allow_inf_nan=False, description="Height, m.")


class Identity(StrictModel):
    """Fields of the identityReport (all optional here: unset ones fall back as the module docstring says)."""

    manufacturer_name: str | None = Field(None, min_length=1, max_length=200, description="manufacturerName.")
    robot_model: str | None = Field(None, min_length=1, max_length=200, description="robotModel.")
    robot_serial_number: str | None = Field(
        None, min_length=1, max_length=200, description="robotSerialNumber (default: the robot id)."
    )
    base_robot_envelope: Envelope | None = Field(
        None, description="baseRobotEnvelope, m (required by the standard; default 1 x 1 m)."
    )
    max_speed: float | None = Field(None, ge=0, allow_inf_nan=False, description="maxSpeed, m/s.")
    max_run_time: float | None = Field(None, ge=0, allow_inf_nan=False, description="maxRunTime, hours.")
    emergency_contact_information: str | None = Field(None, max_length=500, description="emergencyContactInformation.")
    charger_type: str | None = Field(None, max_length=200, description="chargerType.")
    support_vendor_name: str | None = Field(None, max_length=200, description="supportVendorName.")
    support_vendor_contact_information: str | None = Field(
        None, max_length=500, description="supportVendorContactInformation."
    )
    product_documentation: AnyUrl | None = Field(None, description="productDocumentation (a URI).")
    thumbnail_image: AnyUrl | None = Field(None, description="thumbnailImage (a URI of a PNG).")
    cargo_type: str | None = Field(None, max_length=200, description="cargoType.")
    cargo_max_volume: Envelope | None = Field(None, description="cargoMaxVolume, m.")
    cargo_max_weight: str | None = Field(
        None, max_length=100, description="cargoMaxWeight, kg (a string in the standard)."
    )


IDENTITY_FIELDS = frozenset(Identity.model_fields)


class IdentityGroup(Identity):
    """Identity fields of the robots some patterns select."""

    robots: list[str] = Field(..., min_length=1, description="<fleet>/<robot> patterns, as in a platform's read.")
    mapping: MappingSpec | None = Field(
        None,
        description="Identity fields (snake_case, as above) mapped from the robot's RobotState JSON, e.g. "
        "robot_serial_number: {path: extra.serial, default: ${robot_id}}.",
    )

    _check_robots = field_validator("robots")(classmethod(lambda cls, v: check_selectors(v)))

    @field_validator("mapping")
    @classmethod
    def _targets(cls, value: MappingSpec | None) -> MappingSpec | None:
        for target in value.root if value is not None else ():
            if target.split(".")[0] not in IDENTITY_FIELDS:
                raise ValueError(
                    f"mapping target {target!r} is not an identity field ({', '.join(sorted(IDENTITY_FIELDS))})"
                )
        return value


class MassRoboticsEgressConfig(EgressConfig):
    """A platform that receives MassRobotics AMR Interop identity and status reports over a WebSocket."""

    type: Literal["massrobotics"] = "massrobotics"
    url: str = Field(..., max_length=2000, description="The platform's WebSocket: ws:// or wss://.")
    headers: dict[str, SecretStr] = Field(
        default_factory=dict, description="Extra headers of the WebSocket handshake, e.g. Authorization (${ENV})."
    )
    ca_file: ConfigFile | None = Field(
        None, description="CA bundle that verifies a wss:// server (default: the system's)."
    )
    status_interval: float = Field(
        1.0,
        ge=0,
        le=3600,
        allow_inf_nan=False,
        description="Least seconds between two status reports of a robot (a change of "
        "operationalState or errorCodes is sent at once).",
    )
    open_timeout: float = Field(5.0, gt=0, le=300, allow_inf_nan=False, description="Seconds to open the WebSocket.")
    ack_timeout: float = Field(
        5.0,
        gt=0,
        le=300,
        allow_inf_nan=False,
        description="Seconds the platform has to answer the ping after each batch (what it "
        "answered is delivered; otherwise the batch is sent again).",
    )
    arrival_radius: float = Field(
        0.5,
        gt=0,
        le=100,
        allow_inf_nan=False,
        description="Metres within which a stop of the robot's move counts as reached "
        "(it leaves the status report's destinations and path).",
    )
    map_id: str = Field(
        "map",
        min_length=1,
        max_length=200,
        description="Map id of a robot pose that names no frame (it names the planarDatum).",
    )
    planar_datums: dict[str, uuid.UUID] = Field(
        default_factory=dict,
        description="planarDatum UUID of a site or map name (default: a UUID derived from "
        "the name, the same on every gateway).",
    )
    identity: Identity = Field(default_factory=Identity, description="Identity fields of every robot.")
    groups: list[IdentityGroup] = Field(
        default_factory=list, description="Identity fields of robot groups; the first whose patterns match applies."
    )

    @field_validator("url")
    @classmethod
    def _url(cls, value: str) -> str:
        if not value.startswith(("ws://", "wss://")):
            raise ValueError(f"bad WebSocket URL {value[:80]!r}: expected ws:// or wss://")
        return value

    @field_validator("streams")
    @classmethod
    def _streams(cls, value: list[Any]) -> list[Any]:
        if not set(value) <= {"state", "presence"}:
            raise ValueError("the massrobotics egress reports state and presence only")
        return value
