"""Whether the scene shows a pose's outline: the share of it where the scene's surface runs on flush.

A thing standing in a scene has a depth edge along most of its outline: past the
silhouette the scene is farther (what lies behind) or nearer (what hides it), and it
meets its support only where it touches it. A pose whose visible face lies in a
larger surface (a box's face laid on a patch of the table, the rest of the box
"under" it) has none: the table fits the model as closely as the box would
(agreement, coverage and visible all 1.0), and only the mask says the patch is the
object. Measured (docs/training.md): the 120 right ok poses of three bundles on their test
scenes had at most 45% of the outline flush; that wrong pose, 72%.

    S  the posed model's silhouette on the grid (its points projected, splatted, closed)
    O  the outline ring: grid pixels with depth outside S, more than SKIP and at most
       SKIP + w pixels from it, w = RING_WIDTH x diameter in pixels at the pose's depth
    z_b(o) the model's depth at the silhouette pixel nearest o
    flush = |{o in O : |depth(o) - z_b(o)| <= TOLERANCE x thr(z_b(o))}| / |O|

thr: max(distance, 3 sigma_z) of the sensor (edge.sensors), as in the agreement. The
ring reaches a tenth of the diameter past the edge, over which a slanted surface that
runs on changes depth: hence TOLERANCE (with 1, the right poses and the wrong one came
closer). A part thinner than twice the tolerance, lying flat, meets its support all
along its outline, so the figure says nothing about it (the estimator does not compute
it: ObjectModel.stands_off).
"""
from __future__ import annotations

import cv2
import numpy as np

from edge import geometry, sensors

SKIP = 1  # px: the closed silhouette's edge may be a pixel off
RING_WIDTH = 0.1  # of the diameter
TOLERANCE = 2.0  # x the inlier threshold


def point_spacing(points: np.ndarray, tree) -> float:
    """Mean distance from each model point (M,3) to its nearest other one (metres): how far apart
    the projected points fall, so how much the silhouette needs closing."""
    return float(np.mean(tree.query(points, k=2)[0][:, 1]))


def flush(points: np.ndarray, spacing: float, diameter: float, R: np.ndarray, t: np.ndarray, K: np.ndarray,
          depth: np.ndarray, distance: float, sensor: str = "none") -> float:
    """The share (0..1) of the pose's outline ring where the scene runs on at the model's depth
    (module docstring); 0 when no ring pixel has depth.

    points (M,3) model points, metres; spacing: point_spacing of them; diameter metres; R (3,3), t (3,) model-to-camera;
    K (3,3), depth (h,w) metres (0: none) of the grid the pose was found on; distance, sensor: the
    inlier distance (metres) and sensor model of the agreement.
    """
    x = geometry.transform(points, R, t)
    x = x[x[:, 2] > 1e-6]
    h, w = depth.shape
    if len(x) == 0:
        return 0.0
    u, v = np.floor(geometry.project(x, K) + 0.5).astype(np.int64).T
    z_mean = float(np.mean(x[:, 2]))
    close = max(1, int(np.ceil(K[0, 0] * spacing / z_mean)))  # gaps between projected points
    ring = max(2, int(round(RING_WIDTH * diameter * K[0, 0] / z_mean)))
    pad = close + SKIP + ring + 1
    u0, v0 = max(0, int(u.min()) - pad), max(0, int(v.min()) - pad)
    u1, v1 = min(w, int(u.max()) + pad + 1), min(h, int(v.max()) + pad + 1)
    if u0 >= u1 or v0 >= v1:
        return 0.0
    inside = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
    zbuf = np.full((v1 - v0, u1 - u0), np.inf)
    np.minimum.at(zbuf, (v[inside] - v0, u[inside] - u0), x[inside, 2])
    # each point splatted over the gaps around it, the nearest surface winning (a z-buffer of the
    # sparse points); then the splats' overreach taken back: the silhouette closed
    kernel = np.ones((2 * close + 1, 2 * close + 1), np.uint8)
    zsil = cv2.erode(zbuf, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    sil = cv2.erode(np.isfinite(zsil).astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    if not sil.any():
        return 0.0
    dist, near_sil = cv2.distanceTransformWithLabels(1 - sil, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    sil_depth = np.zeros(int(near_sil.max()) + 1)
    sil_b = sil.astype(bool)
    sil_depth[near_sil[sil_b]] = zsil[sil_b]
    scene = depth[v0:v1, u0:u1]
    o = (~sil_b) & (dist > SKIP) & (dist <= SKIP + ring) & (scene > 0)
    if not o.any():
        return 0.0
    zb = sil_depth[near_sil[o]]
    return float(np.mean(np.abs(scene[o] - zb) <= TOLERANCE * sensors.inlier_thresholds(sensor, zb, distance)))
