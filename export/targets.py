"""Training targets of RCVPose: per-pixel radius to each keypoint, and the mask.

The radius target of pixel p for keypoint k (model frame) under pose (R, t):

    r_k(p) = || X(p) - (R k + t) || / radius_scale

with X(p) the pixel's 3D point back-projected from the noise-free depth,
X = d * K^-1 [u, v, 1]^T. Pixels outside the visible mask or without depth
get 0 and are excluded from the radius loss by the mask.
"""
from __future__ import annotations

import cv2
import numpy as np

from edge import geometry
from edge.geometry import scale_intrinsics, transform  # noqa: F401 - scale_intrinsics is part of this module's API


def keypoints_in_camera(keypoints: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Model-frame keypoints (k,3) -> camera frame, x_cam = R x + t. (k,3) float64."""
    return transform(np.asarray(keypoints, np.float64).reshape(-1, 3), R, np.asarray(t, np.float64).reshape(3))


def backproject_image(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (H,W) metres -> 3D point per pixel (H,W,3) float32, X = d K^-1 [u v 1]."""
    return geometry.backproject_image(depth_m, K).astype(np.float32)


def radius_targets(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray,
                   keypoints: np.ndarray, radius_scale: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Radius target (k,H,W) float32 in radius units and the valid mask (H,W) bool.

    valid = mask & (depth > 0) & finite depth; radius is 0 where not valid.
    """
    depth_m = np.asarray(depth_m, np.float32)
    if depth_m.ndim != 2 or mask.shape != depth_m.shape:
        raise ValueError(f"depth {depth_m.shape} and mask {mask.shape} must be the same (H,W)")
    valid = mask.astype(bool) & np.isfinite(depth_m) & (depth_m > 0)
    pts = backproject_image(np.where(valid, depth_m, 0), K)
    kc = keypoints_in_camera(keypoints, R, t).astype(np.float32)
    r = np.linalg.norm(pts[None] - kc[:, None, None, :], axis=-1) / np.float32(radius_scale)
    return np.where(valid[None], r, 0).astype(np.float32), valid





def resize_sample(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray,
                  width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Resize a rendered frame to the network's resize size, as the edge does.

    rgb: bilinear (the edge's preprocessing); depth and mask: the frame pixel the
    edge samples for each low-res pixel (edge.infer.output_to_frame_pixels, the
    nearest to its centre), so every low-res pixel keeps a real 3D point and
    training sees the same samples as the edge; K scaled to match.
    """
    h, w = depth_m.shape
    rgb2 = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)
    depth2 = sample_like_edge(np.asarray(depth_m, np.float32), (height, width))
    mask2 = sample_like_edge(np.asarray(mask), (height, width))  # bool, or a uint8 instance label
    return rgb2, depth2, mask2, scale_intrinsics(K, width / w, height / h)


def sample_like_edge(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The frame pixel the edge samples for each pixel of a (height, width) grid
    (edge.infer.output_to_frame_pixels): (H,W,...) -> (height,width,...)."""
    from edge.infer import output_to_frame_pixels

    rows, cols = output_to_frame_pixels(size, image.shape[:2])
    return np.ascontiguousarray(image[rows][:, cols])
