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


def test_normal_and_dense_features_are_cut_from_one_scale_space(robots, monkeypatch) -> None:
    # the normal AKAZE features equal a detection at the normal threshold run on its own,
    # and asking for the dense ones afterwards runs no second detection
    import cv2

    from fleetmesh.mapmerge import features

    grid = GridMap(robots[1][0].copy(), 0.05, name="r0")
    cache.clear()
    shared = features.detect_features(grid, "akaze", work_scale=0.8)
    alone = cv2.AKAZE_create(threshold=features._make_detector("akaze", 100, False).getThreshold())  # type: ignore[attr-defined]
    found, desc = alone.detectAndCompute(features.structure_image(grid, 0.8), None)
    by_pos = {(round(k.pt[0], 3), round(k.pt[1], 3)): d.tobytes() for k, d in zip(found, desc, strict=True)}
    scale = features.working_size(grid, 0.8)[0] / grid.width
    assert len(shared) > 50
    for (x, y), d in zip(shared.points, shared.descriptors, strict=True):
        work = (round((x + 0.5) * scale - 0.5, 3), round((y + 0.5) * scale - 0.5, 3))
        assert by_pos.get(work) == d.tobytes()
    calls: list[int] = []
    render = features.structure_image

    def counted(*args: object) -> np.ndarray:  # every detection renders one
        calls.append(1)
        return render(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(features, "structure_image", counted)
    dense = features.detect_features(grid, "akaze", work_scale=0.8, dense=True)
    assert calls == [] and len(dense) > len(shared)
    cache.clear()
    assert len(features.detect_features(grid, "akaze", work_scale=0.8, dense=True)) == len(dense) and calls == [1]
    cache.clear()
