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


@nb.njit(cache=True, nogil=True, inline="always")
def _hit(points, start, order, origin, side, dims, q0, q1, q2, r2):
    """Whether some point lies within sqrt(r2) of (q0, q1, q2): the 3 x 3 x 3 cells around its own."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    fa = np.floor((q0 - origin[0]) / side)
    fb = np.floor((q1 - origin[1]) / side)
    fc = np.floor((q2 - origin[2]) / side)
    if not (-1 <= fa <= nx and -1 <= fb <= ny and -1 <= fc <= nz):
        return False  # more than a cell outside the points' box (or not a number)
    a0, b0, c0 = int(fa), int(fb), int(fc)
    for a in range(max(a0 - 1, 0), min(a0 + 2, nx)):
        for b in range(max(b0 - 1, 0), min(b0 + 2, ny)):
            for c in range(max(c0 - 1, 0), min(c0 + 2, nz)):
                k = (a * ny + b) * nz + c
                for s in range(start[k], start[k + 1]):
                    j = order[s]
                    e0, e1, e2 = points[j, 0] - q0, points[j, 1] - q1, points[j, 2] - q2
                    if e0 * e0 + e1 * e1 + e2 * e2 <= r2:
                        return True
    return False


@nb.njit(cache=True, nogil=True)
def _within(points, start, order, origin, side, dims, queries, radii):
    out = np.zeros(queries.shape[0], np.bool_)
    for i in range(queries.shape[0]):
        out[i] = _hit(points, start, order, origin, side, dims, queries[i, 0], queries[i, 1], queries[i, 2],
                      radii[i] * radii[i])
    return out


@nb.njit(cache=True, nogil=True)
def _within_posed(points, start, order, origin, side, dims, queries, radii, R, t):
    """Hits (H,) of the queries moved into the points' frame by each pose, R[h]^T (q - t[h])."""
    H = R.shape[0]
    hits = np.zeros(H, np.int64)
    for h in range(H):
        for i in range(queries.shape[0]):
            d0, d1, d2 = queries[i, 0] - t[h, 0], queries[i, 1] - t[h, 1], queries[i, 2] - t[h, 2]
            q0 = d0 * R[h, 0, 0] + d1 * R[h, 1, 0] + d2 * R[h, 2, 0]
            q1 = d0 * R[h, 0, 1] + d1 * R[h, 1, 1] + d2 * R[h, 2, 1]
            q2 = d0 * R[h, 0, 2] + d1 * R[h, 1, 2] + d2 * R[h, 2, 2]
            if _hit(points, start, order, origin, side, dims, q0, q1, q2, radii[i] * radii[i]):
                hits[h] += 1
    return hits


def _index(p: np.ndarray, r: np.ndarray):
    """The cells of points p (N,3) for radii r (Q,): (start, order, origin, side, dims)."""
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
    return start, order, lo, side, dims


def _arrays(points, queries, radii):
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
    return p, q, np.ascontiguousarray(np.broadcast_to(np.asarray(radii, np.float64), (len(q),)))


def within(points: np.ndarray, queries: np.ndarray, radii: np.ndarray | float) -> np.ndarray:
    """Whether some point of points (N,3) lies within radii[i] of queries[i] (Q,3), (Q,) bool.

    radii: (Q,) or one value, metres (>= 0; finite). Same units and frame for both point sets.
    """
    p, q, r = _arrays(points, queries, radii)
    if len(p) == 0 or len(q) == 0:
        return np.zeros(len(q), bool)
    return _within(p, *_index(p, r), q, r)


def fraction_within_posed(points: np.ndarray, queries: np.ndarray, radii: np.ndarray | float, R: np.ndarray,
                          t: np.ndarray) -> np.ndarray:
    """For each pose R (H,3,3), t (H,3) (points' frame to the queries'), the fraction (H,) of queries
    (Q,3) with some point of points (N,3) within radii[i] of R^T (q_i - t): within() of the queries
    moved into the points' frame, without the (H,Q,3) array. 0 without points or queries."""
    p, q, r = _arrays(points, queries, radii)
    R, t = np.ascontiguousarray(R, np.float64), np.ascontiguousarray(t, np.float64)
    if len(p) == 0 or len(q) == 0:
        return np.zeros(len(R))
    return _within_posed(p, *_index(p, r), q, r, R, t) / len(q)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels."""
    within(np.zeros((2, 3)), np.ones((1, 3)), 0.5)
    fraction_within_posed(np.zeros((2, 3)), np.ones((1, 3)), 0.5, np.eye(3)[None], np.zeros((1, 3)))
