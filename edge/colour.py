"""Whether a pose's pixels have the part's colour: for parts whose colour the bundle knows.

An untextured part's network learns its shape under random looks, so a ball of the peach's
size is a peach to it, and where the peach itself is barely segmented the look-alike's pose
fits the depth perfectly: no depth figure tells them apart. The integrator who gave the real
colour (`new-object --colour`, manifest `colour`) gives what does.

    P  the posed model's points that face the camera and that the scene shows: projected into
       the frame, with |depth(p) - z(p)| <= thr(z(p)) (edge.candidates.facing; behind an occluder
       or off the surface: not seen)
    c(x) = (R, G) / (R + G + B)   chromaticity of an sRGB colour: brightness (shading,
       exposure) drops out, hue and saturation stay
    distance = || median_{p in P, bright} c(rgb(p)) - c(colour) ||

thr: max(distance, 3 sigma_z) of the sensor (edge.sensors), as in the agreement. Pixels darker
than DARK (R + G + B) carry no hue worth reading and are left out; with fewer than MIN_PIXELS
left the figure is NaN (nothing to judge). The median reads through a label or a highlight.
"""
from __future__ import annotations

import numpy as np

from edge import candidates, geometry, sensors
from edge.icp import ModelSurface

DARK = 60  # R + G + B (0..765) below which a pixel's chromaticity is noise
MIN_PIXELS = 20


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(..., 2) (R, G) / (R + G + B) of sRGB colours (..., 3), any scale; (1/3, 1/3) for black."""
    x = np.asarray(rgb, np.float64)
    s = x.sum(-1, keepdims=True)
    return np.where(s > 0, x[..., :2] / np.where(s > 0, s, 1.0), 1.0 / 3.0)


def seen_chromaticity(surface: ModelSurface, R: np.ndarray, t: np.ndarray, K: np.ndarray, rgb: np.ndarray,
                      depth: np.ndarray, distance: float, sensor: str = "none") -> np.ndarray:
    """The median chromaticity (2,) of the bright pixels the pose shows (module docstring); NaN (2,)
    with fewer than MIN_PIXELS of them.

    surface: the model (points, normals; edge.icp.model_surface), metres; R (3,3), t (3,) model-to-camera;
    K (3,3), rgb (H,W,3) uint8 and depth (H,W) metres (0: none) of one frame; distance, sensor: the
    inlier distance (metres) and sensor model of the agreement.
    """
    h, w = depth.shape
    if rgb.shape[:2] != (h, w):
        raise ValueError(f"rgb {rgb.shape[:2]} and depth {depth.shape} must be one grid")
    x, scene = candidates.facing(surface, R, t, K, depth)
    x = x[np.abs(scene - x[:, 2]) <= sensors.inlier_thresholds(sensor, x[:, 2], distance)]
    u, v = np.floor(geometry.project(x, K) + 0.5).astype(np.int64).T
    px = rgb[v, u].astype(np.float64)
    px = px[px.sum(1) >= DARK]
    if len(px) < MIN_PIXELS:
        return np.full(2, np.nan)
    return np.median(chromaticity(px), axis=0)


def colour_distance(surface: ModelSurface, R: np.ndarray, t: np.ndarray, K: np.ndarray, rgb: np.ndarray,
                    depth: np.ndarray, colour: tuple[int, int, int], distance: float, sensor: str = "none") -> float:
    """The chromaticity distance (0..~0.9) between the part's colour (sRGB 0-255) and the pixels the
    pose shows (seen_chromaticity, same arguments); NaN with fewer than MIN_PIXELS bright ones."""
    seen = seen_chromaticity(surface, R, t, K, rgb, depth, distance, sensor)
    return float(np.linalg.norm(seen - chromaticity(np.asarray(colour))))


def colour_of(c: np.ndarray) -> tuple[int, int, int]:
    """An sRGB colour (0-255 integers, brightest channel 255) of chromaticity c (2,): (r, g, 1 - r - g)
    scaled, for a manifest's colour. Its own chromaticity is within rounding (~0.003) of c."""
    rgb = np.array([c[0], c[1], 1.0 - c[0] - c[1]], np.float64)
    if not (np.all(np.isfinite(rgb)) and rgb.min() >= 0 and rgb.max() > 0):
        raise ValueError(f"chromaticity must be finite with r, g, 1 - r - g >= 0, got {np.asarray(c).tolist()}")
    return tuple(int(v) for v in np.round(255 * rgb / rgb.max()))
