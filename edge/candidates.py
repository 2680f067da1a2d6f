"""Candidate blobs: the separate things a segmentation mask covers, and how well the scene supports each pose.

A network trained on synthetic images also segments similarly coloured things
in a real scene. Voting over every segmented pixel at once then mixes the
object's votes with theirs (measured outside the repo: 34 mm off, 441 mm in
clutter). Each blob is posed on its own instead, and the scene picks one.

Blobs. On the network grid, the segmented pixels with depth are nodes of a
graph; 8-neighbours are joined when their back-projected points are closer
than ``gap`` (metres). Its connected components are the blobs: single linkage
on the grid, so a blob ends where the mask ends or where the depth jumps (a
thing standing in front of the object, touching it in the image, is a blob of
its own). A blob wider than the object (copies touching side by side at the
same depth) is split by k-means into the fewest parts no wider than the object.
Blobs with fewer than ``min_points`` points are dropped; the rest come largest
first.

How well the scene supports a pose of one blob, all factors in 0..1:

    agreement  a = |{p in blob : d(p, posed model) <= thr}| / |blob|
    coverage   c = |{m in V : d(m, blob) <= thr}| / |V|
    visible    v = |V| / |F|
    support    s = a * c                    (poses of the same blob: edge.register)
    blob rank  s * min(1, v / v_enough)     (poses of different blobs, or passes)

F: the posed model's points whose normal faces the camera and which project onto
a grid pixel with depth; V: those of F the scene does not hide, i.e. whose pixel's
depth is not in front of them by more than thr. Agreement alone ranks a small blob
that the model fits well above the object (a 35-65 px false blob scored 0.97);
coverage asks how much of the surface the pose would show the blob explains, and a
model surface floating in front of the scene counts against it. An occluder hiding
part of a right pose costs it nothing in coverage (else a wrong pose that shows the
visible patch on a side nothing hides beats it). Between blobs, v counts only below
v_enough (VISIBLE_ENOUGH, below the ok rule's least visible share): a corner peeking from
behind a board, or a wrong pose that hides most of itself behind the scene, loses to
the object seen well; but the target half behind another thing must not lose to a
look-alike seen whole (as s * v made it: the peach behind a ball, 8 of 24 frames
right, against 20 of 24 with the cap). All are fractions, so passes on different
grids (first pass, zoom) compare.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from edge import cells, geometry, sensors
from edge.icp import ModelSurface, grid_inliers

# the 4 neighbour offsets (dy, dx) that, with their mirror images, make 8-connectivity
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))


def blobs(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, gap: float, min_points: int,
          max_extent: float | None = None, max_parts: int = 8) -> list[np.ndarray]:
    """The blobs of a segmentation on the network grid, largest first.

    mask: (h,w) bool, segmented pixels; depth: (h,w) metres on the same grid (<= 0: none);
    K: that grid's intrinsics; gap: metres between neighbouring points that still join them.
    max_extent (metres, e.g. the object's diameter): a blob wider than this cannot be one
    object (copies touching at the same depth) and is split (split_wide).
    Returns (h,w) bool masks (segmented pixels with depth only), each with >= min_points pixels.
    """
    valid = mask & np.isfinite(depth) & (depth > 0)
    n = int(valid.sum())
    if n < max(1, min_points):
        return []
    # the work on the bounding box of the pixels only (K shifted to it)
    ys, xs = np.nonzero(valid.any(1))[0], np.nonzero(valid.any(0))[0]
    y0, y1, x0, x1 = ys[0], ys[-1] + 1, xs[0], xs[-1] + 1
    box = valid[y0:y1, x0:x1]
    h, w = box.shape
    index = np.full((h, w), -1, np.int64)
    index[box] = np.arange(n)
    Kc = np.array(K, np.float64)
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    pts = geometry.backproject_image(np.where(box, depth[y0:y1, x0:x1], 0), Kc)
    rows, cols = [], []
    for dy, dx in _NEIGHBOURS:
        # pixel (y, x) and its neighbour (y + dy, x + dx), both inside the grid
        ya, yb = slice(0, h - dy), slice(dy, h)
        xa, xb = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        both = box[ya, xa] & box[yb, xb]
        d2 = np.sum((pts[ya, xa][both] - pts[yb, xb][both]) ** 2, axis=-1)
        near = d2 < gap * gap
        rows.append(index[ya, xa][both][near])
        cols.append(index[yb, xb][both][near])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    if max_extent is not None:
        labels = split_wide(pts[box], labels, max_extent, max_parts, min_size=min_points)
    sizes = np.bincount(labels)
    out = []
    for lab in np.argsort(-sizes, kind="stable"):
        if sizes[lab] < min_points:
            break
        m = np.zeros(valid.shape, bool)
        m[y0:y1, x0:x1][box] = labels == lab
        out.append(m)
    return out


EXTENT_QUANTILE = 0.98  # of the pairwise distances: a few flying pixels do not make a blob wide


def extent(points: np.ndarray, sample: int = 400) -> float:
    """The width of a point set (N,3): the EXTENT_QUANTILE quantile of its pairwise distances
    (on an even subsample of at most `sample` points), metres."""
    from scipy.spatial.distance import pdist

    p = np.asarray(points, np.float64)
    if len(p) < 2:
        return 0.0
    p = p[np.linspace(0, len(p) - 1, min(sample, len(p))).astype(int)]
    return float(np.quantile(pdist(p), EXTENT_QUANTILE))


def split_wide(points: np.ndarray, labels: np.ndarray, max_extent: float, max_parts: int = 8,
               min_size: int = 4) -> np.ndarray:
    """labels (N,) of points (N,3) with every component wider than max_extent (extent) split by
    k-means into the fewest parts (2..max_parts) that are each at most max_extent wide
    (max_parts parts if none is). Components under min_size points are left whole (their parts
    would be dropped as blobs anyway). k-means is seeded: the same points give the same parts."""
    from scipy.cluster.vq import kmeans2

    out = labels.copy()
    nxt = int(labels.max()) + 1 if len(labels) else 0
    for lab in np.unique(labels):
        idx = np.flatnonzero(labels == lab)
        if len(idx) < max(4, min_size) or _narrow(points[idx], max_extent):
            continue
        best = None
        for k in range(2, max_parts + 1):
            _, part = kmeans2(points[idx], k, minit="++", seed=np.random.default_rng(0))
            best = part
            if all(_narrow(points[idx[part == j]], max_extent) for j in range(k) if np.any(part == j)):
                break
        for j in range(1, int(best.max()) + 1):
            out[idx[best == j]] = nxt
            nxt += 1
    return out


def _narrow(points: np.ndarray, max_extent: float) -> bool:
    """extent(points) <= max_extent, without the pairwise distances when a bound on every one of them
    is short enough: the bounding box's diagonal, or twice the largest distance from the centroid."""
    if float(np.linalg.norm(np.ptp(points, axis=0))) <= max_extent:
        return True
    if 2.0 * float(np.sqrt(np.max(np.sum((points - points.mean(0)) ** 2, axis=1)))) <= max_extent:
        return True
    return extent(points) <= max_extent


def coverage(points: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray, K: np.ndarray,
             depth: np.ndarray, distance: float, sensor: str = "none") -> tuple[float, float]:
    """Coverage c and visible fraction v (module docstring) of one pose of a blob.

    points: (N,3) camera-frame points of the blob; surface: the model (points, normals);
    K, depth: the grid the blob comes from. The distance widens with the sensor's depth
    noise at each model point's depth, as in the agreement.
    """
    c, v = coverage_many(points, surface, np.asarray(R)[None], np.asarray(t)[None], K, depth, distance, sensor)
    return float(c[0]), float(v[0])


@nb.njit(cache=True, nogil=True)
def _facing(R, t, P, N, K, depth):
    """The posed model points that face the camera and project onto a grid pixel with depth.

    R (H,3,3), t (H,3), P, N (M,3) model points and normals, K (3,3), depth (h,w). Returns
    their pose (F,) int64, camera-frame position (F,3) and the depth at their pixel (F,).
    """
    H, M = R.shape[0], P.shape[0]
    h, w = depth.shape
    owner = np.empty(H * M, np.int64)
    xs = np.empty((H * M, 3))
    zd = np.empty(H * M)
    f = 0
    for k in range(H):
        for m in range(M):
            x0 = R[k, 0, 0] * P[m, 0] + R[k, 0, 1] * P[m, 1] + R[k, 0, 2] * P[m, 2] + t[k, 0]
            x1 = R[k, 1, 0] * P[m, 0] + R[k, 1, 1] * P[m, 1] + R[k, 1, 2] * P[m, 2] + t[k, 1]
            x2 = R[k, 2, 0] * P[m, 0] + R[k, 2, 1] * P[m, 1] + R[k, 2, 2] * P[m, 2] + t[k, 2]
            n0 = R[k, 0, 0] * N[m, 0] + R[k, 0, 1] * N[m, 1] + R[k, 0, 2] * N[m, 2]
            n1 = R[k, 1, 0] * N[m, 0] + R[k, 1, 1] * N[m, 1] + R[k, 1, 2] * N[m, 2]
            n2 = R[k, 2, 0] * N[m, 0] + R[k, 2, 1] * N[m, 1] + R[k, 2, 2] * N[m, 2]
            if x0 * n0 + x1 * n1 + x2 * n2 >= 0 or x2 <= 1e-6:
                continue
            u = np.floor(K[0, 0] * x0 / x2 + K[0, 2] + 0.5)
            v = np.floor(K[1, 1] * x1 / x2 + K[1, 2] + 0.5)
            if u < 0 or u >= w or v < 0 or v >= h:
                continue
            d = depth[int(v), int(u)]
            if d <= 0:
                continue
            owner[f] = k
            xs[f, 0], xs[f, 1], xs[f, 2] = x0, x1, x2
            zd[f] = d
            f += 1
    return owner[:f], xs[:f], zd[:f]


def facing(surface: ModelSurface, R: np.ndarray, t: np.ndarray, K: np.ndarray,
           depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One pose's model points that face the camera and fall on a pixel of the grid with depth:
    their camera-frame position (F,3) and the grid's depth at their pixel (F,) (what the coverage
    and the colour check read, edge.colour)."""
    _, xs, zd = _facing(np.ascontiguousarray(R, np.float64)[None], np.ascontiguousarray(t, np.float64).reshape(1, 3),
                        np.ascontiguousarray(surface.points), np.ascontiguousarray(surface.normals),
                        np.asarray(K, np.float64), np.ascontiguousarray(depth, np.float64))
    return xs, zd


def coverage_many(points: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                  depth: np.ndarray, distance: float, sensor: str = "none",
                  model_step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Coverage and visible fraction (H,), (H,) of H poses R (H,3,3), t (H,3) of one blob at once.

    model_step: every model_step-th model point only (a cheaper, coarser figure).
    """
    R, t = np.ascontiguousarray(R, np.float64), np.ascontiguousarray(t, np.float64)
    H = len(R)
    if len(points) == 0:
        return np.zeros(H), np.zeros(H)
    P = np.ascontiguousarray(surface.points[::model_step])
    N = np.ascontiguousarray(surface.normals[::model_step])
    which, xs, zd = _facing(R, t, P, N, np.asarray(K, np.float64), np.ascontiguousarray(depth, np.float64))
    thr = sensors.inlier_thresholds(sensor, xs[:, 2], distance)
    seen = zd >= xs[:, 2] - thr  # V: not hidden by a scene point in front of it
    n_facing = np.bincount(which, minlength=H)
    which, xs, thr = which[seen], xs[seen], thr[seen]
    n_seen = np.bincount(which, minlength=H)
    visible = np.where(n_facing > 0, n_seen / np.maximum(n_facing, 1), 0.0)
    if len(which) == 0:
        return np.zeros(H), visible
    hits = np.bincount(which, weights=cells.within(points, xs, thr).astype(np.float64), minlength=H)
    return np.where(n_seen > 0, hits / np.maximum(n_seen, 1), 0.0), visible


def agreement_many(points: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray,
                   distance: float, sensor: str = "none", coarse: bool = False) -> np.ndarray:
    """Fraction of camera-frame points (N,3) within the inlier distance of each posed model, (H,).

    R (H,3,3), t (H,3). Each point goes into the model frame, x_m = R^T (x - t), and counts when
    its nearest model point is closer than max(distance, 3 sigma_z(z)) of the sensor's depth
    noise at the point's depth z (edge.sensors; "none": distance). coarse: nearest model points
    from the surface's NearestGrid (edge.icp).
    """
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    if len(points) == 0:
        return np.zeros(len(R))
    pts = np.asarray(points, np.float64)
    thr = sensors.inlier_thresholds(sensor, pts[:, 2], distance)
    if coarse:
        return grid_inliers(pts, thr, surface, R, t)
    return cells.fraction_within_posed(surface.points, pts, thr, R, t)


def support(agreement: float, covered: float) -> float:
    """How well the scene supports a pose of a blob: agreement x coverage (module docstring)."""
    return float(agreement) * float(covered)


VISIBLE_ENOUGH = 0.4  # a pose that shows this share of its camera-facing surface is seen well enough


def blob_rank(agreement: float, covered: float, visible: float) -> float:
    """How well the scene supports a pose and its blob against other blobs:
    support x min(1, visible / VISIBLE_ENOUGH)."""
    return support(agreement, covered) * min(1.0, float(visible) / VISIBLE_ENOUGH)
