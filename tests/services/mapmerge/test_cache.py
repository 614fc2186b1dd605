"""Merging again after one map changed reuses the unchanged maps' features and pairs."""

from __future__ import annotations

import numpy as np

from fleetmesh.mapmerge import GridMap, cache, merge


def test_a_second_merge_redoes_only_the_changed_maps_pairs(robots) -> None:
    _, parts = robots
    maps = [GridMap(p.copy(), 0.05, name=f"r{k}") for k, p in enumerate(parts)]
    cache.clear()
    first = merge(maps)
    assert not first.left_out
    changed = parts[2].copy()
    changed[np.nonzero(changed == -1)[0][:50], np.nonzero(changed == -1)[1][:50]] = 0  # the robot saw a bit more
    again = [maps[0], maps[1], GridMap(changed, 0.05, name="r2")]
    pairs_before, known = cache.PAIRS.misses, set(cache.FEATURES.keys())
    second = merge(again)
    assert cache.PAIRS.misses - pairs_before == 2  # (0, 2) and (1, 2); (0, 1) was reused
    detected = [k for k in cache.FEATURES.keys() if k not in known]  # noqa: SIM118 (an Lru, not a dict)
    assert detected and all(isinstance(k, tuple) and k[0] == again[2].content_hash() for k in detected)
    cache.clear()
    cold = merge(again)
    assert cold.report.model_dump(exclude={"seconds", "timings", "pairs"}) == second.report.model_dump(
        exclude={"seconds", "timings", "pairs"}
    )
    for t_cold, t_warm in zip(cold.transforms, second.transforms, strict=True):
        assert t_cold is not None and t_warm is not None and np.allclose(t_cold, t_warm)
