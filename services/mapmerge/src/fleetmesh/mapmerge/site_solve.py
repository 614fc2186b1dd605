"""From robot maps to groups of maps placed together, through the merge library's public API.

:func:`merge_groups` runs :func:`fleetmesh.mapmerge.merge.merge` and, because one merge
places only its largest connected group, merges what it left out again while those maps
still link among themselves: every group of linked maps comes out, each with every member's
transform from its own map frame into the group's frame and the verification score of the
pairs that placed it. Maps in no group come out with the reason.

:func:`solve_anchors` turns operator anchor points (robot-frame point, site-frame point) into a
rigid transform by least squares (2-D Kabsch, no scale).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from fleetmesh.mapmerge.grid import GridMap
from fleetmesh.mapmerge.merge import DEFAULT_DETECTOR, merge
from fleetmesh.mapmerge.report import MergeReport
from fleetmesh.schemas import Transform2D

__all__ = ["MAX_SCALE_ERROR", "Group", "GroupsResult", "Link", "map_extent", "merge_groups", "solve_anchors"]

AMBIGUOUS = "ambiguous"
"""How the merge's pair reasons start for a repetitive layout that aligns more than one way."""

MAX_SCALE_ERROR = 0.03
"""A map whose merge scale differs from 1 by more than this is not placed: its resolution is wrong,
and a rigid site transform would misplace it."""


@dataclass(frozen=True)
class Link:
    """One map as a merge placed it: ``transform`` takes the map's own frame into the group's frame."""

    name: str
    transform: Transform2D
    score: float


@dataclass
class Group:
    """Maps one merge placed together; ``reference`` is the map whose frame the group's frame is."""

    reference: str
    links: dict[str, Link] = field(default_factory=dict)
    merged: GridMap | None = None
    """The group's maps fused, in the group's frame."""


@dataclass
class GroupsResult:
    """Every group of linked maps, and why the other maps are in none."""

    groups: list[Group] = field(default_factory=list)
    problems: dict[str, str] = field(default_factory=dict)
    merges: int = 0
    seconds: float = 0.0


def _pair_score(acceptance: float | None, wall: float | None) -> float:
    return min(acceptance if acceptance is not None else 0.0, wall if wall is not None else 0.0)


def _problem(report: MergeReport, names: Sequence[str], k: int, reason: str) -> str:
    for pair in report.pairs:
        if k in (pair.i, pair.j) and pair.reason.startswith(AMBIGUOUS):
            other = names[pair.j if pair.i == k else pair.i]
            return f"ambiguous: against {other}: {pair.reason}"
    return f"not linked: {reason}"


def _group(report: MergeReport, names: Sequence[str], problems: dict[str, str]) -> Group | None:
    best: dict[int, float] = {}
    for pair in report.pairs:
        if pair.used:
            s = _pair_score(pair.acceptance, pair.wall_agreement)
            for k in (pair.i, pair.j):
                best[k] = max(best.get(k, 0.0), s)
    placed = [p for p in report.maps if p.merged and p.world_transform is not None]
    if len(placed) < 2 or report.reference is None:
        return None
    group = Group(reference=names[report.reference])
    for p in placed:
        w = p.world_transform
        assert w is not None
        if abs(w.scale - 1.0) > MAX_SCALE_ERROR:
            problems[names[p.index]] = (
                f"not placed: the merge scales it by {w.scale:.3f}; its resolution does not match the others'"
            )
            continue
        group.links[names[p.index]] = Link(
            names[p.index], Transform2D(x=w.x, y=w.y, theta=w.yaw), round(best.get(p.index, 0.0), 4)
        )
    return group if len(group.links) >= 2 and group.reference in group.links else None


def merge_groups(maps: Mapping[str, GridMap], *, detector: str = DEFAULT_DETECTOR, scale: str = "auto") -> GroupsResult:
    """Every group of linked maps among ``maps`` (by name), largest first; see the module doc."""
    out = GroupsResult()
    remaining = sorted(maps)
    if len(remaining) == 1:
        out.problems[remaining[0]] = "not linked: no other map to match yet"
    while len(remaining) >= 2:
        result = merge([maps[n] for n in remaining], detector=detector, scale=scale)
        out.merges += 1
        out.seconds += result.report.seconds
        report = result.report
        group = _group(report, remaining, out.problems)
        if group is not None:
            group.merged = result.merged
        left = [remaining[lo.index] for lo in report.left_out]
        for lo in report.left_out:
            out.problems[remaining[lo.index]] = _problem(report, remaining, lo.index, lo.reason)
        if group is None:  # the maps the merge did not leave out (its reference) linked to none either
            for k, name in enumerate(remaining):
                if name not in left and name not in out.problems:
                    out.problems[name] = _problem(report, remaining, k, "no other map matched it")
            break
        out.groups.append(group)
        left_idx = {lo.index for lo in report.left_out}
        if not any(p.accepted and p.i in left_idx and p.j in left_idx for p in report.pairs):
            break
        for name in left:  # merged again below
            out.problems.pop(name, None)
        remaining = left
    for group in out.groups:
        for name in group.links:
            out.problems.pop(name, None)
    return out


def map_extent(grid: GridMap) -> list[tuple[float, float]]:
    """The corners of the map's known cells, in the map's own frame (what a transform error displaces)."""
    known = np.argwhere(grid.cells >= 0)
    if known.size == 0:
        r0, c0, r1, c1 = 0, 0, grid.height - 1, grid.width - 1
    else:
        (r0, c0), (r1, c1) = known.min(axis=0), known.max(axis=0)
    corners = np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]], float)
    return [(float(x), float(y)) for x, y in grid.pixel_to_world(corners)]


def solve_anchors(pairs: Sequence[tuple[tuple[float, float], tuple[float, float]]]) -> tuple[Transform2D, float]:
    """The rigid transform taking each pair's first point (robot frame) closest to its second (site frame),
    and the RMS residual in metres.

    Raises:
        ValueError: fewer than two pairs, or the robot-frame (or the site) points all coincide.
    """
    if len(pairs) < 2:
        raise ValueError("anchor points: at least two pairs are needed")
    src = np.array([p[0] for p in pairs], float)
    dst = np.array([p[1] for p in pairs], float)
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("anchor points must be finite numbers")
    sc, dc = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - sc, dst - dc
    if float(np.abs(a).max()) < 1e-6:
        raise ValueError("anchor points: the robot-frame points must not all be the same")
    if float(np.abs(b).max()) < 1e-6:  # every rotation would fit as badly: none is to be guessed
        raise ValueError("anchor points: the site points must not all be the same")
    with np.errstate(over="ignore", invalid="ignore"):  # huge points: the residual says inf (or NaN)
        h = a.T @ b
        theta = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        t = dc - rot @ sc
        residual = float(np.sqrt(np.mean(np.sum((src @ rot.T + t - dst) ** 2, axis=1))))
    return Transform2D(x=float(t[0]), y=float(t[1]), theta=theta), residual
