"""Point-to-plane ICP refinement of a pose against the scene depth.

The model side is fixed (points + normals in the model frame, one cKDTree
built per bundle); the scene points (depth pixels around the object) are
moved into the model frame with the current pose, matched to their nearest
model point, and the linearised point-to-plane error

    E(w, d) = sum_i ( (q_i + w x q_i + d - p_i) . n_i )^2

is minimised for a small rotation w and translation d (Chen & Medioni 1991,
Low 2004). Pairs farther than a shrinking threshold are dropped, which keeps
background and occluder pixels out. No ground truth anywhere.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from edge import geometry


@dataclass
class NearestGrid:
    """The nearest model point of every voxel centre of a box around the model (model frame).

    A lookup is one array index instead of a tree search; the point found is the nearest to
    the query's voxel centre, so its distance may exceed the nearest one's by up to a voxel
    diagonal (twice the query's distance to that centre). The ICP steps look pairs up here (a
    fine grid with a search of the found point's neighbours for the refinement); the figures
    the ok rule reads (edge.candidates) are exact (edge.cells), but for the coarse starts'.
    """
    origin: np.ndarray  # (3,) corner of voxel (0,0,0), metres
    voxel: float
    index: np.ndarray  # (X,Y,Z) int32 model point indices

    @classmethod
    def around(cls, points: np.ndarray, tree: cKDTree, margin: float, voxel: float) -> "NearestGrid":
        lo = points.min(0) - margin
        shape = np.ceil((points.max(0) + margin - lo) / voxel).astype(int) + 1
        axes = [lo[i] + voxel * np.arange(shape[i]) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        _, idx = tree.query(centres, workers=-1)
        return cls(lo, float(voxel), idx.reshape(tuple(shape)).astype(np.int32))

    def query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) query points -> their voxel's nearest model point index (N,) (0 outside the box)
        and whether each is inside the box (N,) bool."""
        ijk = np.floor((q - self.origin) / self.voxel + 0.5).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.index.shape)), axis=1)
        ijk[~inside] = 0
        return self.index[ijk[:, 0], ijk[:, 1], ijk[:, 2]], inside


FINE_MARGIN = 0.15  # of the extent (>= the diameter), around the fine grid
NEIGHBOURS = 8  # model points searched around the fine grid's (ModelSurface.neighbours)


@dataclass
class ModelSurface:
    """Model points (M,3) float64, unit normals (M,3), and their KD tree (model frame, metres)."""
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    _grid: NearestGrid | None = field(default=None, repr=False, compare=False)

    _fine: NearestGrid | None = field(default=None, repr=False, compare=False)
    _neighbours: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def extent(self) -> float:
        """The diagonal of the model points' box, metres."""
        return float(np.linalg.norm(np.ptp(self.points, axis=0)))

    def grid(self) -> NearestGrid:
        """The coarse NearestGrid of the model (built on first use): margin half the model's
        extent, a 32nd of it per voxel."""
        if self._grid is None:
            self._grid = NearestGrid.around(self.points, self.tree, 0.5 * self.extent, self.extent / 32)
        return self._grid

    def neighbours(self) -> np.ndarray:
        """(M,NEIGHBOURS) int64: each model point's nearest other points (built on first use)."""
        if self._neighbours is None:
            k = min(NEIGHBOURS + 1, len(self.points))
            self._neighbours = np.ascontiguousarray(self.tree.query(self.points, k=k)[1][:, 1:], np.int64)
        return self._neighbours

    def fine_grid(self) -> NearestGrid:
        """The fine NearestGrid (built on first use): a 96th of the extent per voxel, about the
        model points' spacing, and a margin of FINE_MARGIN of it, beyond the refinement's first
        pair threshold (a tenth of the diameter)."""
        if self._fine is None:
            self._fine = NearestGrid.around(self.points, self.tree, FINE_MARGIN * self.extent, self.extent / 96)
        return self._fine

    def nearest(self, q: np.ndarray, distance_upper_bound: float) -> tuple[np.ndarray, np.ndarray]:
        """Model-frame points (N,3) -> distance to their nearest model point (N,) (inf beyond
        distance_upper_bound) and its index (N,) (0 where inf), from the tree."""
        d, idx = self.tree.query(q, distance_upper_bound=distance_upper_bound)
        return d, np.where(np.isfinite(d), idx, 0)


@nb.njit(cache=True, nogil=True, inline="always")
def _cell(index, origin, voxel, q0, q1, q2):
    """The model point of the voxel holding model-frame point (q0, q1, q2) (NearestGrid.query); -1
    outside the grid's box."""
    nx, ny, nz = index.shape
    gi = int(np.floor((q0 - origin[0]) / voxel + 0.5))
    gj = int(np.floor((q1 - origin[1]) / voxel + 0.5))
    gk = int(np.floor((q2 - origin[2]) / voxel + 0.5))
    if gi < 0 or gj < 0 or gk < 0 or gi >= nx or gj >= ny or gk >= nz:
        return -1
    return index[gi, gj, gk]


@nb.njit(cache=True, nogil=True)
def _grid_inliers(points, thr, R, t, index, origin, voxel, mpts):
    """Fraction (H,) of camera-frame points (N,3) whose grid-nearest model point lies within
    thr (N,) of them, for each pose R (H,3,3), t (H,3) (model-to-camera)."""
    H, N = R.shape[0], points.shape[0]
    out = np.zeros(H)
    for h in range(H):
        hits = 0
        for i in range(N):
            p0, p1, p2 = points[i, 0] - t[h, 0], points[i, 1] - t[h, 1], points[i, 2] - t[h, 2]
            q0 = R[h, 0, 0] * p0 + R[h, 1, 0] * p1 + R[h, 2, 0] * p2  # R^T (p - t)
            q1 = R[h, 0, 1] * p0 + R[h, 1, 1] * p1 + R[h, 2, 1] * p2
            q2 = R[h, 0, 2] * p0 + R[h, 1, 2] * p1 + R[h, 2, 2] * p2
            j = _cell(index, origin, voxel, q0, q1, q2)
            if j < 0:
                continue
            e0, e1, e2 = q0 - mpts[j, 0], q1 - mpts[j, 1], q2 - mpts[j, 2]
            if e0 * e0 + e1 * e1 + e2 * e2 <= thr[i] * thr[i]:
                hits += 1
        out[h] = hits / N
    return out


def grid_inliers(points: np.ndarray, thr: np.ndarray, surface: ModelSurface, R: np.ndarray,
                 t: np.ndarray) -> np.ndarray:
    """Fraction (H,) of camera-frame points (N,3) within thr (N,) metres of each posed model
    (R (H,3,3), t (H,3)), their nearest model points from the coarse NearestGrid."""
    g = surface.grid()
    return _grid_inliers(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(thr, np.float64),
                         np.ascontiguousarray(R, np.float64), np.ascontiguousarray(t, np.float64),
                         g.index, g.origin, g.voxel, surface.points)


@dataclass
class IcpResult:
    R: np.ndarray  # (3,3) model-to-camera
    t: np.ndarray  # (3,)
    iterations: int
    inlier_fraction: float  # scene points within the final threshold
    rms: float  # point-to-plane RMS of the inliers, metres
    converged: bool


@dataclass
class IcpBatch:
    """H poses refined together (refine_many)."""
    R: np.ndarray  # (H,3,3) model-to-camera
    t: np.ndarray  # (H,3)
    moving: np.ndarray  # (H,) bool: had min_pairs pairs at every iteration
    threshold: float  # the last pair threshold, metres
    iterations: int
    converged: bool  # every pose moved less than the tolerance in the last iteration


def estimate_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals of a point set by PCA of the k nearest neighbours.

    points: (M,3). Returns (M,3): eigenvector of the smallest eigenvalue of
    each neighbourhood's covariance, oriented away from the centroid.
    """
    pts = np.asarray(points, np.float64)
    k = int(min(k, len(pts)))
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]  # (M,k,3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    outward = np.einsum("mi,mi->m", n, pts - pts.mean(0)) < 0
    n[outward] *= -1
    return n


def model_surface(points: np.ndarray, k: int = 12) -> ModelSurface:
    pts = np.asarray(points, np.float64)
    return ModelSurface(pts, estimate_normals(pts, k), cKDTree(pts))


def _solve_many(q: np.ndarray, p: np.ndarray, n: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Least-squares [w, d] (H,6) of the linearised point-to-plane error of H pair sets.

    q, p, n: (H,N,3) moved scene points, matched model points, their normals; keep: (H,N) bool,
    the pairs that count.
    """
    A = np.concatenate([np.cross(q, n), n], axis=-1) * keep[..., None]  # (H,N,6)
    b = -np.sum((q - p) * n, axis=-1) * keep
    At = A.transpose(0, 2, 1)
    return np.linalg.solve(At @ A + 1e-9 * np.eye(6), (At @ b[..., None]))[..., 0]


LOOKUPS = ("tree", "coarse", "fine")  # where refine_many finds each scene point's model point


@nb.njit(cache=True, nogil=True)
def _grid_icp(scene, Rc, tc, index, origin, voxel, mpts, mnrm, nbrs, max_distance, min_distance, iterations,
              tolerance, min_pairs):
    """refine_many's loop on a NearestGrid, pose by pose and point by point (no (H,N,3) arrays).

    Rc, tc: (H,3,3), (H,3) camera-to-model transforms, updated in place; nbrs: (M,k) each model
    point's k nearest others, searched from the voxel's point for the query's nearest (k = 0: the
    voxel's point). Returns (moving (H,) bool, last threshold, iterations run, converged).
    """
    H, N = Rc.shape[0], scene.shape[0]
    moving = np.ones(H, np.bool_)
    thr = max_distance
    it, converged = 0, False
    A = np.empty((6, 6))
    bvec = np.empty(6)
    row = np.empty(6)
    for it in range(1, iterations + 1):
        step = 0.0
        any_moving = False
        for h in range(H):
            if not moving[h]:
                continue
            A[:] = 0.0
            bvec[:] = 0.0
            pairs = 0
            for i in range(N):
                q0 = Rc[h, 0, 0] * scene[i, 0] + Rc[h, 0, 1] * scene[i, 1] + Rc[h, 0, 2] * scene[i, 2] + tc[h, 0]
                q1 = Rc[h, 1, 0] * scene[i, 0] + Rc[h, 1, 1] * scene[i, 1] + Rc[h, 1, 2] * scene[i, 2] + tc[h, 1]
                q2 = Rc[h, 2, 0] * scene[i, 0] + Rc[h, 2, 1] * scene[i, 1] + Rc[h, 2, 2] * scene[i, 2] + tc[h, 2]
                j = _cell(index, origin, voxel, q0, q1, q2)
                if j < 0:
                    continue
                e0, e1, e2 = q0 - mpts[j, 0], q1 - mpts[j, 1], q2 - mpts[j, 2]
                best = e0 * e0 + e1 * e1 + e2 * e2
                for m in range(nbrs.shape[1]):  # the voxel's point's neighbours: the query's own nearest
                    jm = nbrs[j, m]
                    f0, f1, f2 = q0 - mpts[jm, 0], q1 - mpts[jm, 1], q2 - mpts[jm, 2]
                    dm = f0 * f0 + f1 * f1 + f2 * f2
                    if dm < best:
                        best, j, e0, e1, e2 = dm, jm, f0, f1, f2
                if best > thr * thr:
                    continue
                n0, n1, n2 = mnrm[j, 0], mnrm[j, 1], mnrm[j, 2]
                row[0], row[1], row[2] = q1 * n2 - q2 * n1, q2 * n0 - q0 * n2, q0 * n1 - q1 * n0
                row[3], row[4], row[5] = n0, n1, n2
                r = -(e0 * n0 + e1 * n1 + e2 * n2)
                for a in range(6):
                    bvec[a] += row[a] * r
                    for c in range(a, 6):  # the upper triangle; A is symmetric
                        A[a, c] += row[a] * row[c]
                pairs += 1
            if pairs < min_pairs:
                moving[h] = False
                continue
            any_moving = True
            for a in range(6):
                A[a, a] += 1e-9
                for c in range(a):
                    A[a, c] = A[c, a]
            x = np.linalg.solve(A, bvec)
            for a in range(6):
                step = max(step, abs(x[a]))
            th = np.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            dR = np.eye(3)
            if th > 1e-12:
                k0, k1, k2 = x[0] / th, x[1] / th, x[2] / th
                Kx = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
                dR = dR + np.sin(th) * Kx + (1.0 - np.cos(th)) * (Kx @ Kx)
            Rc[h] = dR @ Rc[h]
            tc[h] = dR @ tc[h] + x[3:]
        if not any_moving:
            break
        thr = max(min_distance, thr * 0.5)
        if step < tolerance:
            converged = True
            break
    return moving, thr, it, converged


def refine_many(scene: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray,
                max_distance: float, min_distance: float = 0.002, iterations: int = 20,
                tolerance: float = 1e-5, min_pairs: int = 30, lookup: str = "tree") -> "IcpBatch":
    """Point-to-plane ICP of H model-to-camera poses at once against one scene (see refine).

    scene: (N,3) camera-frame points; R: (H,3,3), t: (H,3) starting poses. Every pose takes the
    same pair thresholds, max_distance halving each iteration down to min_distance; a pose with
    fewer than min_pairs pairs stops moving. Iterations end early once no pose moves more than
    tolerance. lookup: the pairs from the surface's tree ("tree", exact), or from its coarse or
    fine NearestGrid ("coarse", "fine": a numba loop, several times faster).
    """
    q_cam = np.asarray(scene, np.float64)
    # camera -> model transforms; ICP moves the scene, the model's tree stays fixed
    Rc = np.asarray(R, np.float64).transpose(0, 2, 1).copy()
    tc = -np.einsum("hij,hj->hi", Rc, np.asarray(t, np.float64))
    if lookup not in LOOKUPS:
        raise ValueError(f"lookup must be one of {', '.join(LOOKUPS)}, got {lookup!r}")
    if lookup != "tree":
        g = surface.grid() if lookup == "coarse" else surface.fine_grid()
        nbrs = surface.neighbours() if lookup == "fine" else np.zeros((len(surface.points), 0), np.int64)
        moving, thr, it, converged = _grid_icp(np.ascontiguousarray(q_cam), Rc, tc, g.index, g.origin, g.voxel,
                                               surface.points, surface.normals, nbrs, float(max_distance),
                                               float(min_distance), int(iterations), float(tolerance), int(min_pairs))
        R_new = Rc.transpose(0, 2, 1)
        return IcpBatch(R_new, -np.einsum("hij,hj->hi", R_new, tc), moving, thr, it, converged)
    H, N = len(Rc), len(q_cam)
    moving = np.ones(H, bool)
    thr = float(max_distance)
    it, converged = 0, False
    for it in range(1, iterations + 1):
        q = q_cam @ Rc.transpose(0, 2, 1) + tc[:, None, :]  # (H,N,3)
        dist, idx = surface.nearest(q.reshape(-1, 3), thr)
        keep, idx = np.isfinite(dist).reshape(H, N), idx.reshape(H, N)
        moving &= keep.sum(1) >= min_pairs
        if not moving.any():
            break
        x = _solve_many(q, surface.points[idx], surface.normals[idx], keep & moving[:, None])
        dR = geometry.rotation_vectors(x[:, :3])
        Rc, tc = dR @ Rc, np.einsum("hij,hj->hi", dR, tc) + x[:, 3:]
        thr = max(min_distance, thr * 0.5)
        if np.all(np.abs(x) < tolerance):
            converged = True
            break
    R_new = Rc.transpose(0, 2, 1)
    return IcpBatch(R_new, -np.einsum("hij,hj->hi", R_new, tc), moving, thr, it, converged)


def refine(scene: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray,
           max_distance: float, min_distance: float = 0.002, iterations: int = 20,
           tolerance: float = 1e-5, min_pairs: int = 30) -> IcpResult:
    """Refine a model-to-camera pose (R, t) by point-to-plane ICP.

    scene: (N,3) camera-frame points around the object (metres).
    max_distance: first pair rejection threshold; it halves each iteration down
    to min_distance (coarse-to-fine trimming).
    Returns the refined pose; when too few pairs are found the input pose comes
    back with converged=False.
    """
    q_cam = np.asarray(scene, np.float64)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    b = refine_many(q_cam, surface, R[None], t[None], max_distance, min_distance, iterations, tolerance, min_pairs)
    R_new, t_new = b.R[0], b.t[0]
    q = (q_cam - t_new) @ R_new
    dist, idx = surface.tree.query(q, distance_upper_bound=b.threshold)
    keep = np.isfinite(dist)
    if keep.sum() < min_pairs:
        return IcpResult(R, t, b.iterations, float(keep.mean()) if len(keep) else 0.0, float("nan"), False)
    res = np.einsum("ij,ij->i", q[keep] - surface.points[idx[keep]], surface.normals[idx[keep]])
    return IcpResult(R_new, t_new, b.iterations, float(keep.mean()), float(np.sqrt(np.mean(res ** 2))),
                     b.converged)
