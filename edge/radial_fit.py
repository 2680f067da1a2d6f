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
The loop is a numba kernel (cache=True; `warm_up()` compiles or loads it)
that accumulates the 6x6 normal equations vote by vote.

Measured on sim_inputs/duck with a partly trained demo network: ADD < 10% of
the diameter went from 17% to 33% (unoccluded) and 4% to 13% (occluded)
over voting + Horn alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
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
    max_arm = float(np.linalg.norm(arm, axis=1).max())
    Rc, c, it = _gauss_newton(R0.copy(), R0 @ kbar + t0, arm, p, r, j, int(iterations), float(max_step), max_arm)
    # re-orthonormalise (the exponential keeps R a rotation up to rounding)
    U, _, Vt = np.linalg.svd(Rc)
    Rc = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t1 = c - Rc @ kbar
    cost1 = tukey_cost(residuals(Rc, t1, kps, p, r, j), s0)
    if not np.isfinite(cost1) or cost1 >= cost0:
        return FitResult(R0, t0, False, it, cost0, cost0)
    return FitResult(Rc, t1, True, it, cost0, cost1)


@nb.njit(cache=True, nogil=True)
def _gauss_newton(Rc: np.ndarray, c: np.ndarray, arm: np.ndarray, p: np.ndarray, r: np.ndarray, j: np.ndarray,
                  iterations: int, max_step: float, max_arm: float):
    """The IRLS Gauss-Newton loop of refine_pose, one pass over the votes per iteration.

    Rc (3,3) and c (3,): start rotation and keypoint centroid; arm (K,3) keypoints
    about their centroid (model frame). Each vote's Jacobian row is
    [ (R arm_j) x g , g ] with g = -(p - k_j) / ||p - k_j||; the normal equations
    are accumulated row by row instead of building the (N,6) matrix.
    Returns (Rc, c, iterations run).
    """
    n_votes = p.shape[0]
    n_kp = arm.shape[0]
    ae = np.empty(n_votes)
    kc = np.empty((n_kp, 3))
    ra = np.empty((n_kp, 3))
    H = np.empty((6, 6))
    rhs = np.empty(6)
    row = np.empty(6)
    it = 0
    for it in range(1, iterations + 1):
        for k in range(n_kp):
            for a in range(3):
                ra[k, a] = Rc[a, 0] * arm[k, 0] + Rc[a, 1] * arm[k, 1] + Rc[a, 2] * arm[k, 2]
                kc[k, a] = ra[k, a] + c[a]
        for i in range(n_votes):
            k = j[i]
            dx, dy, dz = p[i, 0] - kc[k, 0], p[i, 1] - kc[k, 1], p[i, 2] - kc[k, 2]
            ae[i] = abs(max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9) - r[i])
        s = max(1.4826 * np.median(ae), 1e-4)
        H[:] = 0.0
        rhs[:] = 0.0
        wsum = 0.0
        for i in range(n_votes):
            k = j[i]
            dx, dy, dz = p[i, 0] - kc[k, 0], p[i, 1] - kc[k, 1], p[i, 2] - kc[k, 2]
            n = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
            e = n - r[i]
            u = e / (TUKEY_C * s)
            if abs(u) >= 1.0:
                continue
            w = (1.0 - u * u) ** 2
            wsum += w
            gx, gy, gz = -dx / n, -dy / n, -dz / n
            row[0] = ra[k, 1] * gz - ra[k, 2] * gy
            row[1] = ra[k, 2] * gx - ra[k, 0] * gz
            row[2] = ra[k, 0] * gy - ra[k, 1] * gx
            row[3], row[4], row[5] = gx, gy, gz
            for a in range(6):
                wa = w * row[a]
                rhs[a] += wa * e
                for b in range(a, 6):
                    H[a, b] += wa * row[b]
        if wsum < 6:
            break
        for a in range(6):
            H[a, a] += 1e-12
            for b in range(a):
                H[a, b] = H[b, a]
        step = -_solve6(H, rhs)
        move = math.sqrt(step[3] ** 2 + step[4] ** 2 + step[5] ** 2) \
            + math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) * max_arm
        if move > max_step:
            step *= max_step / move
        Rc = _rotate_by_exp(step[0], step[1], step[2], Rc)
        c = c + step[3:]
        if move < 1e-7:
            break
    return Rc, c, it


@nb.njit(cache=True, nogil=True)
def _solve6(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b by Gaussian elimination with partial pivoting (A small and dense)."""
    n = b.shape[0]
    M = A.copy()
    x = b.copy()
    for col in range(n):
        piv = col
        for rr in range(col + 1, n):
            if abs(M[rr, col]) > abs(M[piv, col]):
                piv = rr
        if piv != col:
            for cc in range(n):
                M[col, cc], M[piv, cc] = M[piv, cc], M[col, cc]
            x[col], x[piv] = x[piv], x[col]
        d = M[col, col]
        for rr in range(col + 1, n):
            f = M[rr, col] / d
            for cc in range(col, n):
                M[rr, cc] -= f * M[col, cc]
            x[rr] -= f * x[col]
    for rr in range(n - 1, -1, -1):
        acc = x[rr]
        for cc in range(rr + 1, n):
            acc -= M[rr, cc] * x[cc]
        x[rr] = acc / M[rr, rr]
    return x


@nb.njit(cache=True, nogil=True)
def _rotate_by_exp(wx: float, wy: float, wz: float, R: np.ndarray) -> np.ndarray:
    """exp([w]x) R (Rodrigues: I + sin(th) [k]x + (1 - cos(th)) [k]x^2, k = w / th; th = |w|)."""
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    E = np.eye(3)
    if th < 1e-12:  # first order
        E[0, 1], E[0, 2], E[1, 2] = -wz, wy, -wx
        E[1, 0], E[2, 0], E[2, 1] = wz, -wy, wx
    else:
        kx, ky, kz = wx / th, wy / th, wz / th
        s, v = math.sin(th), 1.0 - math.cos(th)
        E[0, 0] += v * (-kz * kz - ky * ky)
        E[1, 1] += v * (-kz * kz - kx * kx)
        E[2, 2] += v * (-ky * ky - kx * kx)
        E[0, 1] += -s * kz + v * kx * ky
        E[1, 0] += s * kz + v * kx * ky
        E[0, 2] += s * ky + v * kx * kz
        E[2, 0] += -s * ky + v * kx * kz
        E[1, 2] += -s * kx + v * ky * kz
        E[2, 1] += s * kx + v * ky * kz
    out = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            out[a, b] = E[a, 0] * R[0, b] + E[a, 1] * R[1, b] + E[a, 2] * R[2, b]
    return out


def warm_up() -> None:
    """Compile (or load from the cache) the kernel, so the first frame is not slow."""
    kps = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0]])
    rng = np.random.default_rng(0)
    p = rng.normal(size=(12, 3)) * 0.05
    j = np.arange(12) % 3
    refine_pose(np.eye(3), np.zeros(3), kps, p, np.linalg.norm(p - kps[j], axis=1), j, iterations=2)
