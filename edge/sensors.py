"""Depth noise of the sensor a run uses, for the confidence: sigma_z(z), metres.

A point counts as on the posed model when it is within
    max(inlier_distance, k * sigma_z(z))                  (edge.estimator.surface_agreement)
so a sensor that is noisier at the object's distance does not turn right poses
into low_confidence. Models (z in metres):
    none     sigma_z = 0 (the fixed inlier_distance alone; what the demo figures use)
    oak-d    stereo, disparity noise sigma_d px:  sigma_z = z^2 sigma_d / (f B),
             f = 441.25 px (640x400 mono), B = 0.075 m, sigma_d = 0.25 px (a real matcher on
             textured surfaces; the renders use 0.08 px)
    kinect   structured light, Kinect v1 class (Nguyen, Izadi, Lovell 2012, axial noise):
             sigma_z = 0.0012 + 0.0019 (z - 0.4)^2
"""
from __future__ import annotations

import numpy as np

SENSORS = ("none", "oak-d", "kinect")
OAK_F_PX, OAK_BASELINE_M, OAK_SIGMA_D_PX = 441.25, 0.075, 0.25
KINECT_AXIAL_A_M, KINECT_AXIAL_B_PER_M = 0.0012, 0.0019  # sigma_z = a + b (z - 0.4)^2


def depth_sigma(sensor: str, z: np.ndarray) -> np.ndarray:
    """sigma_z (m) of each depth z (m) for the named sensor model; same shape as z."""
    z = np.asarray(z, np.float64)
    if sensor == "none":
        return np.zeros_like(z)
    if sensor == "oak-d":
        return z * z * OAK_SIGMA_D_PX / (OAK_F_PX * OAK_BASELINE_M)
    if sensor == "kinect":
        return KINECT_AXIAL_A_M + KINECT_AXIAL_B_PER_M * (z - 0.4) ** 2
    raise ValueError(f"sensor must be one of {', '.join(SENSORS)}, got {sensor!r}")


def inlier_thresholds(sensor: str, z: np.ndarray, base: float, k: float = 3.0) -> np.ndarray:
    """Per-point inlier distance: max(base, k sigma_z(z)), metres."""
    return np.maximum(base, k * depth_sigma(sensor, z))
