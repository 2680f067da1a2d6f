"""Overlays to look at: the colour frame with the projected 3D box and axes of
each estimate (green box) and of the ground truth (blue box) when known."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edge import geometry

EST_COLOUR = (0, 220, 0)  # BGR
GT_COLOUR = (255, 120, 0)
BOX_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners(points: np.ndarray) -> np.ndarray:
    """The 8 corners of the model points' bounding box (bit i of the index: max side on axis i)."""
    return geometry.bbox_keypoints(points, scale=1.0)


def _draw_pose(img: np.ndarray, K, R, t, corners: np.ndarray, axis_len: float, colour, thickness: int) -> None:
    cam = geometry.transform(corners, R, t)
    if np.any(cam[:, 2] <= 1e-3):
        return
    uv = np.round(geometry.project(cam, K)).astype(np.int64)
    for a, b in BOX_EDGES:
        cv2.line(img, tuple(map(int, uv[a])), tuple(map(int, uv[b])), colour, thickness, cv2.LINE_8)
    axes = np.vstack([np.zeros(3), np.eye(3) * axis_len])
    cam = geometry.transform(axes, R, t)
    if np.any(cam[:, 2] <= 1e-3):
        return
    o, *ends = np.round(geometry.project(cam, K)).astype(np.int64)
    for end, c in zip(ends, ((0, 0, 255), (0, 255, 0), (255, 0, 0))):  # x red, y green, z blue
        cv2.line(img, tuple(map(int, o)), tuple(map(int, end)), c, thickness, cv2.LINE_8)


def draw(rgb: np.ndarray, K: np.ndarray, poses: list[dict]) -> np.ndarray:
    """Annotated BGR image (for cv2.imwrite).

    poses: dicts with R, t, model_points, label, and kind "est" or "gt".
    """
    img = np.ascontiguousarray(rgb[:, :, ::-1]).copy()
    y = 18
    for p in poses:
        pts = np.asarray(p["model_points"])
        corners = box_corners(pts)
        axis_len = 0.5 * float(np.linalg.norm(pts.max(0) - pts.min(0)))
        colour = GT_COLOUR if p.get("kind") == "gt" else EST_COLOUR
        _draw_pose(img, K, p["R"], p["t"], corners, axis_len, colour, 1 if p.get("kind") == "gt" else 2)
        cv2.putText(img, p.get("label", ""), (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_8)
        y += 16
    return img


def write(path: str | Path, rgb: np.ndarray, K: np.ndarray, poses: list[dict]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), draw(rgb, K, poses)):
        raise OSError(f"cannot write overlay {path}")
    return path
