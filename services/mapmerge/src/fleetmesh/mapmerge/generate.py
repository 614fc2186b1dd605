"""Evaluation cases with ground truth: synthetic warehouses, partial maps, known transforms.

Everything here is deterministic given a seed. Three building blocks:

* :func:`warehouse` draws a synthetic warehouse occupancy grid (outer walls, office rooms with
  doors, aisles of shelves with cross aisles, pillars, pallets, loading docks).
* :func:`explore` simulates a robot driving a path through the free space of a full map with a
  ray-cast 2D lidar: traversed cells become free, hit cells occupied, everything else stays
  unknown, so the known/unknown frontier is ragged like a real SLAM map.  :func:`crop` cuts a
  plain rectangular window instead (what the report's evaluation did).
* :func:`rotate_scale` rotates a partial map about its centre and scales it, enlarging the canvas
  so nothing is cut, and returns the exact pixel mapping it applied.

:func:`make_pair` combines them into a :class:`PairCase`: two partial maps ``a`` and ``b`` of the
same full map plus ``truth``, the 2x3 matrix taking pixel coordinates of ``b`` (x = column,
y = row, integer values at cell centres, the OpenCV convention) to pixel coordinates of ``a``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from fleetmesh.mapmerge.grid import FREE, FREE_MAX, OCCUPIED, OCCUPIED_MIN, UNKNOWN, GridMap

Kind = Literal["crop", "explored"]


# --------------------------------------------------------------------------------------------
# synthetic warehouse


def warehouse(
    seed: int = 0,
    size_m: tuple[float, float] = (30.0, 40.0),
    resolution: float = 0.05,
    name: str | None = None,
) -> GridMap:
    """Draw a synthetic warehouse map, deterministic in ``seed``.

    ``size_m`` is (height, width) of the canvas in metres.  The building fills the canvas but a
    margin of unknown cells; one side holds office rooms with doors, the hall holds rows of
    shelves (some solid, some drawn as rack legs) broken by cross aisles, plus pillars, pallets,
    loading-dock recesses and, sometimes, a missing corner so the outline is not a rectangle.
    """
    rng = np.random.default_rng(seed)
    h = round(size_m[0] / resolution)
    w = round(size_m[1] / resolution)

    def c(metres: float) -> int:
        return max(1, round(metres / resolution))

    inside = np.zeros((h, w), np.uint8)
    occ = np.zeros((h, w), np.uint8)
    m = c(0.6)
    wall = c(0.2)
    x0, y0, x1, y1 = m, m, w - 1 - m, h - 1 - m
    cv2.rectangle(inside, (x0, y0), (x1, y1), 1, -1)

    # a missing corner makes the outline asymmetric
    if rng.random() < 0.6:
        cw = int(rng.uniform(0.15, 0.3) * w)
        ch = int(rng.uniform(0.15, 0.35) * h)
        corner = int(rng.integers(4))
        cx0 = x0 if corner in (0, 3) else x1 - cw
        cy0 = y0 if corner in (0, 1) else y1 - ch
        cv2.rectangle(inside, (cx0, cy0), (cx0 + cw, cy0 + ch), 0, -1)

    # walls: the boundary of the inside region, `wall` cells thick
    kernel = np.ones((2 * wall + 1, 2 * wall + 1), np.uint8)
    occ |= inside & (1 - np.asarray(cv2.erode(inside, kernel), np.uint8))

    # loading-dock recesses on the bottom wall: notches of free space into the wall line
    for _ in range(int(rng.integers(2, 5))):
        dx = int(rng.uniform(0.1, 0.9) * w)
        dw = c(rng.uniform(2.5, 3.5))
        depth = c(rng.uniform(0.6, 1.2))
        if inside[y1 - wall - 2, min(dx + dw, w - 1)] and inside[y1 - wall - 2, dx]:
            cv2.rectangle(occ, (dx, y1 - wall - depth), (dx + dw, y1), 0, -1)
            cv2.rectangle(inside, (dx, y1 - wall - depth), (dx + dw, y1 + 1), 1, -1)
            cv2.rectangle(occ, (dx - wall, y1 - wall - depth), (dx - 1, y1), 1, -1)
            cv2.rectangle(occ, (dx + dw + 1, y1 - wall - depth), (dx + dw + wall, y1), 1, -1)
            cv2.rectangle(occ, (dx, y1 + 1 - wall), (dx + dw, y1 + 1), 1, -1)

    # offices on the left or right: a strip split into rooms with doors
    office_w = int(rng.uniform(0.18, 0.28) * w)
    left = bool(rng.random() < 0.5)
    ox0, ox1 = (x0, x0 + office_w) if left else (x1 - office_w, x1)
    hall_x0, hall_x1 = (ox1 + c(1.0), x1 - c(0.8)) if left else (x0 + c(0.8), ox0 - c(1.0))
    inner_x = ox1 if left else ox0
    cv2.rectangle(occ, (inner_x - wall // 2, y0), (inner_x + wall // 2, y1), 1, -1)
    y = y0
    while y < y1 - c(3.0):
        room_h = c(rng.uniform(3.0, 6.5))
        ny = min(y + room_h, y1)
        if ny < y1 - c(2.0):
            cv2.rectangle(occ, (ox0, ny - wall // 2), (ox1, ny + wall // 2), 1, -1)
        door = c(rng.uniform(0.9, 1.4))
        dy = int(rng.integers(y + wall + 1, max(y + wall + 2, ny - door - wall)))
        cv2.rectangle(occ, (inner_x - wall, dy), (inner_x + wall, dy + door), 0, -1)
        # furniture: a desk or a cabinet in some rooms
        if rng.random() < 0.7:
            fw, fh = c(rng.uniform(0.6, 1.6)), c(rng.uniform(0.5, 1.0))
            fx = int(rng.integers(ox0 + wall + 2, max(ox0 + wall + 3, ox1 - fw - wall - 2)))
            fy = int(rng.integers(y + wall + 2, max(y + wall + 3, ny - fh - wall - 2)))
            cv2.rectangle(occ, (fx, fy), (fx + fw, fy + fh), 1, -1)
        y = ny

    # the hall: rows of shelves, vertical or horizontal
    vertical = bool(rng.random() < 0.5)
    hy0, hy1 = y0 + c(2.5), y1 - c(2.5)
    depth = c(rng.uniform(0.9, 1.3))
    aisle = c(rng.uniform(2.4, 3.4))
    lo, hi = (hall_x0, hall_x1) if vertical else (hy0, hy1)
    along_lo, along_hi = (hy0, hy1) if vertical else (hall_x0 + c(1.5), hall_x1 - c(1.5))
    pos = lo + c(rng.uniform(1.0, 3.0))
    while pos + depth < hi:
        legs = rng.random() < 0.35
        a = along_lo + c(rng.uniform(0.0, 1.5))
        while a < along_hi - c(2.0):
            seg = c(rng.uniform(5.0, 14.0))
            b = min(a + seg, along_hi)
            rect = ((pos, a), (pos + depth, b)) if vertical else ((a, pos), (b, pos + depth))
            if legs:
                step = c(rng.uniform(1.6, 2.6))
                leg = c(0.15)
                for t in range(a, b, step):
                    for side in (pos, pos + depth - leg):
                        p = (side, t) if vertical else (t, side)
                        cv2.rectangle(occ, p, (p[0] + leg, p[1] + leg), 1, -1)
            else:
                cv2.rectangle(occ, rect[0], rect[1], 1, -1)
            a = b + c(rng.uniform(1.6, 3.5))  # a cross aisle
        pos += depth + aisle + int(rng.integers(-c(0.3), c(0.3) + 1))

    # pillars on a jittered grid, pallets and round obstacles in open floor
    pitch = c(rng.uniform(7.0, 10.0))
    pil = c(0.4)
    for py in range(y0 + pitch // 2, y1, pitch):
        for px in range(min(hall_x0, hall_x1), max(hall_x0, hall_x1), pitch):
            if rng.random() < 0.8:
                qx, qy = px + int(rng.integers(-c(0.5), c(0.5) + 1)), py
                cv2.rectangle(occ, (qx, qy), (qx + pil, qy + pil), 1, -1)
    for _ in range(int(rng.integers(8, 20))):
        px, py = int(rng.integers(x0, x1)), int(rng.integers(y0, y1))
        if rng.random() < 0.7:
            s1, s2 = c(rng.uniform(0.8, 1.3)), c(rng.uniform(0.8, 1.3))
            cv2.rectangle(occ, (px, py), (px + s1, py + s2), 1, -1)
        else:
            cv2.circle(occ, (px, py), c(rng.uniform(0.3, 0.7)), 1, -1)

    cells = np.full((h, w), UNKNOWN, np.int8)
    cells[inside > 0] = FREE
    cells[(occ > 0) & (inside > 0)] = OCCUPIED
    return GridMap(cells=cells, resolution=resolution, name=name or f"warehouse_{seed}")


# --------------------------------------------------------------------------------------------
# synthetic buildings with repeated rooms (offices, hotels, hospitals)

#: Building kinds :func:`building` draws (besides :func:`warehouse`).
BUILDING_KINDS: tuple[str, ...] = ("office", "hotel", "hospital")


def _room_row(
    occ: np.ndarray,
    x0: int,
    widths: Sequence[int],
    y_corridor: int,
    depth: int,
    door: int,
    wall: int,
    up: bool,
    mirror: bool,
    bath: int = 0,
) -> None:
    """A row of rooms from ``x0`` along a corridor wall at ``y_corridor``, ``depth`` deep
    (upwards when ``up``), the k-th room ``widths[k]`` wide, each with a door of ``door`` cells
    near its left end (right end in every other room when ``mirror``) and optionally a ``bath``
    x ``bath`` bathroom box beside the door."""
    y_far = y_corridor - depth if up else y_corridor + depth
    ya, yb = min(y_corridor, y_far), max(y_corridor, y_far)
    x1 = x0 + sum(widths)
    cv2.rectangle(occ, (x0, y_far - wall // 2), (x1, y_far + wall // 2), 1, -1)
    cv2.rectangle(occ, (x0, y_corridor - wall // 2), (x1, y_corridor + wall // 2), 1, -1)
    rx = x0
    for k, width in enumerate(widths):
        cv2.rectangle(occ, (rx - wall // 2, ya), (rx + wall // 2, yb), 1, -1)
        flip = mirror and k % 2 == 1
        dx = rx + width - 2 * wall - door if flip else rx + 2 * wall
        cv2.rectangle(occ, (dx, y_corridor - wall), (dx + door, y_corridor + wall), 0, -1)
        if bath:
            bx = rx + width - wall - bath if not flip else rx + wall
            by = y_corridor - wall - bath if up else y_corridor + wall
            cv2.rectangle(occ, (bx, by), (bx + bath, by + bath), 1, 1)
        rx += width
    cv2.rectangle(occ, (rx - wall // 2, ya), (rx + wall // 2, yb), 1, -1)


def _widths(rng: np.random.Generator | None, span: int, width: int) -> list[int]:
    """Room widths filling ``span`` cells: rooms of ``width``, but (with ``rng``) one wider room
    (a suite, a meeting room, a day room) at a place drawn from ``rng`` and the rest of the
    span left to an end room of its own size, as drawn floors have; without ``rng`` every room
    is ``width`` wide."""
    n = span // width
    if rng is None or n < 3:
        return [width] * max(n, 0)
    out = [width] * n
    wide = round(width * rng.uniform(1.4, 2.0))
    k = int(rng.integers(n))
    out[k] = wide
    while sum(out) > span and len(out) > 1:
        out.pop(k + 1 if k + 1 < len(out) else 0)
        k = min(k, len(out) - 1)
    rest = span - sum(out)
    if rest >= width // 2:
        out.append(rest)  # an end room (store, stair, plant) of whatever is left
    return out


def _stair(occ: np.ndarray, x: int, y: int, w: int, h: int, tread: int, wall: int) -> None:
    """A closed stair core at (x, y), ``w`` x ``h`` cells, with treads every ``tread`` cells
    on one flight."""
    cv2.rectangle(occ, (x, y), (x + w, y + h), 1, wall)
    for t in range(y + 2 * tread, y + h - 2 * tread, tread):
        cv2.line(occ, (x + tread, t), (x + w // 2 - tread // 2, t), 1, 1)


def building(
    kind: str,
    seed: int = 0,
    size_m: tuple[float, float] = (24.0, 48.0),
    resolution: float = 0.05,
    name: str | None = None,
    regular: bool = False,
) -> GridMap:
    """Draw a synthetic building with rows of equal rooms, deterministic in ``seed``.

    ``kind`` is one of :data:`BUILDING_KINDS`; ``size_m`` is (height, width) in metres:

    * ``"office"``: a corridor along the floor with equal offices on both sides, a stair core
      and a meeting room; few rooms are furnished (drawn floor plans have no furniture).
    * ``"hotel"``: a double-loaded corridor of identical narrow rooms, mirrored in pairs, each
      with a bathroom box; a lift and stair core off a lobby that need not be in the middle, a
      service room across from it, a fire stair at one end.
    * ``"hospital"``: a racetrack of two corridors round a core of service rooms, equal wards on
      both outer sides, a nurses' station.

    Rows of equal rooms are the hard case for map merging (a shift by one room lines most walls
    up again), but real floors are not point-symmetric: each row has one wider room and an end
    room of its own size, the cores sit off-centre, all drawn from ``seed``.  ``regular`` draws
    the floor of a textbook instead: every room equal, cores centred, and the floor made exactly
    point-symmetric (its 180 deg turn is itself), a floor no merger can orient (for tests that
    the merger refuses it).
    """
    if kind not in BUILDING_KINDS:
        raise ValueError(f"unknown building kind {kind!r}; choose one of {', '.join(BUILDING_KINDS)}")
    rng = np.random.default_rng(seed)
    vary = None if regular else rng
    h, w = round(size_m[0] / resolution), round(size_m[1] / resolution)

    def c(metres: float) -> int:
        return max(1, round(metres / resolution))

    def off_centre(lo: float, hi: float) -> float:  # a core's place along the floor (0..1)
        return 0.5 if regular else float(rng.uniform(lo, hi))

    occ = np.zeros((h, w), np.uint8)
    inside = np.zeros((h, w), np.uint8)
    m, wall = c(0.6), c(0.15)
    x0, y0, x1, y1 = m, m, w - 1 - m, h - 1 - m
    cv2.rectangle(inside, (x0, y0), (x1, y1), 1, -1)
    cv2.rectangle(occ, (x0, y0), (x1, y1), 1, wall)
    door = c(0.9)
    if kind == "office":
        corridor = c(rng.uniform(1.8, 2.4))
        yc = (y0 + y1) // 2 + (0 if regular else int(rng.integers(-c(1.0), c(1.0) + 1)))
        width = c(rng.uniform(3.0, 4.2))
        core = c(rng.uniform(5.0, 7.0))
        cx = x0 + int(off_centre(0.2, 0.7) * (x1 - x0)) - (core // 2 if regular else 0)
        top, bottom = yc - corridor // 2, yc + corridor // 2
        _room_row(occ, x0, _widths(vary, cx - x0, width), top, top - y0, door, wall, True, False)
        _room_row(occ, cx + core, _widths(vary, x1 - cx - core, width), top, top - y0, door, wall, True, False)
        _room_row(occ, x0, _widths(vary, x1 - x0, width), bottom, y1 - bottom, door, wall, False, False)
        _stair(occ, cx, y0, core, top - y0, c(0.3), wall)
        for _ in range(0 if regular else int(rng.integers(1, 4))):  # a little furniture
            fx, fy = int(rng.integers(x0 + c(1), x1 - c(2))), int(rng.integers(y0 + c(1), y1 - c(2)))
            if abs(fy - yc) > corridor:
                cv2.rectangle(occ, (fx, fy), (fx + c(1.2), fy + c(0.6)), 1, -1)
    elif kind == "hotel":
        corridor = c(rng.uniform(1.6, 2.0))
        yc = (y0 + y1) // 2
        width = c(rng.uniform(3.4, 4.0))
        lobby = c(rng.uniform(6.0, 8.0))
        mid = x0 + int(off_centre(0.3, 0.7) * (x1 - x0))
        fire = c(3.0)  # a fire stair at one end of the corridor, on one side
        fire_left = bool(rng.random() < 0.5)
        fire_up = bool(rng.random() < 0.5)
        for up, y_wall, depth in (
            (True, yc - corridor // 2, yc - corridor // 2 - y0),
            (False, yc + corridor // 2, y1 - yc - corridor // 2),
        ):
            lo, hi = x0, x1
            if not regular and up == fire_up:
                lo, hi = (x0 + fire, x1) if fire_left else (x0, x1 - fire)
            left = mid - lobby // 2 - lo
            _room_row(occ, lo, _widths(vary, left, width), y_wall, depth, door, wall, up, True, c(1.6))
            right = hi - mid - lobby // 2
            _room_row(occ, mid + lobby // 2, _widths(vary, right, width), y_wall, depth, door, wall, up, True, c(1.6))
        # lifts: two shafts on one side of the lobby, a stair beside them; across, a service room
        for k in range(2):
            lx = mid - lobby // 2 + c(0.5) + k * c(2.2)
            cv2.rectangle(occ, (lx, y0), (lx + c(2.0), y0 + c(2.0)), 1, wall)
        if not regular:
            _stair(occ, mid - lobby // 2 + c(5.0), y0, lobby - c(5.0), c(4.0), c(0.3), wall)
            sw = c(rng.uniform(2.0, 3.0))
            sx = mid - lobby // 2 + int(rng.integers(0, max(1, lobby - sw)))
            cv2.rectangle(occ, (sx, y1 - c(2.5)), (sx + sw, y1), 1, wall)
            cv2.rectangle(occ, (sx + c(0.4), y1 - c(2.5) - wall), (sx + c(0.4) + door, y1 - c(2.5) + wall), 0, -1)
            fx = x0 if fire_left else x1 - fire
            fy, fh = (y0, yc - corridor // 2 - y0) if fire_up else (yc + corridor // 2, y1 - yc - corridor // 2)
            _stair(occ, fx, fy, fire, fh, c(0.3), wall)
    else:  # hospital
        corridor = c(rng.uniform(2.2, 2.6))
        core_h = c(rng.uniform(5.0, 6.5))
        yc = (y0 + y1) // 2
        ya, yb = yc - core_h // 2, yc + core_h // 2
        width = c(rng.uniform(3.8, 4.6))
        end = c(rng.uniform(3.0, 5.0))
        top, bottom = ya - corridor, yb + corridor
        _room_row(occ, x0, _widths(vary, x1 - x0, width), top, top - y0, door, wall, True, False, c(1.4))
        _room_row(occ, x0, _widths(vary, x1 - x0, width), bottom, y1 - bottom, door, wall, False, False, c(1.4))
        # the core between the corridors: service rooms of random widths
        cv2.rectangle(occ, (x0 + end, ya), (x1 - end, yb), 1, wall)
        x = x0 + end
        while x < x1 - end - c(3.0):
            nx = min(x + c(rng.uniform(2.5, 6.0)), x1 - end)
            cv2.line(occ, (nx, ya), (nx, yb), 1, wall)
            dy = ya if rng.random() < 0.5 else yb - wall
            cv2.rectangle(occ, (x + c(0.6), dy - wall), (x + c(0.6) + door, dy + 2 * wall), 0, -1)
            x = nx
        # the nurses' station: a counter in one corridor
        sx = x0 + int(rng.uniform(0.2, 0.7) * (x1 - x0))
        cv2.rectangle(occ, (sx, ya - corridor // 2 - c(0.3)), (sx + c(3.0), ya - corridor // 2 + c(0.3)), 1, -1)
    if regular:  # the top half and its half turn: exactly point-symmetric
        occ[(h + 1) // 2 :] = 0
        occ = np.maximum(occ, occ[::-1, ::-1])
    cells = np.full((h, w), UNKNOWN, np.int8)
    cells[inside > 0] = FREE
    cells[(occ > 0) & (inside > 0)] = OCCUPIED
    return GridMap(cells=cells, resolution=resolution, name=name or f"{kind}_{seed}")


# --------------------------------------------------------------------------------------------
# partial maps


@dataclass(frozen=True)
class LidarConfig:
    """Simulated robot and 2D lidar, in metres."""

    max_range_m: float = 8.0
    n_rays: int = 540
    pose_spacing_m: float = 0.5
    robot_radius_m: float = 0.3
    ray_step_cells: float = 0.5
    planning_cell_m: float = 0.2


@dataclass
class Partial:
    """A partial map cut out of a full map: ``grid.cells == full.cells[r0:r0+h, c0:c0+w]`` on
    every known cell, with ``offset = (r0, c0)``.  ``poses`` are the robot positions (x, y in
    full-map pixels) of an explored map, empty for a crop."""

    grid: GridMap
    offset: tuple[int, int]
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


def known_bbox(cells: np.ndarray) -> tuple[int, int, int, int]:
    """(r0, c0, r1, c1), exclusive ends, of the known cells; the whole array if none is known."""
    rows = np.flatnonzero((cells != UNKNOWN).any(axis=1))
    cols = np.flatnonzero((cells != UNKNOWN).any(axis=0))
    if rows.size == 0:
        return 0, 0, cells.shape[0], cells.shape[1]
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def crop(full: GridMap, window: tuple[int, int, int, int], name: str = "") -> Partial:
    """Cut ``window = (r0, c0, r1, c1)`` (exclusive ends, clipped to the map) out of ``full``."""
    h, w = full.cells.shape
    r0, c0 = max(0, window[0]), max(0, window[1])
    r1, c1 = min(h, window[2]), min(w, window[3])
    cells = full.cells[r0:r1, c0:c1].copy()
    return Partial(_sub_grid(full, cells, r0, c0, name), (r0, c0))


def _sub_grid(full: GridMap, cells: np.ndarray, r0: int, c0: int, name: str) -> GridMap:
    """A GridMap for ``cells`` placed at (r0, c0) of ``full``, with the matching origin."""
    ox, oy, yaw = full.origin
    bottom = full.cells.shape[0] - (r0 + cells.shape[0])
    origin = (ox + c0 * full.resolution, oy + bottom * full.resolution, yaw)
    return GridMap(cells=cells, resolution=full.resolution, origin=origin, name=name)


def _clearance(cells: np.ndarray) -> np.ndarray:
    """Distance in cells from each free cell to the nearest non-free cell (0 elsewhere)."""
    free = (cells == FREE).astype(np.uint8)
    return cv2.distanceTransform(free, cv2.DIST_L2, 5)


def _bfs_parents(passable: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Breadth-first search on an 8-connected boolean grid; returns flat parent indices
    (-1 unreached, start is its own parent)."""
    h, w = passable.shape
    parent = np.full(h * w, -1, np.int64)
    s = start[0] * w + start[1]
    parent[s] = s
    flat = passable.ravel()
    queue: deque[int] = deque([s])
    steps = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))
    while queue:
        cur = queue.popleft()
        r, cc = divmod(cur, w)
        for dr, dc in steps:
            nr, nc = r + dr, cc + dc
            if 0 <= nr < h and 0 <= nc < w:
                n = nr * w + nc
                if parent[n] < 0 and flat[n]:
                    parent[n] = cur
                    queue.append(n)
    return parent


def _path(parent: np.ndarray, w: int, goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Walk parents back from ``goal``; the path runs start -> goal."""
    g = goal[0] * w + goal[1]
    if parent[g] < 0:
        return []
    out = []
    while True:
        out.append(divmod(int(g), w))
        if parent[g] == g:
            break
        g = parent[g]
    return out[::-1]


def plan_route(
    full: GridMap,
    rng: np.random.Generator,
    region: tuple[int, int, int, int] | None = None,
    n_waypoints: int = 8,
    lidar: LidarConfig = LidarConfig(),
) -> np.ndarray:
    """A collision-free route through the free space of ``full`` visiting random waypoints
    inside ``region`` (r0, c0, r1, c1 in cells); returns poses (x, y) in pixels spaced
    ``lidar.pose_spacing_m`` apart.  Planning runs on a coarse grid of
    ``lidar.planning_cell_m`` cells that keep ``lidar.robot_radius_m`` clear of obstacles."""
    cells = full.cells
    h, w = cells.shape
    k = max(1, round(lidar.planning_cell_m / full.resolution))
    clear = _clearance(cells) >= lidar.robot_radius_m / full.resolution
    centres_r = np.arange(k // 2, h, k)
    centres_c = np.arange(k // 2, w, k)
    coarse = clear[np.ix_(centres_r, centres_c)]
    if region is None:
        region = (0, 0, h, w)
    in_region = np.zeros_like(coarse)
    rr = (centres_r >= region[0]) & (centres_r < region[2])
    cr = (centres_c >= region[1]) & (centres_c < region[3])
    in_region[np.ix_(rr, cr)] = True
    # keep the biggest connected piece of passable space inside the region
    n, labels, stats, _ = cv2.connectedComponentsWithStats((coarse & in_region).astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros((0, 2))
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    candidates = np.argwhere(labels == biggest)
    picks = candidates[rng.choice(len(candidates), size=min(n_waypoints, len(candidates)))]
    route: list[tuple[int, int]] = [tuple(picks[0])]
    remaining = [tuple(p) for p in picks[1:]]
    while remaining:
        parent = _bfs_parents(coarse, route[-1])
        # visit the nearest remaining waypoint next (straight-line nearest, reachable)
        cur = np.array(route[-1])
        remaining.sort(key=lambda p: float(np.hypot(*(np.array(p) - cur))))
        goal = remaining.pop(0)
        leg = _path(parent, coarse.shape[1], goal)
        route.extend(leg[1:])
    pts = np.array([(centres_c[c], centres_r[r]) for r, c in route], float)
    return _resample(pts, lidar.pose_spacing_m / full.resolution)


def _resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the polyline ``pts`` every ``spacing`` pixels (the ends included)."""
    if len(pts) < 2:
        return pts
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1] + 1e-9, max(spacing, 1e-6))
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def cast_rays(
    full_cells: np.ndarray,
    poses: np.ndarray,
    max_range_cells: float,
    n_rays: int = 540,
    step: float = 0.5,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Lidar scans from each pose (x, y in pixels) over ``full_cells``.

    Each ray walks outwards in ``step``-cell increments until it meets an occupied cell (which
    it marks), an unknown or uncertain cell or the map edge (which end it silently) or its
    range; every free cell it crosses before that is marked.  Returns a map that is unknown except
    where rays reached; its known cells always agree with ``full_cells``."""
    h, w = full_cells.shape
    out = np.full((h, w), UNKNOWN, np.int8)
    steps = np.arange(0.0, max_range_cells, step)
    base = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
    idx = np.arange(len(steps))[None, :]
    for x, y in poses:
        phase = rng.uniform(0, 2 * np.pi / n_rays) if rng is not None else 0.0
        ang = base + phase
        xs = np.rint(x + np.cos(ang)[:, None] * steps[None, :]).astype(np.int64)
        ys = np.rint(y + np.sin(ang)[:, None] * steps[None, :]).astype(np.int64)
        inb = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        vals = np.full(xs.shape, UNKNOWN, np.int8)
        vals[inb] = full_cells[ys[inb], xs[inb]]
        stop = (vals < FREE) | (vals > FREE_MAX)
        first = np.where(stop.any(axis=1), stop.argmax(axis=1), len(steps))
        free = idx < first[:, None]
        out[ys[free], xs[free]] = vals[free]
        hit = np.flatnonzero(first < len(steps))
        hv = vals[hit, first[hit]]
        occ = hit[hv >= OCCUPIED_MIN]
        out[ys[occ, first[occ]], xs[occ, first[occ]]] = vals[occ, first[occ]]
    return out


def explore(
    full: GridMap,
    seed: int,
    region: tuple[int, int, int, int] | None = None,
    n_waypoints: int = 8,
    lidar: LidarConfig = LidarConfig(),
    margin: int = 4,
    name: str = "",
) -> Partial:
    """Map part of ``full`` the way a robot would: drive a route through ``region`` (see
    :func:`plan_route`), scan with a ray-cast lidar from every pose (see :func:`cast_rays`),
    and crop the result to its known cells plus ``margin`` unknown cells."""
    rng = np.random.default_rng(seed)
    poses = plan_route(full, rng, region, n_waypoints, lidar)
    seen = cast_rays(
        full.cells,
        poses,
        lidar.max_range_m / full.resolution,
        lidar.n_rays,
        lidar.ray_step_cells,
        rng,
    )
    r0, c0, r1, c1 = known_bbox(seen)
    h, w = seen.shape
    r0, c0 = max(0, r0 - margin), max(0, c0 - margin)
    r1, c1 = min(h, r1 + margin), min(w, c1 + margin)
    cells = seen[r0:r1, c0:c1].copy()
    return Partial(_sub_grid(full, cells, r0, c0, name), (r0, c0), poses)


def overlap(a: Partial, b: Partial, full_shape: tuple[int, int]) -> tuple[float, float]:
    """(overlap, iou) of the known cells of two partials of the same full map.

    ``overlap`` = |known(a) & known(b)| / min(|known(a)|, |known(b)|): the share of the smaller
    map that the other one also knows (what registration can use).  ``iou`` divides by the
    union instead."""
    ka = np.zeros(full_shape, bool)
    kb = np.zeros(full_shape, bool)
    for part, k in ((a, ka), (b, kb)):
        r0, c0 = part.offset
        h, w = part.grid.cells.shape
        k[r0 : r0 + h, c0 : c0 + w] = part.grid.cells != UNKNOWN
    inter = int(np.count_nonzero(ka & kb))
    na, nb = int(ka.sum()), int(kb.sum())
    union = int(np.count_nonzero(ka | kb))
    if min(na, nb) == 0:
        return 0.0, 0.0
    return inter / min(na, nb), inter / union


# --------------------------------------------------------------------------------------------
# transforms


def rotate_scale(cells: np.ndarray, angle_deg: float, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Rotate ``cells`` by ``angle_deg`` about its centre (counter-clockwise as displayed, the
    :func:`cv2.getRotationMatrix2D` sense) and scale by ``scale``; the canvas grows to hold the
    whole result, new cells are unknown, values are resampled nearest-neighbour.

    Returns ``(warped, W)`` where ``W`` (2x3) maps pixel coordinates of ``cells`` to pixel
    coordinates of ``warped`` exactly as :func:`cv2.warpAffine` applied it.  Cell *areas* are
    scaled about their corners, so a cell spanning [x-0.5, x+0.5] lands on [s(x-0.5)+t, ...]."""
    h, w = cells.shape
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), angle_deg, scale)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    mapped = corners @ m[:, :2].T + m[:, 2]
    lo = mapped.min(axis=0)
    hi = mapped.max(axis=0)
    m[:, 2] += -0.5 - lo
    size = np.ceil(hi - lo - 1e-6).astype(int)
    out_w, out_h = int(max(1, size[0])), int(max(1, size[1]))
    if abs(angle_deg % 90.0) < 1e-9 and abs(scale - 1.0) < 1e-12:
        # exact quarter turns: no resampling at all
        k = round(angle_deg / 90.0) % 4
        warped = np.ascontiguousarray(np.rot90(cells, k))
        return warped, m
    src = cells.view(np.uint8)  # -1 -> 255; nearest resampling keeps the three values
    warped = cv2.warpAffine(
        src,
        m,
        (out_w, out_h),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=255,
    )
    return warped.view(np.int8), m


def to3(t: np.ndarray) -> np.ndarray:
    """A 2x3 affine or 3x3 matrix as 3x3."""
    t = np.asarray(t, float)
    if t.shape == (3, 3):
        return t
    return np.vstack([t, [0.0, 0.0, 1.0]])


def apply(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) pixel points by a 2x3 affine or 3x3 projective matrix."""
    t3 = to3(t)
    hom = pts @ t3[:2, :2].T + t3[:2, 2]
    if t.shape == (3, 3) and not np.allclose(t3[2], [0, 0, 1]):
        den = pts @ t3[2, :2] + t3[2, 2]
        den = np.where(np.abs(den) < 1e-12, 1e-12, den)
        hom = hom / den[:, None]
    return hom


# --------------------------------------------------------------------------------------------
# pair cases


@dataclass
class PairCase:
    """Two partial maps of one full map and the true transform between them."""

    case_id: str
    sweep: str
    map_name: str
    kind: Kind
    a: GridMap
    b: GridMap
    truth: np.ndarray  # 2x3: pixel coords of b -> pixel coords of a
    rotation_deg: float
    scale: float
    overlap: float
    iou: float
    seed: int


@dataclass(frozen=True)
class BasePair:
    """Two partials before ``b`` is rotated or scaled.  Their offsets are relative to
    ``window`` (r0, c0, r1, c1), the part of the full map the pair was cut from."""

    map_name: str
    kind: Kind
    a: Partial
    b: Partial
    overlap: float
    iou: float
    seed: int
    full_shape: tuple[int, int]
    window: tuple[int, int, int, int]


def structure(cells: np.ndarray) -> float:
    """Share of the known cells of ``cells`` that are occupied (walls, shelves, furniture)."""
    known = np.count_nonzero(cells != UNKNOWN)
    return float(np.count_nonzero(cells == OCCUPIED)) / known if known else 0.0


#: A window or crop holds structure when its occupied share is at least this part of the full
#: map's (relative, so it holds at any resolution and wall density): lenient on purpose, it
#: only rules out windows far emptier than the map, nearly wall-free ones.
STRUCTURE_SHARE = 0.25


def _world_window(full: GridMap, rng: np.random.Generator, max_side: int | None) -> tuple[int, int, int, int]:
    """A window of the known part of ``full`` at most ``max_side`` cells each way, chosen to
    hold plenty of free space and walls: the report cut its pairs to mimic partial maps a robot
    would make, and a robot's map shows the walls round the space it drove through, so a window
    of open floor (an open-plan office at 0.025 m/px: 8 m of carpet) is not such a map."""
    r0, c0, r1, c1 = known_bbox(full.cells)
    if max_side is None or (r1 - r0 <= max_side and c1 - c0 <= max_side):
        return r0, c0, r1, c1
    walls = STRUCTURE_SHARE * structure(full.cells)
    best, best_score = (r0, c0, min(r1, r0 + max_side), min(c1, c0 + max_side)), -1.0
    for _ in range(12):
        hh, ww = min(max_side, r1 - r0), min(max_side, c1 - c0)
        rr = int(rng.integers(r0, r1 - hh + 1))
        cc = int(rng.integers(c0, c1 - ww + 1))
        cells = full.cells[rr : rr + hh, cc : cc + ww]
        free = float(np.mean(cells == FREE))
        structured = structure(cells) >= walls
        score = free + (1.0 if structured else 0.0)  # a structured window beats any other
        if score > best_score:
            best, best_score = (rr, cc, rr + hh, cc + ww), score
        if free > 0.35 and structured:
            break
    return best


def split_regions(
    window: tuple[int, int, int, int], rng: np.random.Generator, kind: Kind, low: bool = False
) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """Two overlapping regions of ``window`` along its longer axis (robot or crop windows);
    ``low``: regions that share only a narrow strip (low-overlap cases)."""
    r0, c0, r1, c1 = window
    lo_f, hi_f = (0.5, 0.62) if low else (0.55, 0.8) if kind == "crop" else (0.45, 0.75)
    fa, fb = rng.uniform(lo_f, hi_f), rng.uniform(lo_f, hi_f)
    # jitter the cross axis a little so crops do not share both edges
    ja, jb = rng.uniform(0.0, 0.1, size=2), rng.uniform(0.0, 0.1, size=2)
    if r1 - r0 >= c1 - c0:
        n, cw = r1 - r0, c1 - c0
        ra = (r0, c0 + int(ja[0] * cw), r0 + int(fa * n), c1 - int(ja[1] * cw))
        rb = (r1 - int(fb * n), c0 + int(jb[0] * cw), r1, c1 - int(jb[1] * cw))
    else:
        n, rh = c1 - c0, r1 - r0
        ra = (r0 + int(ja[0] * rh), c0, r1 - int(ja[1] * rh), c0 + int(fa * n))
        rb = (r0 + int(jb[0] * rh), c1 - int(fb * n), r1 - int(jb[1] * rh), c1)
    if rng.random() < 0.5:
        ra, rb = rb, ra
    return ra, rb


def base_pair(
    full: GridMap,
    kind: Kind,
    seed: int,
    max_side: int | None = None,
    lidar: LidarConfig = LidarConfig(),
    min_overlap: float = 0.0,
    tries: int = 6,
    max_overlap: float = 1.0,
) -> BasePair:
    """Two overlapping partial maps of ``full``: rectangular crops or lidar-explored maps,
    both inside one window of at most ``max_side`` x ``max_side`` cells of ``full``.

    Retries with derived seeds (up to ``tries``) until the overlap lies in ``min_overlap`` ..
    ``max_overlap`` and both partials hold walls (see :func:`_world_window`); returns the best
    attempt otherwise (``max_overlap`` < 1 asks for
    low-overlap pairs: regions sharing a narrow strip)."""
    best: BasePair | None = None
    walls = STRUCTURE_SHARE * structure(full.cells)
    for attempt in range(tries):
        rng = np.random.default_rng([seed, attempt])
        window = _world_window(full, rng, max_side)
        # work inside the window only: robots, rays and crops never leave it
        world = crop(full, window, full.name).grid
        h, w = world.cells.shape
        ra, rb = split_regions((0, 0, h, w), rng, kind, low=max_overlap < 1.0)
        if kind == "crop":
            pa, pb = crop(world, ra, "a"), crop(world, rb, "b")
        else:
            s = int(rng.integers(2**31))
            pa = explore(world, s, ra, lidar=lidar, name="a")
            pb = explore(world, s + 1, rb, lidar=lidar, name="b")
        ov, iou = overlap(pa, pb, (h, w))
        cand = BasePair(full.name, kind, pa, pb, ov, iou, seed, (h, w), window)

        def rank(p: BasePair) -> tuple[bool, float, float]:  # unusable last, then off the band
            usable = _usable(p.a, walls) and _usable(p.b, walls)
            return not usable, max(min_overlap - p.overlap, p.overlap - max_overlap, 0.0), -p.overlap

        if best is None or rank(cand) < rank(best):
            best = cand
        if rank(cand)[:2] == (False, 0.0):
            return cand
    assert best is not None
    return best


def _known(p: Partial) -> int:
    return int(np.count_nonzero(p.grid.cells != UNKNOWN))


def _usable(p: Partial, walls: float) -> bool:
    """Enough known cells, and walls among them (a crop of open floor is no robot's map)."""
    return _known(p) > 500 and structure(p.grid.cells) >= walls


def make_pair(
    base: BasePair,
    rotation_deg: float,
    scale: float = 1.0,
    sweep: str = "",
    declare_true_resolution: bool = False,
) -> PairCase:
    """Rotate/scale ``base.b`` and record the exact transform from its pixels to ``base.a``'s.

    With ``declare_true_resolution`` the scaled map declares its real cell size
    (``resolution / scale``), as a robot mapping at a finer resolution would; otherwise it keeps
    the original resolution (the report's protocol: image scaled, metadata unchanged)."""
    a, b = base.a, base.b
    warped, wmat = rotate_scale(b.grid.cells, rotation_deg, scale)
    # b_raw -> full: + (c0b, r0b); full -> a: - (c0a, r0a)
    shift = np.array([b.offset[1] - a.offset[1], b.offset[0] - a.offset[0]], float)
    inv = cv2.invertAffineTransform(wmat)
    truth = inv.copy()
    truth[:, 2] += shift
    res = b.grid.resolution / scale if declare_true_resolution else b.grid.resolution
    gb = GridMap(cells=warped, resolution=res, origin=(0.0, 0.0, 0.0), name="b")
    ga = GridMap(cells=a.grid.cells, resolution=a.grid.resolution, origin=a.grid.origin, name="a")
    case_id = f"{sweep or base.kind}:{base.map_name}:s{base.seed}:r{rotation_deg:g}:x{scale:g}"
    return PairCase(
        case_id=case_id,
        sweep=sweep,
        map_name=base.map_name,
        kind=base.kind,
        a=ga,
        b=gb,
        truth=truth,
        rotation_deg=float(rotation_deg),
        scale=float(scale),
        overlap=base.overlap,
        iou=base.iou,
        seed=base.seed,
    )


def multi_partials(
    full: GridMap,
    n: int,
    side: int,
    seed: int,
    kind: Kind = "explored",
    lidar: LidarConfig = LidarConfig(),
) -> list[tuple[GridMap, np.ndarray]]:
    """``n`` partial maps of exactly ``side`` x ``side`` cells tiling ``full`` with overlap
    (a grid of windows), each rotated by a random quarter turn.  Returns (map, truth) pairs
    where ``truth`` (2x3) maps the partial's pixels to ``full``'s pixels.  An explored partial
    is what a robot confined to its window saw, cut to the window."""
    rng = np.random.default_rng(seed)
    h, w = full.cells.shape
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    out = []
    for i in range(n):
        gr, gc = divmod(i, cols)
        r0 = 0 if rows == 1 else round(gr * (h - side) / (rows - 1))
        c0 = 0 if cols == 1 else round(gc * (w - side) / (cols - 1))
        window = (r0, c0, r0 + side, c0 + side)
        if kind == "crop":
            cells = full.cells[r0 : r0 + side, c0 : c0 + side].copy()
        else:
            margin = round(lidar.max_range_m / full.resolution * 0.5)
            region = (r0 + margin, c0 + margin, r0 + side - margin, c0 + side - margin)
            # enough waypoints to cover the window, one per ~300 m^2
            n_wp = max(10, int((side * full.resolution) ** 2 / 300))
            poses = plan_route(full, rng, region, n_wp, lidar)
            seen = cast_rays(
                full.cells,
                poses,
                lidar.max_range_m / full.resolution,
                lidar.n_rays,
                lidar.ray_step_cells,
                rng,
            )
            cells = seen[window[0] : window[2], window[1] : window[3]].copy()
        k = int(rng.integers(4))
        warped, wmat = rotate_scale(cells, 90.0 * k)
        truth = cv2.invertAffineTransform(wmat)
        truth[:, 2] += (c0, r0)
        out.append((GridMap(cells=warped, resolution=full.resolution, name=f"part{i}"), truth))
    return out
