"""Exact radius tests on points bucketed in cubic cells: is some point within r_i of query q_i?

The support figures (edge.candidates: agreement and coverage) ask this of thousands of
queries a pose, and a KD-tree search per query costs more than the whole answer needs.
Here the points go into cells of side s >= max r_i (a counting sort, built per call:
O(N + cells)), and each query looks at the 3 x 3 x 3 cells around its own:

    hit_i = exists j : ||p_j - q_i||^2 <= r_i^2

exactly the tree's ``d(q_i) <= r_i``, since every point within r_i <= s of q_i lies in
those 27 cells. The side grows past max r_i only to keep the grid under MAX_CELLS
(a wide cloud of points), which costs a query more points, never a miss.
"""
from __future__ import annotations

import numba as nb
import numpy as np

MAX_CELLS = 1 << 21  # cells of the dense grid (8 MB of int32 offsets)


@nb.njit(cache=True, nogil=True)
def _sort(points, origin, side, dims):
    """Counting sort of points (N,3) into the cells: (start (cells+1,) int32, order (N,) int32)."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    n = points.shape[0]
    cell = np.empty(n, np.int64)
    start = np.zeros(nx * ny * nz + 1, np.int32)
    for j in range(n):
        a = int((points[j, 0] - origin[0]) / side)
        b = int((points[j, 1] - origin[1]) / side)
        c = int((points[j, 2] - origin[2]) / side)
        cell[j] = (a * ny + b) * nz + c
        start[cell[j] + 1] += 1
    for k in range(1, start.shape[0]):
        start[k] += start[k - 1]
    fill = start[:-1].copy()
    order = np.empty(n, np.int32)
    for j in range(n):
        order[fill[cell[j]]] = j
        fill[cell[j]] += 1
    return start, order


@nb.njit(cache=True, nogil=True)
def _range(a):
    """(min, max) of a 1-D array in one pass (NaN when it holds one)."""
    lo, hi = np.inf, -np.inf
    for x in a:
        if x != x:
            return np.nan, np.nan
        lo, hi = min(lo, x), max(hi, x)
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _box(p):
    """The per-axis (min (3,), max (3,)) of points (N,3), N >= 1."""
    lo, hi = p[0].copy(), p[0].copy()
    for j in range(1, p.shape[0]):
        for k in range(3):
            lo[k], hi[k] = min(lo[k], p[j, k]), max(hi[k], p[j, k])
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _within(points, start, order, origin, side, dims, queries, radii):
    nx, ny, nz = dims[0], dims[1], dims[2]
    out = np.zeros(queries.shape[0], np.bool_)
    for i in range(queries.shape[0]):
        q0, q1, q2 = queries[i, 0], queries[i, 1], queries[i, 2]
        r2 = radii[i] * radii[i]
        fa = np.floor((q0 - origin[0]) / side)
        fb = np.floor((q1 - origin[1]) / side)
        fc = np.floor((q2 - origin[2]) / side)
        if not (-1 <= fa <= nx and -1 <= fb <= ny and -1 <= fc <= nz):
            continue  # more than a cell outside the points' box (or not a number)
        a0, b0, c0 = int(fa), int(fb), int(fc)
        found = False
        for a in range(max(a0 - 1, 0), min(a0 + 2, nx)):
            for b in range(max(b0 - 1, 0), min(b0 + 2, ny)):
                for c in range(max(c0 - 1, 0), min(c0 + 2, nz)):
                    k = (a * ny + b) * nz + c
                    for s in range(start[k], start[k + 1]):
                        j = order[s]
                        e0, e1, e2 = points[j, 0] - q0, points[j, 1] - q1, points[j, 2] - q2
                        if e0 * e0 + e1 * e1 + e2 * e2 <= r2:
                            found = True
                            break
                    if found:
                        break
                if found:
                    break
            if found:
                break
        out[i] = found
    return out


def within(points: np.ndarray, queries: np.ndarray, radii: np.ndarray | float) -> np.ndarray:
    """Whether some point of points (N,3) lies within radii[i] of queries[i] (Q,3), (Q,) bool.

    radii: (Q,) or one value, metres (>= 0; finite). Same units and frame for both point sets.
    """
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radii, np.float64), (len(q),)))
    if len(p) == 0 or len(q) == 0:
        return np.zeros(len(q), bool)
    r_min, r_max = _range(r)
    if not (r_min >= 0 and np.isfinite(r_max)):
        raise ValueError("radii must be finite and >= 0")
    lo, hi = _box(p)  # numpy's axis-0 reductions of an (N,3) array cost more than the search
    span = np.maximum(hi - lo, 0.0)
    side = max(float(r_max), float(np.prod(span) / MAX_CELLS) ** (1 / 3), 1e-9)
    dims = (np.floor(span / side).astype(np.int64) + 1)
    while int(np.prod(dims)) > MAX_CELLS:  # a flat cloud: the volume bound above does not hold
        side *= 2.0
        dims = np.floor(span / side).astype(np.int64) + 1
    start, order = _sort(p, lo, side, dims)
    return _within(p, start, order, lo, side, dims, q, r)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels."""
    within(np.zeros((2, 3)), np.ones((1, 3)), 0.5)
