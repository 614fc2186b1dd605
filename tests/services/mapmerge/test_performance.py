"""Timing printout: four 2000x2000 maps (no timed assertion; run with -s to see it)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import cv2
import numpy as np

from fleetmesh.mapmerge import GridMap, merge


def big_maps(synth: SimpleNamespace) -> tuple[list[GridMap], list[np.ndarray]]:
    small = synth.world(seed=7, size=(900, 900))
    canvas = cv2.resize(small.view(np.uint8), (2700, 2700), interpolation=cv2.INTER_NEAREST).view(np.int8)
    truth = np.where(canvas == 1, 100, np.where(canvas == 0, 0, -1)).astype(np.int8)
    rng = np.random.default_rng(0)
    maps, gts = [], []
    for k, ((x0, y0), angle) in enumerate(
        zip([(0, 0), (700, 0), (0, 700), (700, 700)], [0.0, 90.0, 30.0, 180.0], strict=True)
    ):
        cells = truth[y0 : y0 + 2000, x0 : x0 + 2000].copy()
        # a ragged explored region: a noisy disc
        yy, xx = np.mgrid[0:2000, 0:2000]
        noise = cv2.resize(rng.normal(0, 120, (20, 20)).astype(np.float32), (2000, 2000), interpolation=cv2.INTER_CUBIC)
        cells[np.hypot(xx - 1000, yy - 1000) + noise > 950] = -1
        rot = cv2.getRotationMatrix2D((999.5, 999.5), angle, 1.0)
        warped = cv2.warpAffine(cells.view(np.uint8), rot, (2000, 2000), flags=cv2.INTER_NEAREST, borderValue=255).view(
            np.int8
        )
        maps.append(GridMap(warped, 0.05, name=f"big{k}"))
        gts.append(np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], float) @ np.linalg.inv(np.vstack([rot, [0, 0, 1]])))
    return maps, gts


def test_four_2000x2000_maps_timing_printout(synth: SimpleNamespace) -> None:
    maps, gts = big_maps(synth)
    merge(maps[:2])  # warm-up (imports, OpenCV initialisation)
    t = time.perf_counter()
    result = merge(maps)
    seconds = time.perf_counter() - t
    errors: list[tuple[float, ...] | None] = []
    ref = result.report.reference
    for k in range(4):
        t_k = result.transforms[k]
        if t_k is None:
            errors.append(None)
            continue
        assert ref is not None
        t_ref = result.transforms[ref]
        assert t_ref is not None
        gt = (np.vstack([t_ref, [0, 0, 1]]) @ np.linalg.inv(gts[ref]) @ gts[k])[:2]
        errors.append(tuple(round(e, 2) for e in synth.transform_error(t_k, gt, maps[k])))
    print(
        f"\nfour 2000x2000 maps: {seconds:.2f} s wall ({result.report.timings}), left out {result.left_out}, errors {errors}"
    )
    assert result.left_out == []
    assert all(e is not None and e[0] <= 3 and e[1] <= 8 for e in errors)
