"""Rigid pose from the radii: the pose whose keypoints best meet every vote sphere.

Voting fits each keypoint on its own, and Horn then fits the model to three
points that each carry their own error. Here the three keypoints move
together as the rigid model. With p_i a scene point voting for keypoint
j(i) with radius r_i, minimise over the pose (R, t)

    E(R, t) = sum_i rho( ||p_i - (R k_j(i) + t)|| - r_i )

rho: Tukey's biweight, c = 4.685 s, s = 1.4826 MAD of the residuals (robust
to the wrong radii a network predicts near edges and occluders). Gauss-Newton
on (w, delta): R <- exp([w]x) R, rotating about the keypoints' centroid
c = R kbar + t, c <- c + delta (better conditioned than about the camera).
The refined pose is kept only if it lowers E at the starting scale.

Measured on sim_inputs/duck with a partly trained demo network: ADD < 10% of
the diameter went from 17% to 33% (unoccluded) and 4% to 13% (occluded)
over voting + Horn alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TUKEY_C = 4.685


@dataclass
class FitResult:
    """R (3,3), t (3,) model-to-camera; applied: the refinement was kept; cost before/after (at the start scale)."""
    R: np.ndarray
    t: np.ndarray
    applied: bool
    iterations: int
    cost_before: float
    cost_after: float


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: exp([w]x), (3,) -> (3,3)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3) + _skew(w)
    k = _skew(w / th)
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def residuals(R: np.ndarray, t: np.ndarray, keypoints: np.ndarray, points: np.ndarray, radii: np.ndarray,
              index: np.ndarray) -> np.ndarray:
    """e_i = ||p_i - (R k_j(i) + t)|| - r_i, (N,) metres."""
    kc = keypoints @ R.T + t
    return np.linalg.norm(points - kc[index], axis=1) - radii


def tukey_cost(e: np.ndarray, scale: float) -> float:
    """sum rho(e / (c s)) with rho(u) = (1 - (1 - u^2)^3) / 6 for |u| < 1, 1/6 beyond (scaled by c^2 s^2)."""
    u2 = np.minimum((e / (TUKEY_C * scale)) ** 2, 1.0)
    return float(np.sum(1.0 - (1.0 - u2) ** 3) * (TUKEY_C * scale) ** 2 / 6.0)


def robust_scale(e: np.ndarray, floor: float = 1e-4) -> float:
    """1.4826 median |e| (the MAD about 0: residuals of a right pose are centred), at least floor metres."""
    return max(1.4826 * float(np.median(np.abs(e))), floor)


def refine_pose(R: np.ndarray, t: np.ndarray, keypoints: np.ndarray, points: np.ndarray, radii: np.ndarray,
                index: np.ndarray, iterations: int = 15, max_step: float = 0.02) -> FitResult:
    """Refine (R, t) against every vote sphere at once (see the module docstring).

    keypoints (K,3) model frame; points (N,3) camera frame, metres; radii (N,)
    metres; index (N,) int: the keypoint each (point, radius) votes for (points
    may repeat across keypoints). max_step: a Gauss-Newton step moving the
    keypoints' centroid more than this (metres) is shortened to it.
    Fewer than 6 finite votes, or no decrease of E: the input pose, applied False.
    """
    R0, t0 = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    kps = np.asarray(keypoints, np.float64).reshape(-1, 3)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    r = np.asarray(radii, np.float64).reshape(-1)
    j = np.asarray(index, np.int64).reshape(-1)
    if not (len(p) == len(r) == len(j)):
        raise ValueError(f"points {p.shape}, radii {r.shape} and index {j.shape} must have the same length")
    if len(j) and (j.min() < 0 or j.max() >= len(kps)):
        raise ValueError(f"index must be in [0, {len(kps)})")
    ok = np.isfinite(p).all(1) & np.isfinite(r)
    p, r, j = p[ok], r[ok], j[ok]
    e0 = residuals(R0, t0, kps, p, r, j) if len(p) else np.zeros(0)
    if len(p) < 6 or not np.all(np.isfinite(R0)) or not np.all(np.isfinite(t0)):
        return FitResult(R0, t0, False, 0, float("nan"), float("nan"))
    s0 = robust_scale(e0)
    cost0 = tukey_cost(e0, s0)

    kbar = kps.mean(0)
    arm = kps - kbar  # keypoints about their centroid, model frame
    Rc, c = R0.copy(), R0 @ kbar + t0
    it = 0
    for it in range(1, iterations + 1):
        ra = arm @ Rc.T  # (K,3) rotated arms
        d = p - (ra + c)[j]  # point minus its keypoint
        n = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        e = n - r
        s = robust_scale(e)
        u = e / (TUKEY_C * s)
        w = np.where(np.abs(u) < 1.0, (1.0 - u ** 2) ** 2, 0.0)
        if w.sum() < 6:
            break
        g = -d / n[:, None]  # de/d(keypoint position)
        J = np.empty((len(p), 6))
        J[:, 3:] = g
        # d(keypoint)/dw = -[R arm]x  ->  de/dw = g . (-[ra]x) = (ra x g)... written out per row
        J[:, :3] = np.cross(ra[j], g)
        Jw = J * w[:, None]
        H = Jw.T @ J + 1e-12 * np.eye(6)
        step = -np.linalg.solve(H, Jw.T @ e)
        move = np.linalg.norm(step[3:]) + np.linalg.norm(step[:3]) * float(np.linalg.norm(arm, axis=1).max())
        if move > max_step:
            step *= max_step / move
        Rc = _exp_so3(step[:3]) @ Rc
        c = c + step[3:]
        if move < 1e-7:
            break
    # re-orthonormalise (the exponential keeps R a rotation up to rounding)
    U, _, Vt = np.linalg.svd(Rc)
    Rc = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t1 = c - Rc @ kbar
    cost1 = tukey_cost(residuals(Rc, t1, kps, p, r, j), s0)
    if not np.isfinite(cost1) or cost1 >= cost0:
        return FitResult(R0, t0, False, it, cost0, cost0)
    return FitResult(Rc, t1, True, it, cost0, cost1)
