"""Synthetic voting inputs shared by the voting tests and the voting benchmark."""
from __future__ import annotations

import numpy as np


def visible_cap(n: int, object_radius: float, keypoint_distance: float, rng: np.random.Generator,
                distance: float = 0.8, cap_cos: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """n points on the camera-facing cap of a sphere object and a keypoint outside it.

    The object (radius object_radius) sits `distance` in front of the camera;
    only points whose normal faces the camera (cos > cap_cos) are kept, as a
    depth camera sees them. The keypoint is keypoint_distance from the centre
    in a random direction. Returns points (n,3) and keypoint (3,), metres.
    """
    centre = np.array([0.0, 0.0, distance])
    dirs = np.empty((0, 3))
    while len(dirs) < n:
        d = rng.normal(size=(4 * n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dirs = np.vstack([dirs, d[-d[:, 2] > cap_cos]])
    points = centre + object_radius * dirs[:n]
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    return points, centre + keypoint_distance * u
