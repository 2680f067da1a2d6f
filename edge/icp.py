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

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class NearestGrid:
    """The nearest model point of every voxel centre of a box around the model (model frame).

    A lookup is one array index instead of a tree search; the point found is the nearest to
    the query's voxel centre, so its distance may exceed the nearest one's by up to a voxel
    diagonal (twice the query's distance to that centre). Good enough for the coarse steps of
    many starts (edge.register); refinement uses the tree.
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
        _, idx = tree.query(centres)
        return cls(lo, float(voxel), idx.reshape(tuple(shape)).astype(np.int32))

    def query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) query points -> their voxel's nearest model point index (N,) (0 outside the box)
        and whether each is inside the box (N,) bool."""
        ijk = np.floor((q - self.origin) / self.voxel + 0.5).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.index.shape)), axis=1)
        ijk[~inside] = 0
        return self.index[ijk[:, 0], ijk[:, 1], ijk[:, 2]], inside


@dataclass
class ModelSurface:
    """Model points (M,3) float64, unit normals (M,3), and their KD tree (model frame, metres)."""
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    _grid: NearestGrid | None = field(default=None, repr=False, compare=False)

    def grid(self) -> NearestGrid:
        """The NearestGrid of the model (built on first use): margin half the model's extent, a
        32nd of it per voxel."""
        if self._grid is None:
            extent = float(np.linalg.norm(np.ptp(self.points, axis=0)))
            self._grid = NearestGrid.around(self.points, self.tree, 0.5 * extent, extent / 32)
        return self._grid

    def nearest(self, q: np.ndarray, distance_upper_bound: float,
                coarse: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Model-frame points (N,3) -> distance to their nearest model point (N,) (inf beyond
        distance_upper_bound) and its index (N,) (0 where inf). coarse: from the NearestGrid."""
        if coarse:
            idx, inside = self.grid().query(q)
            d = np.sqrt(np.sum((q - self.points[idx]) ** 2, axis=-1))
            return np.where(inside & (d <= distance_upper_bound), d, np.inf), idx
        d, idx = self.tree.query(q, distance_upper_bound=distance_upper_bound)
        return d, np.where(np.isfinite(d), idx, 0)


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


def _rotations(w: np.ndarray) -> np.ndarray:
    """Rodrigues for each row of w (H,3): rotation by angle |w| about w/|w|; (H,3,3)."""
    th = np.linalg.norm(w, axis=1)
    k = w / np.where(th > 1e-12, th, 1.0)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(0, 2, 1)
    return np.eye(3) + np.sin(th)[:, None, None] * Kx + (1 - np.cos(th))[:, None, None] * (Kx @ Kx)


def refine_many(scene: np.ndarray, surface: ModelSurface, R: np.ndarray, t: np.ndarray,
                max_distance: float, min_distance: float = 0.002, iterations: int = 20,
                tolerance: float = 1e-5, min_pairs: int = 30, coarse: bool = False) -> "IcpBatch":
    """Point-to-plane ICP of H model-to-camera poses at once against one scene (see refine).

    scene: (N,3) camera-frame points; R: (H,3,3), t: (H,3) starting poses. Every pose takes the
    same pair thresholds, max_distance halving each iteration down to min_distance; a pose with
    fewer than min_pairs pairs stops moving. Iterations end early once no pose moves more than
    tolerance. coarse: pairs from the surface's NearestGrid instead of its tree.
    """
    q_cam = np.asarray(scene, np.float64)
    # camera -> model transforms; ICP moves the scene, the model's tree stays fixed
    Rc = np.asarray(R, np.float64).transpose(0, 2, 1).copy()
    tc = -np.einsum("hij,hj->hi", Rc, np.asarray(t, np.float64))
    H, N = len(Rc), len(q_cam)
    moving = np.ones(H, bool)
    thr = float(max_distance)
    it, converged = 0, False
    for it in range(1, iterations + 1):
        q = q_cam @ Rc.transpose(0, 2, 1) + tc[:, None, :]  # (H,N,3)
        dist, idx = surface.nearest(q.reshape(-1, 3), thr, coarse)
        keep, idx = np.isfinite(dist).reshape(H, N), idx.reshape(H, N)
        moving &= keep.sum(1) >= min_pairs
        if not moving.any():
            break
        x = _solve_many(q, surface.points[idx], surface.normals[idx], keep & moving[:, None])
        dR = _rotations(x[:, :3])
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
