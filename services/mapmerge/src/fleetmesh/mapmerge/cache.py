"""Per-process caches of what a map's content determines: features and pair estimates.

A map that did not change has the same scale-space detection (its normal and dense features
are both cut from one), the same features and, against another unchanged map at the
same working scales, the same pair estimate. The bus service merges again whenever one
robot's map changes (continuous mode); with these caches only the pairs that involve the
changed map are estimated again, and an unchanged map is never detected twice. Keys are
content hashes (:meth:`~fleetmesh.mapmerge.grid.GridMap.content_hash`) plus every option
that changes the result, so a hit is exactly the value the work would have produced.
Values are copied in and out (callers mutate estimates). Both caches are bounded (least
recently used entries go first) and thread-safe; :func:`clear` empties them (the evaluation
does before every case, so its timings are cold).
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

__all__ = ["DETECTIONS", "FEATURES", "PAIRS", "Lru", "clear"]

V = TypeVar("V")


class Lru(Generic[V]):
    """A bounded, thread-safe least-recently-used map whose values are copied in and out."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._data: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get_or_make(self, key: Hashable, make: Callable[[], V]) -> V:
        """The cached value for ``key`` (a copy), or ``make()``'s, stored (computed outside the lock)."""
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                self.hits += 1
                return copy.deepcopy(self._data[key])
            self.misses += 1
        value = make()
        with self._lock:
            self._data[key] = copy.deepcopy(value)
            while len(self._data) > self.size:
                self._data.popitem(last=False)
        return value

    def keys(self) -> list[Hashable]:
        """The keys held, least recently used first."""
        with self._lock:
            return list(self._data)

    def clear(self) -> None:
        """Drop every entry."""
        with self._lock:
            self._data.clear()


#: Raw scale-space detections (:class:`~fleetmesh.mapmerge.features.Detection`) by (map hash,
#: working scale, detector, its settings, threshold): the normal and the dense features of a
#: map are both cut from one.
DETECTIONS: Lru = Lru(32)
#: Features by (map hash, working scale, dense, detector, max keypoints).
FEATURES: Lru = Lru(64)
#: Pair estimates by (hash of a, hash of b, their working scales, scale mode, detector, max keypoints).
PAIRS: Lru = Lru(512)


def clear() -> None:
    """Empty every cache."""
    DETECTIONS.clear()
    FEATURES.clear()
    PAIRS.clear()
