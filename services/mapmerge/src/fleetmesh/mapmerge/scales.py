"""Candidate scale ratios of two maps whose resolutions say nothing (``scale="free"``).

The features of a map and of a copy enlarged 3x or more do not match at one detection scale
(the structure image is not scale-invariant: wall thickness and the distance field are in
pixels). The walls themselves still fix the alignment once the ratio is known, so a pair the
features cannot align is searched (:mod:`~fleetmesh.mapmerge.search`) at a few candidate
b -> a pixel scales estimated from structure both maps show in their own pixels: the mean
wall thickness (:func:`~fleetmesh.mapmerge.features.wall_thickness`), which grows linearly
with the image scale. (The width of the free space was tried too: the crops' different
rooms and unknown borders bias it by up to 2x, far more than the walls.)

The estimate is only a prior (clutter, grey levels and thin, quantised walls bias it by
about 15 %), so the search tries a short geometric ladder around it (:data:`STEP`, within :data:`SPREAD`): the
chamfer refinement of a searched pose estimates the scale itself and absorbs the rest. Poses
are verified strictly, as every searched pose; when poses verify at two different scales
(:func:`two_scales`) the walls fit both, and the pair is refused as ambiguous.
"""

from __future__ import annotations

import math

__all__ = ["SPREAD", "STEP", "scale_candidates", "two_scales"]

#: Ratio between neighbouring candidates (the searched pose's refinement absorbs about +-10 %).
STEP = 1.12
#: Candidates go this far (ratio) either side of the prior (off by up to about 20 % either way).
SPREAD = 1.3


def scale_candidates(thickness_a: float, thickness_b: float) -> tuple[float, ...]:
    """Candidate b -> a pixel scales, the prior first, then outwards by :data:`STEP`.

    ``thickness_a`` and ``thickness_b`` are the maps' wall thickness in their own px (a map
    enlarged k times shows its walls k times as thick, so a / b estimates the scale).
    """
    prior = thickness_a / max(thickness_b, 1e-6)
    k = math.floor(math.log(SPREAD) / math.log(STEP))
    steps = sorted(range(-k, k + 1), key=lambda i: (abs(i), i))
    return tuple(prior * STEP**i for i in steps)


def two_scales(scales: list[float], tolerance: float) -> tuple[float, float] | None:
    """Two of the ``scales`` of verified poses that differ by more than ``tolerance``
    (relative), or None: the walls then fit at two scales, and neither can be trusted."""
    if not scales:
        return None
    lo, hi = min(scales), max(scales)
    return (lo, hi) if hi / lo - 1.0 > tolerance else None
