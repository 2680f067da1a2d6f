"""Horn's closed-form absolute orientation (unit quaternion method, Horn 1987)."""
from __future__ import annotations

import numpy as np


class DegenerateError(ValueError):
    """Correspondences that do not determine a rotation (too few, or collinear)."""


def absolute_orientation(model: np.ndarray, scene: np.ndarray, weights: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform with scene ~= R @ model + t, least squares.

    Centre both sets (weighted), form M = sum_i w_i m_i' s_i'^T and Horn's
    symmetric 4x4 N from it; the rotation is the unit quaternion of N's
    largest eigenvalue, t = s_bar - R m_bar.

    Args:
        model: (N,3) points in the model frame, N >= 3, not collinear.
        scene: (N,3) corresponding points in the camera frame.
        weights: optional (N,) non-negative weights.
    Returns:
        R (3,3) proper rotation (det +1) and t (3,), float64.
    """
    m = np.asarray(model, dtype=np.float64)
    s = np.asarray(scene, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] != 3 or m.shape != s.shape:
        raise DegenerateError(f"need matching (N,3) arrays, got {m.shape} and {s.shape}")
    if len(m) < 3:
        raise DegenerateError(f"need at least 3 correspondences, got {len(m)}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(s))):
        raise DegenerateError("correspondences contain NaN or inf")
    w = np.ones(len(m)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(m),) or np.any(w < 0) or not np.all(np.isfinite(w)) or np.count_nonzero(w) < 3:
        raise DegenerateError("weights must be (N,) finite, >= 0, with at least 3 non-zero")
    w = w / w.sum()
    mc, sc = w @ m, w @ s
    m0, s0 = m - mc, s - sc
    scale = max(np.abs(m0).max(), np.abs(s0).max(), 1e-300)
    for name, p in (("model", m0), ("scene", s0)):
        sv = np.linalg.svd((p * np.sqrt(w)[:, None]) / scale, compute_uv=False)
        if sv[1] < 1e-9 * max(sv[0], 1e-300) or sv[0] == 0:
            raise DegenerateError(f"{name} points are collinear or coincident")
    M = (m0 * w[:, None]).T @ s0
    sxx, sxy, sxz = M[0]
    syx, syy, syz = M[1]
    szx, szy, szz = M[2]
    N = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    _, vecs = np.linalg.eigh(N)
    R = quaternion_to_matrix(vecs[:, -1])
    return R, sc - R @ mc


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) (4,) or (...,4), normalised here -> rotation matrix (3,3) or (...,3,3)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
