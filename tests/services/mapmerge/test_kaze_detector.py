"""The KAZE detector (``detector="kaze"``): fewer octaves for speed, the fine ones kept."""

from __future__ import annotations

import cv2

from fleetmesh.mapmerge import features
from fleetmesh.mapmerge import generate as g


def test_kaze_detects_fewer_octaves() -> None:
    det = features._make_detector("kaze", features.MAX_KEYPOINTS)
    assert det.getNOctaves() == features.KAZE_OCTAVES < cv2.KAZE_create().getNOctaves()  # type: ignore[attr-defined]


def test_the_cheaper_kaze_keeps_most_keypoints_of_a_structure_image() -> None:
    grid = g.building("office", 0)
    img = features.structure_image(grid, 0.5)
    full = cv2.KAZE_create(threshold=features.DENSE_THRESHOLD).detect(img, None)  # type: ignore[attr-defined]
    cheap = features._make_detector("kaze", features.MAX_KEYPOINTS, dense=True).detect(img, None)
    assert len(cheap) >= 0.8 * len(full) > 0
    # the octaves kept are the fine ones: their keypoints are found at the same places
    fine = {(round(k.pt[0]), round(k.pt[1])) for k in full if k.octave < features.KAZE_OCTAVES}
    got = {(round(k.pt[0]), round(k.pt[1])) for k in cheap}
    assert len(fine & got) >= 0.9 * len(fine)
