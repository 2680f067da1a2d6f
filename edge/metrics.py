"""Pose error metrics, as the BOP toolkit defines them (pose_error.py).

Poses are model-to-camera (R (3,3), t (3,) metres); points are model points
(N,3) in metres. Errors are in metres (MSPD in pixels).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import project, transform


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """Average Distance of model points (ADD, Hinterstoisser et al. 2012).

    e = mean_i || (R_est x_i + t_est) - (R_gt x_i + t_gt) ||
    """
    d = transform(points, R_est, t_est) - transform(points, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD-S / ADI: average distance to the closest model point, for symmetric objects.

    e = mean_i min_j || (R_est x_j + t_est) - (R_gt x_i + t_gt) ||
    """
    est = transform(points, R_est, t_est)
    gt = transform(points, R_gt, t_gt)
    dist, _ = cKDTree(est).query(gt, k=1)
    return float(dist.mean())


def add_or_adi(R_est, t_est, R_gt, t_gt, points, symmetric: bool) -> float:
    """ADD(-S): ADI for symmetric objects, ADD otherwise (YCB-Video convention)."""
    return (adi if symmetric else add)(R_est, t_est, R_gt, t_gt, points)


def is_correct(error: float, diameter: float, fraction: float = 0.1) -> bool:
    """Correct under ADD(-S) when error < fraction * diameter (10% by default)."""
    return bool(error < fraction * diameter)


def add_auc(errors: np.ndarray, max_threshold: float = 0.1, steps: int = 1000) -> float:
    """YCB-Video AUC of ADD(-S): area under accuracy-vs-threshold over [0, max_threshold], normalised to 0..1.

    AUC = 1/T * integral_0^T acc(tau) d tau, acc(tau) = fraction of errors < tau.
    Failed estimates should be passed as inf.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    taus = np.linspace(0.0, max_threshold, steps + 1)
    acc = (e[None, :] < taus[:, None]).mean(axis=1)
    return float(np.trapezoid(acc, taus) / max_threshold)


def keypoint_error(kp_est: np.ndarray, kp_gt: np.ndarray) -> np.ndarray:
    """Euclidean error per keypoint: ||k_est - k_gt||, (K,3) x (K,3) -> (K,)."""
    return np.linalg.norm(np.asarray(kp_est, np.float64) - np.asarray(kp_gt, np.float64), axis=-1)


def mssd(R_est, t_est, R_gt, t_gt, points, symmetries: list[tuple[np.ndarray, np.ndarray]] | None = None) -> float:
    """Maximum Symmetry-aware Surface Distance (BOP 2019).

    e = min_S max_i || (R_est x_i + t_est) - (R_gt S x_i + t_gt) ||
    symmetries: list of (R_s, t_s) model-frame symmetry transforms (identity added).
    """
    est = transform(points, R_est, t_est)
    best = np.inf
    for R_s, t_s in _with_identity(symmetries):
        R_gs, t_gs = np.asarray(R_gt) @ R_s, np.asarray(R_gt) @ t_s + np.asarray(t_gt)
        best = min(best, float(np.linalg.norm(est - transform(points, R_gs, t_gs), axis=1).max()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K, points, symmetries: list[tuple[np.ndarray, np.ndarray]] | None = None) -> float:
    """Maximum Symmetry-aware Projection Distance in pixels (BOP 2019).

    e = min_S max_i || proj(R_est x_i + t_est) - proj(R_gt S x_i + t_gt) ||
    """
    est = project(transform(points, R_est, t_est), K)
    best = np.inf
    for R_s, t_s in _with_identity(symmetries):
        R_gs, t_gs = np.asarray(R_gt) @ R_s, np.asarray(R_gt) @ t_s + np.asarray(t_gt)
        best = min(best, float(np.linalg.norm(est - project(transform(points, R_gs, t_gs), K), axis=1).max()))
    return best


def _with_identity(symmetries):
    yield np.eye(3), np.zeros(3)
    for R_s, t_s in symmetries or []:
        yield np.asarray(R_s, np.float64), np.asarray(t_s, np.float64)
