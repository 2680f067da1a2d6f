"""Pinhole camera <-> OpenGL matrices for pybullet, depth-buffer linearisation, the sRGB transfer function.

Conventions: K is OpenCV (x right, y down, z forward); a camera pose is
world-to-camera (R_cw, t_cw) with x_cam = R_cw @ x_world + t_cw. pybullet takes
OpenGL matrices (camera looks down -z, y up) as 16 floats, column-major.
"""
from __future__ import annotations

import numpy as np

# LINEMOD (Hinterstoisser et al. 2012) Kinect colour intrinsics, 640x480.
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611],
                      [0.0, 573.57043, 242.04899],
                      [0.0, 0.0, 1.0]])

# OAK-D colour camera (IMX378) at 640x480: HFOV ~70.6 deg, VFOV ~55.9 deg, principal
# point a few pixels off centre as in a real per-unit calibration.
OAK_D_K = np.array([[452.3, 0.0, 322.1],
                    [0.0, 452.3, 238.4],
                    [0.0, 0.0, 1.0]])

# OpenCV camera axes -> OpenGL camera axes (flip y and z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy): pixel centres map u' + 0.5 = sx (u + 0.5)."""
    K2 = np.array(K, dtype=np.float64).copy()
    K2[0, 0] *= sx
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 1] *= sy
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def default_K(width: int = 640, height: int = 480) -> np.ndarray:
    """OAK_D_K scaled to (width, height) (from its 640x480 calibration)."""
    return scale_K(OAK_D_K, width / 640.0, height / 480.0)


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL projection (4,4) that reproduces pinhole K on a width x height image.

    Pixel (u, v) of the rendered image (row 0 on top) is the point with
    u = fx X/Z + cx, v = fy Y/Z + cy. pybullet's TinyRenderer samples pixel u at
    NDC x = 2u/W - 1 (pixel corners, not centres), hence no +0.5 below:
      P[0,0] = 2 fx / W,  P[0,2] = 1 - 2 cx / W
      P[1,1] = 2 fy / H,  P[1,2] = 2 (cy + 1) / H - 1   (rows are flipped: row r samples y = H-1-r)
      P[2,2] = -(f + n) / (f - n),  P[2,3] = -2 f n / (f - n),  P[3,2] = -1
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = -2.0 * K[0, 1] / width
    P[0, 2] = 1.0 - 2.0 * cx / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 1.0) / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def gl_view(R_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (4,4) from an OpenCV world-to-camera pose."""
    T = np.eye(4)
    T[:3, :3] = R_cw
    T[:3, 3] = t_cw
    return _CV_TO_GL @ T


def to_bullet(M: np.ndarray) -> list[float]:
    """(4,4) matrix -> the column-major 16-float list pybullet expects."""
    return [float(x) for x in np.asarray(M).flatten(order="F")]


def linearize_depth(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """Depth buffer in [0,1] -> metric depth Z (along the optical axis).

    z = f n / (f - (f - n) buf); buf == 1 (background) maps to 0 (no depth).
    """
    buf = np.asarray(buf, dtype=np.float64)
    z = far * near / (far - (far - near) * buf)
    z[buf >= 1.0] = 0.0
    return z.astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R_cw, t_cw), OpenCV axes, camera at eye looking at target."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cw = np.stack([x, y, z])  # rows: camera axes in world
    return R_cw, -R_cw @ eye


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N,3) -> pixels (N,2) [u, v]."""
    uvw = points @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear light (IEC 61966-2-1)."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> sRGB-encoded values."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)
