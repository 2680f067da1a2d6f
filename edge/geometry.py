"""Camera geometry: depth to points, projection, rigid transforms, keypoints.

Conventions: metres, pinhole K (3x3) with OpenCV axes (x right, y down,
z forward), model-to-camera poses x_cam = R @ x_model + t.
"""
from __future__ import annotations

import numpy as np

# Which 3 of the 8 scaled bounding-box corners are the keypoints. Corners are
# indexed by bits (x: 1, y: 2, z: 4; bit set = max side). 0, 3 and 5 are
# pairwise joined by face diagonals, so the triangle they span is as large
# and as far from degenerate as three box corners allow (it is equilateral on
# a cube), which keeps Horn's fit well conditioned.
KEYPOINT_CORNERS = (0, 3, 5)


def depth_to_metres(depth: np.ndarray, depth_scale: float | None) -> np.ndarray:
    """Depth image (H,W) -> float32 metres (H,W); 0 stays 0 (no depth).

    depth_scale > 0: depth is raw uint16 with raw * depth_scale = mm (BOP, DepthAI).
    depth_scale None: the caller says depth is already float metres; it is returned as
    float32. Anything else (uint8, int32, float with a scale) is refused: those are
    the silent unit mistakes (an 8-bit visualisation read as millimetres).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {depth.shape}")
    if depth_scale is None:
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth in metres (depth_scale=None) must be a float array, got {depth.dtype}")
        return depth.astype(np.float32, copy=False)
    if depth.dtype != np.uint16:
        raise ValueError(f"raw depth must be uint16 (raw * depth_scale = mm), got {depth.dtype}; "
                         "pass depth_scale=None for float metres")
    if (isinstance(depth_scale, (bool, np.bool_)) or not isinstance(depth_scale, (int, float, np.integer, np.floating))
            or not np.isfinite(depth_scale) or depth_scale <= 0):
        raise ValueError(f"depth_scale must be a finite number > 0 (mm per unit), got {depth_scale!r}")
    return depth.astype(np.float32) * np.float32(depth_scale * 1e-3)


def is_pinhole(K: np.ndarray) -> bool:
    """K (3,3) is [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, exactly (a file's K)."""
    return bool(K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and tuple(K[2]) == (0.0, 0.0, 1.0))


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """Validate a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]; returns it as float64 (3,3)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], (0, 0, 1)):
        raise ValueError(f"K is not a pinhole matrix: {K.tolist()}")
    return K


def affine_intrinsics(K: np.ndarray, sx: float, sy: float, bx: float, by: float) -> np.ndarray:
    """K of an image whose pixel centres map by u' = sx u + bx, v' = sy v + by.

        fx' = fx sx, skew' = skew sx, cx' = sx cx + bx   (y likewise)
    """
    Ks = np.array(K, dtype=np.float64, copy=True)
    Ks[0, 0] *= sx
    Ks[0, 1] *= sx
    Ks[0, 2] = K[0, 2] * sx + bx
    Ks[1, 1] *= sy
    Ks[1, 2] = K[1, 2] * sy + by
    return Ks


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy) with pixel centres kept: u' = (u + 0.5) sx - 0.5.

        fx' = fx sx, skew' = skew sx, cx' = (cx + 0.5) sx - 0.5   (y likewise)
    """
    return affine_intrinsics(K, sx, sy, 0.5 * sx - 0.5, 0.5 * sy - 0.5)


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels with valid depth -> camera-frame points.

    X = (u - cx) Z / fx,  Y = (v - cy) Z / fy,  Z = depth(v, u).

    Args:
        depth_m: (H,W) depth in metres; <= 0 or non-finite means no depth.
        K: (3,3) intrinsics for this image size.
        mask: optional (H,W) bool; only these pixels are used.
    Returns:
        points (N,3) float32 metres and pixels (N,2) int32 as [u, v].
    """
    K = check_intrinsics(K)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {depth_m.shape}")
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if mask is not None:
        if mask.shape != depth_m.shape:
            raise ValueError(f"mask shape {mask.shape} != depth shape {depth_m.shape}")
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    z = depth_m[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    points = np.stack([x, y, z], axis=1).astype(np.float32)
    pixels = np.stack([u, v], axis=1).astype(np.int32)
    return points, pixels


def backproject_image(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Every pixel's 3D point, (H,W) depth in metres -> (H,W,3) float64: X = d K^-1 [u, v, 1]^T.

    Unlike backproject() nothing is dropped: pixels without depth give (0, 0, 0).
    """
    h, w = depth_m.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.asarray(depth_m, np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray | float:
    """Angle (deg) of rotation R (3,3) or each of (...,3,3): arccos((tr R - 1) / 2), clipped against rounding."""
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)))


def rotation_vectors(w: np.ndarray) -> np.ndarray:
    """Rotations (N,3,3) by angle |w| about w/|w| for each row of w (N,3) (Rodrigues:
    I + sin(th) [k]x + (1 - cos(th)) [k]x^2); a zero row gives the identity."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    k = w / np.where(th > 1e-12, th, 1.0)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(0, 2, 1)
    return np.eye(3) + np.sin(th)[:, None, None] * Kx + (1 - np.cos(th))[:, None, None] * (Kx @ Kx)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N,3) -> pixel coordinates (N,2) [u, v]: u = fx X/Z + cx."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x' = R x + t for points (N,3); returns float64 (N,3)."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64)


def principal_axes(points: np.ndarray) -> np.ndarray:
    """(3,3): the principal axes of points (N,3) (of their covariance about their mean) as columns,
    least variance first."""
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    return np.linalg.eigh(p.T @ p)[1]


def principal_extents(points: np.ndarray) -> np.ndarray:
    """(3,), largest first, in the points' units: the widths of points (N,3) along their principal
    axes (principal_axes)."""
    p = np.asarray(points, dtype=np.float64)
    return np.sort(np.ptp((p - p.mean(axis=0)) @ principal_axes(p), axis=0))[::-1]


def bbox_keypoints(points: np.ndarray, scale: float = 2.0) -> np.ndarray:
    """The 8 corners of the axis-aligned bounding box of points (M,3), scaled about its centre.

    corner i = c + scale/2 * (e * s_i), s_i in {-1,+1}^3 from the bits of i
    (x: bit 0, y: bit 1, z: bit 2), c and e the box centre and extent.
    Returns (8,3) float64 in the model frame.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1:
        raise ValueError(f"points must be (M,3), got {p.shape}")
    lo, hi = p.min(0), p.max(0)
    c, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    signs = np.array([[1 if i & (1 << a) else -1 for a in range(3)] for i in range(8)], dtype=np.float64)
    return c + signs * half


def select_keypoints(points: np.ndarray, scale: float = 2.0) -> np.ndarray:
    """RCVPose's keypoints for a model: corners KEYPOINT_CORNERS of the x2 bounding box, (3,3)."""
    return bbox_keypoints(points, scale)[list(KEYPOINT_CORNERS)]


def depth_normals(depth_m: np.ndarray, K: np.ndarray, max_jump: float = 0.05) -> np.ndarray:
    """Unit surface normals (H,W,3) float32 in camera axes (OpenCV) from a depth image (H,W) metres.

    Each pixel's point X(u, v) = z K^-1 [u, v, 1]^T (as backproject; skew ignored) and
    central differences of the points along the image axes,

        X_u = X(u+1, v) - X(u-1, v),   X_v = X(u, v+1) - X(u, v-1),
        n   = (X_v x X_u) / |X_v x X_u|,

    which faces the camera on any surface seen from the front (n . X < 0, so n_z < 0
    except at grazing views off the axis); the rare normal of noisy depth that does not
    is flipped. A fronto-parallel plane gives (0, 0, -1).
    n = 0 where the pixel or one of its 4 neighbours has no depth (<= 0 or non-finite),
    on the image border, across a depth jump (a neighbour's depth differs from the
    pixel's by more than max_jump * z), and where the cross product vanishes.
    A normal depends only on its pixel and 4 neighbours, so normals of a cut-out (with
    a 1-pixel margin and K shifted to it) equal those of the whole image there.
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {d.shape}")
    K = check_intrinsics(K)
    h, w = d.shape
    out = np.zeros((h, w, 3), np.float32)
    if h < 3 or w < 3:
        return out
    z = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
    a = ((np.arange(w) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]  # X / z along a row
    b = ((np.arange(h) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]  # Y / z along a column
    zc = z[1:-1, 1:-1]
    zl, zr, zt, zd = z[1:-1, :-2], z[1:-1, 2:], z[:-2, 1:-1], z[2:, 1:-1]
    ac, bc = a[:, 1:-1], b[1:-1]
    # X_u = (z_r a_r - z_l a_l, b dz_u, dz_u),  X_v = (a dz_v, z_d b_d - z_t b_t, dz_v)
    dzu, dzv = zr - zl, zd - zt
    xu = zr * a[:, 2:] - zl * a[:, :-2]
    yv = zd * b[2:] - zt * b[:-2]
    bdzu, adzv = bc * dzu, ac * dzv
    nx = yv * dzu - dzv * bdzu
    ny = dzv * xu - adzv * dzu
    nz = adzv * bdzu - yv * xu
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    lim = np.float32(max_jump) * zc
    ok = ((zc > 0) & (zl > 0) & (zr > 0) & (zt > 0) & (zd > 0) & (norm > 0)
          & (np.abs(zl - zc) <= lim) & (np.abs(zr - zc) <= lim)
          & (np.abs(zt - zc) <= lim) & (np.abs(zd - zc) <= lim))
    # unit length, facing the camera: n . X = z (a n_x + b n_y + n_z) < 0
    s = np.where(ok, np.float32(1) / np.where(ok, norm, np.float32(1)), np.float32(0))
    s = np.where(ac * nx + bc * ny + nz > 0, -s, s)
    out[1:-1, 1:-1, 0] = nx * s
    out[1:-1, 1:-1, 1] = ny * s
    out[1:-1, 1:-1, 2] = nz * s
    return out


def depth_scale(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The metric size of each pixel, (H,W,1) float32: log2(z / fx / 1 mm), 0 where no depth.

    A thing of diameter d at depth z spans d fx / z pixels, so colour and normals alone
    cannot tell it from a look-alike of twice its size at twice the distance (a sphere
    gives the same normals image at any size); with this channel a network can. Log2 of
    millimetres per pixel: 1 at z = 0.5 m and fx = 250 px (the OAK-D at 320 x 240), one
    unit per doubling of the distance. Pointwise, so a cut-out's values (K shifted to it)
    equal the whole image's there.
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {d.shape}")
    fx = check_intrinsics(K)[0, 0]
    ok = np.isfinite(d) & (d > 0)
    z = np.where(ok, d, 1.0).astype(np.float64)
    return np.where(ok, np.log2(z * 1e3 / fx), 0.0).astype(np.float32)[:, :, None]


# the depth channels an input may take: name -> (function of (depth_m, K), channels it gives)
DEPTH_PARTS = {"normals": (depth_normals, 3), "scale": (depth_scale, 1)}
# network input kind (a bundle's input.channels) -> its depth channels after the colour
# (edge.bundle.INPUT_CHANNELS counts them from here)
DEPTH_CHANNELS = {"rgb": (), "rgbn": ("normals",), "rgbns": ("normals", "scale")}


def check_input_kind(channels: str) -> str:
    """channels when it is an input kind (DEPTH_CHANNELS), else a ValueError that lists them."""
    if channels not in DEPTH_CHANNELS:
        raise ValueError(f"input must be one of {', '.join(DEPTH_CHANNELS)}, got {channels!r}")
    return channels


def depth_channels(depth_m: np.ndarray, K: np.ndarray, channels: str) -> np.ndarray:
    """The channels (H,W,G) float32 an input kind puts after the colour, from a depth (H,W) metres
    and its K: "rgbn" the normals (depth_normals, G = 3), "rgbns" the normals then the pixel
    scale (depth_scale, G = 4), "rgb" none (G = 0). Each value depends on its pixel and its 4
    neighbours only (cut-outs with a 1-pixel margin give the whole image's values)."""
    check_input_kind(channels)
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {d.shape}")
    parts = [DEPTH_PARTS[name][0](d, K) for name in DEPTH_CHANNELS[channels]]
    if not parts:
        return np.zeros(d.shape + (0,), np.float32)
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)
