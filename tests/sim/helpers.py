"""Geometry checks shared by the simulator tests (independent of the renderer)."""
import numpy as np


def projected_silhouette(vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, t: np.ndarray,
                         K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H,W) bool: pixels whose centre (u, v integer, OpenCV) falls inside a triangle of the model
    projected with K. A plain point-in-triangle test per pixel, no renderer involved."""
    H, W = shape
    pc = vertices.astype(np.float64) @ np.asarray(R).T + np.asarray(t)
    uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
    m = np.zeros(shape, bool)
    for a, b, c in uv[faces]:
        lo = np.maximum(np.ceil(np.minimum(np.minimum(a, b), c)), 0).astype(int)
        hi = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)), [W - 1, H - 1]).astype(int)
        if (hi < lo).any():
            continue
        us, vs = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack([us, vs], -1).astype(np.float64)

        def edge(p0, p1):
            return (p1[0] - p0[0]) * (p[..., 1] - p0[1]) - (p1[1] - p0[1]) * (p[..., 0] - p0[0])

        e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
        inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
        m[vs[inside], us[inside]] = True
    return m


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)
