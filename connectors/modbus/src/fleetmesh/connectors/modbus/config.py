"""The ``modbus`` connector block: endpoints, timing, profiles and the devices that use them.

::

    - type: modbus
      fleet: agv
      period: 0.5                 # seconds between polls (0: back to back)
      timeout: 1.0
      profiles:
        agv-x: profiles/agv-x.yaml          # a file, or the profile inline
      devices:
        - {id: agv-1, host: 10.0.0.21, unit: 1, profile: agv-x}
        - {id: agv-2, host: 10.0.0.22, unit: 1, profile: agv-x}

A relative profile path is resolved against the config file's directory when
the loader passes it (``context={"config_dir": ...}``), else against the
working directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fleetmesh.connectors.modbus.profile import Profile, load_profile_file, located_error
from fleetmesh.gateway.sdk import ConnectorConfig

__all__ = ["DeviceConfig", "ModbusConfig"]

_ID_RE = r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$"


class DeviceConfig(BaseModel):
    """One Modbus device (a robot or a sensor)."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(..., pattern=_ID_RE, description="Robot id on the bus.")
    host: str = Field("127.0.0.1", min_length=1, description="Host name or address of the device (or its gateway).")
    port: int = Field(502, ge=1, le=65535, description="Modbus TCP port.")
    unit: int = Field(1, ge=0, le=255, description="Unit (device) id; devices behind one host:port share a connection.")
    profile: str = Field(..., description="A name under 'profiles', or the path of a profile file.")
    fleet: str | None = Field(None, pattern=_ID_RE, description="Fleet (default: the connector's).")
    period: float | None = Field(None, ge=0, description="Poll period for this device (default: the connector's).")


def _base_dir(info: ValidationInfo) -> Path | None:
    ctx = info.context if isinstance(info.context, dict) else {}
    if ctx.get("config_dir"):
        return Path(ctx["config_dir"])
    if ctx.get("config_path"):
        return Path(ctx["config_path"]).parent
    return None


def _is_path(text: str) -> bool:
    return text.endswith((".yaml", ".yml")) or "/" in text


class ModbusConfig(ConnectorConfig):
    """Modbus TCP devices polled through their profiles."""

    file_keys = ("profiles.*",)  # a profile file's errors name its own lines

    type: Literal["modbus"] = "modbus"
    period: float = Field(1.0, ge=0, description="Seconds between polls of each device (0: back to back).")
    timeout: float = Field(1.0, gt=0, description="Seconds to wait for a connection or a response.")
    retries: int = Field(0, ge=0, le=5, description="Resends of a request that timed out, before it fails.")
    profiles: dict[str, Profile] = Field(
        default_factory=dict, description="Profile name -> profile (inline) or the path of a profile file."
    )
    devices: list[DeviceConfig] = Field(..., min_length=1, description="The devices.")

    _device_profiles: list[Profile] = PrivateAttr(default_factory=list)

    @field_validator("profiles", mode="before")
    @classmethod
    def _load_files(cls, value: Any, info: ValidationInfo) -> Any:
        if not isinstance(value, dict):
            return value
        out: dict[Any, Any] = {}
        errors = []
        for name, item in value.items():
            if isinstance(item, str):
                try:
                    out[name] = load_profile_file(item, _base_dir(info))
                except ValueError as exc:
                    errors.append(((name,), str(exc), item))
            else:
                out[name] = item
        if errors:
            raise located_error(errors, "modbus profiles")
        return out

    @model_validator(mode="after")
    def _resolve_devices(self, info: ValidationInfo) -> ModbusConfig:
        errors: list[tuple[tuple[Any, ...], str, Any]] = []
        seen_ids: dict[tuple[str, str], int] = {}
        seen_units: dict[tuple[str, int, int], int] = {}
        for i, dev in enumerate(self.devices):
            profile = self.profiles.get(dev.profile)
            if profile is None and _is_path(dev.profile):
                try:
                    profile = load_profile_file(dev.profile, _base_dir(info))
                except ValueError as exc:
                    errors.append((("devices", i, "profile"), str(exc), dev.profile))
                    continue
            if profile is None:
                known = ", ".join(self.profiles) or "none"
                errors.append(
                    (
                        ("devices", i, "profile"),
                        f"no profile {dev.profile!r} (known: {known}; or give a .yaml path)",
                        dev.profile,
                    )
                )
                continue
            self._device_profiles.append(profile.compile())
            key = (dev.fleet or self.fleet, dev.id)
            if key in seen_ids:
                errors.append((("devices", i, "id"), f"id {dev.id!r} already used by devices[{seen_ids[key]}]", dev.id))
            seen_ids.setdefault(key, i)
            ukey = (dev.host, dev.port, dev.unit)
            if ukey in seen_units:
                errors.append(
                    (
                        ("devices", i, "unit"),
                        f"{dev.host}:{dev.port} unit {dev.unit} is already devices[{seen_units[ukey]}]",
                        dev.unit,
                    )
                )
            seen_units.setdefault(ukey, i)
        if errors:
            raise located_error(errors, "modbus devices")
        return self

    def device_profiles(self) -> list[tuple[DeviceConfig, Profile]]:
        """Every device with its compiled profile."""
        return list(zip(self.devices, self._device_profiles, strict=True))
