"""Global consistency over the match graph.

Nodes are maps, edges are accepted pair transforms. :func:`solve_poses`
chooses the connected component to merge, builds a maximum spanning tree by
confidence, composes initial poses along it from the reference, checks every
other edge against them (loop closure; an edge that disagrees is dropped and
reported), then refines all poses jointly by linear least squares over the
inlier correspondences of every kept edge: each pose is a similarity
``x' = a x - b y + tx, y' = b x + a y + ty``, linear in ``(a, b, tx, ty)``,
with the reference held at identity. When every edge was rigid the rotation
part is then projected back to the tree's scale and translations re-solved.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fleetmesh.mapmerge.match import apply, compose, invert

__all__ = ["LOOP_TOLERANCE", "Edge", "GraphSolution", "components", "solve_poses"]

#: A non-tree edge whose RMS disagreement with the tree's poses exceeds this (px) is dropped.
LOOP_TOLERANCE = 6.0


@dataclass
class Edge:
    """An accepted pair: ``transform`` maps pixel coords of ``j`` into pixel coords of ``i``."""

    i: int
    j: int
    transform: np.ndarray
    weight: float
    points_j: np.ndarray
    rigid: bool = True


@dataclass
class GraphSolution:
    """Poses (2x3, node pixels -> reference pixels) of the merged component."""

    reference: int
    nodes: list[int]
    poses: dict[int, np.ndarray]
    tree_edges: list[tuple[int, int]] = field(default_factory=list)
    loop_edges: list[tuple[int, int]] = field(default_factory=list)
    dropped_edges: dict[tuple[int, int], str] = field(default_factory=dict)
    residuals: dict[tuple[int, int], float] = field(default_factory=dict)


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, x: int) -> int:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, x: int, y: int) -> bool:
        rx, ry = self.find(x), self.find(y)
        if rx == ry:
            return False
        self.parent[max(rx, ry)] = min(rx, ry)
        return True


def components(n: int, edges: list[Edge]) -> list[list[int]]:
    """Connected components (sorted node lists), in order of first node."""
    uf = _UnionFind(n)
    for e in edges:
        uf.union(e.i, e.j)
    groups: dict[int, list[int]] = {}
    for k in range(n):
        groups.setdefault(uf.find(k), []).append(k)
    return sorted(groups.values(), key=lambda g: g[0])


def _edge_residual(e: Edge, poses: dict[int, np.ndarray]) -> float:
    p = e.points_j
    q = apply(e.transform, p)
    d = apply(poses[e.i], q) - apply(poses[e.j], p)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


Terms = Callable[[int, np.ndarray, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int | None], None]
"""``terms(node, points, sign, ax, ay, bx, by, column)`` adds one side of an edge's equations."""


def _linear_solve(edges: list[Edge], free: list[int], unknowns: int, terms: Terms) -> dict[int, np.ndarray]:
    """Weighted linear least squares over every edge's point correspondences.

    For each edge the points of node ``j`` (``p``) and the same points mapped
    into node ``i``'s frame (``q``) must land on the same spot: ``terms`` writes
    each side's contribution (``+`` for i, ``-`` for j) into the x and y rows,
    with ``column`` the first of the node's ``unknowns`` parameters (None for
    the reference, whose pose is fixed). Returns each free node's parameters.
    """
    col = {k: unknowns * n for n, k in enumerate(free)}
    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []
    for e in edges:
        p = e.points_j
        q = apply(e.transform, p)
        w = math.sqrt(max(e.weight, 1e-3) / len(p))
        ax = np.zeros((len(p), unknowns * len(free)))
        ay = np.zeros((len(p), unknowns * len(free)))
        bx = np.zeros(len(p))
        by = np.zeros(len(p))
        for node, pts, sign in ((e.i, q, 1.0), (e.j, p, -1.0)):
            terms(node, pts, sign, ax, ay, bx, by, col.get(node))
        rows += [w * ax, w * ay]
        rhs += [w * bx, w * by]
    sol, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return {k: sol[col[k] : col[k] + unknowns] for k in free}


def _similarity_terms(
    node: int,
    pts: np.ndarray,
    sign: float,
    ax: np.ndarray,
    ay: np.ndarray,
    bx: np.ndarray,
    by: np.ndarray,
    c: int | None,
) -> None:
    # unknowns (a, b, tx, ty) of [[a, -b, tx], [b, a, ty]]
    x, y = pts[:, 0], pts[:, 1]
    if c is None:
        bx -= sign * x
        by -= sign * y
        return
    ax[:, c] += sign * x
    ax[:, c + 1] += -sign * y
    ax[:, c + 2] += sign
    ay[:, c] += sign * y
    ay[:, c + 1] += sign * x
    ay[:, c + 3] += sign


def _least_squares(
    nodes: list[int], reference: int, edges: list[Edge], poses: dict[int, np.ndarray], rigid: bool
) -> dict[int, np.ndarray]:
    free = [k for k in nodes if k != reference]
    if not free:
        return poses
    out = dict(poses)
    for k, (a, b, tx, ty) in _linear_solve(edges, free, 4, _similarity_terms).items():
        out[k] = np.array([[a, -b, tx], [b, a, ty]])
    if rigid:
        # hold each pose's scale at the tree's (the resolutions' ratio) and re-solve translations
        for k in free:
            s_tree = math.sqrt(abs(np.linalg.det(poses[k][:, :2])))
            a, b = out[k][0, 0], out[k][1, 0]
            norm = math.hypot(a, b) or 1.0
            out[k][:, :2] = np.array([[a, -b], [b, a]]) * (s_tree / norm)

        def translation_terms(
            node: int,
            pts: np.ndarray,
            sign: float,
            ax: np.ndarray,
            ay: np.ndarray,
            bx: np.ndarray,
            by: np.ndarray,
            c: int | None,
        ) -> None:
            # unknowns (tx, ty); the linear part is held
            rot = (pts @ out[node][:, :2].T) if c is not None else pts
            bx -= sign * rot[:, 0]
            by -= sign * rot[:, 1]
            if c is not None:
                ax[:, c] += sign
                ay[:, c + 1] += sign

        for k, t in _linear_solve(edges, free, 2, translation_terms).items():
            out[k][:, 2] = t
    return out


def solve_poses(nodes: list[int], reference: int, edges: list[Edge]) -> GraphSolution:
    """Poses of ``nodes`` (one connected component) in the reference's pixel frame.

    ``edges`` are the accepted pairs among ``nodes``; ties in confidence are
    broken by node indices, so the result depends only on node numbering.
    """
    node_set = set(nodes)
    edges = [e for e in edges if e.i in node_set and e.j in node_set]
    order = sorted(edges, key=lambda e: (-e.weight, min(e.i, e.j), max(e.i, e.j)))
    uf = _UnionFind(max(nodes) + 1 if nodes else 1)
    tree: list[Edge] = []
    rest: list[Edge] = []
    for e in order:
        (tree if uf.union(e.i, e.j) else rest).append(e)
    poses: dict[int, np.ndarray] = {reference: np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])}
    pending = list(tree)
    while pending:
        progressed = False
        for e in list(pending):
            if e.i in poses and e.j not in poses:
                poses[e.j] = compose(poses[e.i], e.transform)
            elif e.j in poses and e.i not in poses:
                poses[e.i] = compose(poses[e.j], invert(e.transform))
            elif e.i not in poses:
                continue
            pending.remove(e)
            progressed = True
        if not progressed:
            break
    sol = GraphSolution(reference=reference, nodes=sorted(poses), poses=poses)
    sol.tree_edges = [(e.i, e.j) for e in tree]
    kept = list(tree)
    for e in rest:
        r = _edge_residual(e, poses)
        sol.residuals[(e.i, e.j)] = r
        if r <= LOOP_TOLERANCE:
            kept.append(e)
            sol.loop_edges.append((e.i, e.j))
        else:
            sol.dropped_edges[(e.i, e.j)] = f"inconsistent with the other pairs (loop residual {r:.1f} px)"
    if sol.loop_edges:
        rigid = all(e.rigid for e in kept)
        sol.poses = _least_squares(sol.nodes, reference, kept, poses, rigid)
    for e in kept:
        sol.residuals[(e.i, e.j)] = _edge_residual(e, sol.poses)
    return sol
