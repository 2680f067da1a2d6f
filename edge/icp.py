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

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class ModelSurface:
    """Model points (M,3) float64, unit normals (M,3), and their KD tree (model frame, metres)."""
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree


@dataclass
class IcpResult:
    R: np.ndarray  # (3,3) model-to-camera
    t: np.ndarray  # (3,)
    iterations: int
    inlier_fraction: float  # scene points within the final threshold
    rms: float  # point-to-plane RMS of the inliers, metres
    converged: bool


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


def _skew_solve(q: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Least-squares [w, d] (6,) of the linearised point-to-plane error."""
    A = np.hstack([np.cross(q, n), n])  # (N,6)
    b = -np.einsum("ij,ij->i", q - p, n)
    AtA = A.T @ A + 1e-9 * np.eye(6)
    return np.linalg.solve(AtA, A.T @ b)


def _rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation by angle |w| about w/|w|."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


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
    # camera -> model transform; ICP moves the scene, the model's tree stays fixed
    Rc, tc = R.T.copy(), -R.T @ t
    thr = float(max_distance)
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        q = q_cam @ Rc.T + tc
        dist, idx = surface.tree.query(q, distance_upper_bound=thr)
        keep = np.isfinite(dist)
        if keep.sum() < min_pairs:
            break
        x = _skew_solve(q[keep], surface.points[idx[keep]], surface.normals[idx[keep]])
        dR = _rotation(x[:3])
        Rc, tc = dR @ Rc, dR @ tc + x[3:]
        thr = max(min_distance, thr * 0.5)
        if np.linalg.norm(x[:3]) < tolerance and np.linalg.norm(x[3:]) < tolerance:
            converged = True
            break
    q = q_cam @ Rc.T + tc
    dist, idx = surface.tree.query(q, distance_upper_bound=thr)
    keep = np.isfinite(dist)
    if keep.sum() < min_pairs:
        return IcpResult(R, t, it, float(keep.mean()) if len(keep) else 0.0, float("nan"), False)
    res = np.einsum("ij,ij->i", q[keep] - surface.points[idx[keep]], surface.normals[idx[keep]])
    R_new = Rc.T
    t_new = -R_new @ tc
    return IcpResult(R_new, t_new, it, float(keep.mean()), float(np.sqrt(np.mean(res ** 2))), converged)
