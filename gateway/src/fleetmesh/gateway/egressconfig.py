"""The egress block's models, apart from the egress machinery: what a platform's ``egress:`` says.

A leaf module (pydantic and :mod:`fleetmesh.gateway.backoff` only), so that the platform config
(:mod:`fleetmesh.gateway.routing`) can name :class:`EgressConfig` without importing the egress
runtime, which itself needs the platform config.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from fleetmesh.gateway.backoff import BackoffConfig

__all__ = ["BufferConfig", "EgressConfig", "Stream"]

Stream = Literal["state", "presence", "telemetry", "map"]
_DEFAULT_STREAMS: list[Stream] = ["state", "presence"]


class BufferConfig(BaseModel):
    """The platform's disk buffer (one SQLite file in WAL mode)."""

    model_config = ConfigDict(extra="forbid")

    path: str | None = Field(
        None, description="SQLite file; relative paths are relative to the config file's folder "
                          "(default: fleetmesh-buffer/<gateway>-<platform>.sqlite there).")
    max_rows: int = Field(100_000, ge=1, description="At most this many messages kept for the platform.")
    max_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="At most this many payload bytes kept.")
    overflow: Literal["drop_oldest", "refuse_newest"] = Field(
        "drop_oldest", description="When full: drop the oldest messages, or refuse the newest (both counted).")
    flush_interval: float = Field(0.05, gt=0, le=5, description="Seconds new messages are gathered before a write.")
    batch: int = Field(200, ge=1, le=10_000, description="Messages per delivery.")


class EgressConfig(BaseModel):
    """Fields every egress block has; each egress plugin's ``Config`` extends this."""

    model_config = ConfigDict(extra="forbid")

    type: str = Field(..., description="Egress plugin type (mqtt, webhook).")
    source: Literal["local", "bus"] = Field(
        "local", description="local: this gateway's robots; bus: every robot on the bus (the union of all "
                             "gateways; configure such an egress on one gateway only).")
    streams: list[Stream] = Field(default_factory=lambda: list(_DEFAULT_STREAMS),
                                  description="What to re-publish: state, presence, telemetry, map.")
    buffer: BufferConfig = Field(default_factory=BufferConfig, description="The disk buffer.")
    backoff: BackoffConfig = Field(default_factory=lambda: BackoffConfig(initial=0.2, maximum=10.0),
                                   description="Pacing of delivery retries while the platform is away.")
