"""The merge report: JSON-serialisable pydantic models.

``MergeReport.model_dump(mode="json")`` gives plain JSON. Indices refer to the
order the maps were given in.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["LeftOut", "MapPlacement", "MergeReport", "MergedInfo", "PairReport", "WorldPose"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WorldPose(_Model):
    """A similarity in world terms: metres and radians."""

    x: float = Field(..., description="Translation along x, metres.")
    y: float = Field(..., description="Translation along y, metres.")
    yaw: float = Field(..., description="Rotation, radians, counter-clockwise.")
    scale: float = Field(1.0, description="Scale factor (1 when the resolutions are right).")


class MapPlacement(_Model):
    """Where one input map went."""

    index: int = Field(..., description="Position of the map in the input.")
    name: str = Field("", description="The map's name.")
    merged: bool = Field(..., description="True when the map is part of the merged map.")
    reference: bool = Field(False, description="True for the map whose frame the merged map keeps.")
    pixel_transform: list[list[float]] | None = Field(
        None, description="2x3 matrix from the map's pixels (x=col, y=row) into the merged map's pixels."
    )
    world_transform: WorldPose | None = Field(
        None,
        description="Similarity taking the map's own world coordinates (per its origin) into the merged map's world frame.",
    )
    known_cells: int = Field(0, description="Known cells of the map.")


class PairReport(_Model):
    """One pair of maps, as estimated (``transform`` maps pixels of ``j`` into pixels of ``i``)."""

    i: int
    j: int
    name_i: str = ""
    name_j: str = ""
    matches: int = 0
    inliers: int = 0
    confidence: float = 0.0
    acceptance: float | None = None
    wall_agreement: float | None = None
    overlap_cells: int = 0
    scale: float | None = None
    rigid: bool = False
    accepted: bool = False
    used: bool = Field(False, description="True when the pair constrains the merged map.")
    residual_px: float | None = Field(None, description="RMS disagreement with the final poses, px.")
    reason: str = ""
    keypoints: tuple[int, int] = (0, 0)
    seconds: float = 0.0
    transform: list[list[float]] | None = None


class LeftOut(_Model):
    """An input that is not part of the merged map, and why."""

    index: int
    name: str = ""
    reason: str


class MergedInfo(_Model):
    """Geometry of the merged map."""

    width: int
    height: int
    resolution: float
    origin: tuple[float, float, float]
    known_cells: int


class MergeReport(_Model):
    """Everything a merge decided."""

    detector: str
    scale_mode: str
    fusion_rule: str
    inputs: int
    reference: int | None = Field(None, description="Index of the reference map.")
    merged: MergedInfo | None = None
    maps: list[MapPlacement] = Field(default_factory=list)
    pairs: list[PairReport] = Field(default_factory=list)
    left_out: list[LeftOut] = Field(default_factory=list)
    seconds: float = 0.0
    timings: dict[str, float] = Field(default_factory=dict)
