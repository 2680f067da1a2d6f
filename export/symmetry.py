"""The rotational symmetries of a mesh, found by registering its surface onto itself.

A rotation S about the model's centroid c is a symmetry when the surface moved by it lies on
the surface: for points p sampled on the surface,

    mean_p  d( S (p - c) + c , surface )  <=  max(tolerance x diameter, floor)

(d: distance to the nearest of a dense sample of the surface; floor: what a depth sensor
resolves, so a small object's near-symmetry counts as one). Candidates are 64 rotations
spread over SO(3) (edge.register.rotations), each refined by point-to-plane ICP of the surface
onto itself (edge.icp.refine_many, all at once). Those that fit, differ from the identity and
from each other by more than ``min_angle_deg``, with all their products (``closure``), are the
discrete symmetries. A body of revolution lets ICP slide to many angles about one axis: four or
more fitting rotations about one axis (and a quarter of all that fit) make it a continuous
symmetry about that axis through c; eight or more about no such axis, or products past
MAX_GROUP (a rounded shape's near-fits: no finite group), a sphere-like shape (continuous about
all three model axes), or a continuous one about their one axis.

Why it matters: under a symmetry the object looks the same from poses that differ, so no
estimator can tell them apart, and the pose is right when it is right up to one of them
(ADD-S, edge.metrics.adi, for a bundle marked symmetric). Only rotations are looked for; a mirror
plane (the duck) is not a symmetry of a rigid pose.

The same symmetries make the radius targets ambiguous: the image of pose P and of P o S is
one image, but a keypoint's radius at a pixel differs between them (the sugar box: a network
blind to which of its 4 equivalent poses is meant can do no better than 0.30 dm L1, about a
constant's). ``canonical_poses`` picks one pose of each set of equivalents, the one nearest the
camera's axes, so the targets computed from it are a function of the image.
"""
from __future__ import annotations

import numpy as np

from edge.geometry import rotation_angle_deg, rotation_vectors

SURFACE_POINTS = 20000  # the dense sample of the surface
TOLERANCE = 0.01  # of the diameter, mean distance of the moved surface to the surface
FLOOR_M = 0.001
MIN_ANGLE_DEG = 10.0
AXIS_COS = 0.98  # rotation axes closer than ~11 degrees are one axis
MAX_GROUP = 24  # discrete symmetries at most (a cube's 24 rotations); more: continuous


def _axis(R: np.ndarray) -> np.ndarray:
    """Unit rotation axis (3,) of a rotation (3,3) that is not the identity."""
    w, v = np.linalg.eig(R)
    a = np.real(v[:, np.argmin(np.abs(w - 1))])
    return a / np.linalg.norm(a)


def find(surface_points: np.ndarray, diameter: float, tolerance: float = TOLERANCE, floor: float = FLOOR_M,
         queries: int = 600, starts: int = 64, min_angle_deg: float = MIN_ANGLE_DEG) -> tuple[list, list]:
    """The symmetries of a surface sampled densely by surface_points (N,3), metres.

    Returns (discrete, continuous): discrete a list of (4,4) rigid transforms of the model frame
    (metres) other than the identity; continuous a list of {"axis": (3,), "offset": (3,) metres}
    (BOP's models_info fields, in metres). Both empty for an object without symmetries.
    """
    from edge import icp, register, voting
    pts = np.asarray(surface_points, np.float64)
    c = pts.mean(0)
    surface = icp.model_surface(pts - c)
    q = surface.points[voting.subsample(len(pts), queries)]
    Rs = register.rotations(starts)
    b = icp.refine_many(q, surface, Rs, np.zeros((starts, 3)), max_distance=0.2 * diameter, iterations=30)
    moved = np.einsum("hij,nj->hni", b.R, q) + b.t[:, None, :]
    d, _ = surface.tree.query(moved.reshape(-1, 3))
    limit = max(tolerance * diameter, floor)
    fits = (d.reshape(starts, -1).mean(1) <= limit) & b.moving
    fits &= np.linalg.norm(b.t, axis=1) <= limit  # about the centroid
    kept: list[np.ndarray] = []
    for i in np.flatnonzero(fits):
        R = b.R[i]
        if rotation_angle_deg(R) < min_angle_deg or any(rotation_angle_deg(R @ K.T) < min_angle_deg for K in kept):
            continue
        kept.append(R)
    axes: list[list] = []  # [axis, count]
    for R in kept:
        a = _axis(R)
        for entry in axes:
            if abs(float(a @ entry[0])) >= AXIS_COS:
                entry[1] += 1
                break
        else:
            axes.append([a, 1])
    # an axis many of the fitting rotations share: ICP slid about it (a quarter of them: a body of
    # revolution also fits flipped, about axes across it)
    shared = [a for a, n in axes if n >= 4 and n >= 0.25 * len(kept)]
    if shared:  # the discrete ones are then samples of the continuous motion
        return [], _continuous(shared, c)
    if len(kept) >= 8:  # many, about no one axis: sphere-like
        return [], _continuous(np.eye(3), c)
    group = closure(kept, min_angle_deg)
    if len(group) > MAX_GROUP:  # no finite group at this tolerance (the peach): a turn about one axis, or all
        return [], _continuous([axes[0][0]] if len(axes) == 1 else np.eye(3), c)
    discrete = []
    for R in group[1:]:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ c  # about the centroid, in the model frame
        discrete.append(T)
    return discrete, []


def _continuous(axes, c: np.ndarray) -> list[dict]:
    """Continuous symmetries about each axis (3,) through the point c (3,), as find returns them."""
    return [{"axis": [float(x) for x in a], "offset": [float(x) for x in c]} for a in axes]


def closure(rotations: list[np.ndarray], min_angle_deg: float = MIN_ANGLE_DEG,
            limit: int = MAX_GROUP) -> list[np.ndarray]:
    """The identity, the rotations (3,3) and all their products, those within min_angle_deg of one
    already found counted once; the search stops past `limit` + 1 of them.

    Why: if P o S1 and P o S2 look like P, so does P o S1 o S2; canonical poses need the whole set
    of look-alike poses, and a few near-fits of a rounded shape (the peach: turns of 22 and 172
    degrees) generate far more than any finite group a part would have.
    """
    group = [np.eye(3)]
    frontier = list(rotations)
    while frontier and len(group) <= limit:
        R = frontier.pop(0)
        if min(rotation_angle_deg(R @ G.T) for G in group) < min_angle_deg:
            continue
        group.append(R)
        frontier.extend(R @ S for S in rotations)
    return group


def bop_discrete(T: np.ndarray) -> list[float]:
    """A (4,4) symmetry in metres as BOP's models_info symmetries_discrete entry: row-major, mm."""
    T = np.array(T, np.float64)
    T[:3, 3] *= 1000.0
    return [round(float(x), 9) for x in T.ravel()]


def bop_continuous(c: dict) -> dict:
    """A continuous symmetry {"axis", "offset" (m)} as BOP's entry (offset in mm)."""
    return {"axis": [round(float(x), 9) for x in c["axis"]], "offset": [round(float(x) * 1000.0, 6) for x in c["offset"]]}


def _skew(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit axis a (3,) and its cross-product matrix [a]x (3,3)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return a, np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _trace_terms(R: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) (N,) with trace(R Rot(axis, theta)) = A cos(theta) + B sin(theta) + a^T R a, R (N,3,3)
    (Rodrigues: Rot = I + sin(theta) [a]x + (1 - cos(theta)) [a]x^2, [a]x^2 = a a^T - I)."""
    a, Kx = _skew(axis)
    aRa = np.einsum("i,nij,j->n", a, R, a)
    return np.trace(R, axis1=1, axis2=2) - aRa, np.einsum("nij,ji->n", R, Kx)


def canonical_poses(R: np.ndarray, t: np.ndarray, discrete: list[tuple[np.ndarray, np.ndarray]],
                    continuous: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Of each pose's symmetric equivalents, the one nearest the camera's axes.

    R: (N,3,3), t: (N,3) model-to-camera (metres). discrete: [(S_R (3,3), S_t (3,))], maps
    x -> S_R x + S_t of the model frame that leave the model unchanged; continuous: [(axis (3,),
    offset (3,))], rotations by any angle about the line through offset (edge.sources.bop_scene.
    model_symmetries gives both from BOP's mm entries). An equivalent of (R, t) is
    (R S_R, R S_t + t). Returned: the equivalent of largest trace (smallest rotation angle from
    the identity), over {identity} and the discrete ones, each followed by the continuous
    rotation that maximises it (one axis: theta = atan2(B, A), _trace_terms); two or more
    continuous axes (a sphere-like shape) rotate the model freely about the first offset, and
    the equivalent is the identity rotation about that point. Poses of an object without
    symmetries come back as they are (copies).
    """
    R = np.array(R, np.float64).reshape(-1, 3, 3)
    t = np.array(t, np.float64).reshape(-1, 3)
    if len(continuous) >= 2:
        c = np.asarray(continuous[0][1], np.float64)
        return np.broadcast_to(np.eye(3), R.shape).copy(), t + R @ c - c
    best_R, best_t = R.copy(), t.copy()
    best = np.full(len(R), -np.inf)
    for S_R, S_t in [(np.eye(3), np.zeros(3))] + [(np.asarray(a, np.float64), np.asarray(b, np.float64))
                                                  for a, b in discrete]:
        Rs, ts = R @ S_R, t + R @ S_t
        if continuous:  # x -> Q (x - c) + c after S: R' = Rs Q, t' = Rs (c - Q c) + ts
            axis, c = (np.asarray(x, np.float64) for x in continuous[0])
            A, B = _trace_terms(Rs, axis)
            Q = rotation_vectors(np.outer(np.arctan2(B, A), axis / np.linalg.norm(axis)))
            ts = ts + Rs @ c - np.einsum("nij,njk,k->ni", Rs, Q, c)
            Rs = Rs @ Q
        score = np.trace(Rs, axis1=1, axis2=2)
        take = score > best + 1e-12
        best_R[take], best_t[take], best[take] = Rs[take], ts[take], score[take]
    return best_R, best_t
