"""Global registration: the model posed on a blob's depth points from rotations all over SO(3).

A network trained briefly (or meeting a real sensor) segments the object well before its radii
are good enough for the votes to meet: the voted pose can be several centimetres off while the
mask still outlines the object. The blob's back-projected points are then a partial view of the
model's surface, and the model can be fitted to them without the radii:

1. Starts: the voted pose's rotation and ``starts`` rotations spread evenly over SO(3)
   (super-Fibonacci spirals, Alexa 2022), each placed so the model's centre lies a quarter
   diameter behind the blob's median point along the viewing ray.
2. Every start takes a few point-to-plane ICP steps on a sample of the points (edge.icp,
   all starts in one batch; pair threshold from half the diameter, halving each step).
3. The ``keep`` best by support (agreement x coverage, edge.candidates, on samples) and the
   hint are refined on more points; the best supported of them on all points is the
   registration, unless it beats the hint's own refinement by less than a margin.

For the ok rule's last check, ``turned_rival`` turns a pose about the model's principal axes and
refines each turn: a second answer near the kept one (a near-symmetric part turned about its
axis) that the spread starts seldom reach.

The support, not the ICP residual, decides: a rotation that lays the visible patch onto the
model's far side fits as closely, but explains less of the surface the model would show.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from edge import candidates, geometry, horn, icp, metrics, voting

MODES = ("off", "auto", "always")  # when the estimator registers (EstimatorConfig.register)

# psi: the real root of psi^4 = psi + 4 (Alexa 2022, eq. 4); phi = sqrt(2)
_PHI, _PSI = np.sqrt(2.0), 1.533751168755204288118041


def rotations(n: int) -> np.ndarray:
    """n rotations (n,3,3) spread evenly over SO(3): the super-Fibonacci spiral of unit quaternions.

    Sample i (s = i + 1/2): q = (r sin a, r cos a, R sin b, R cos b), r = sqrt(s/n),
    R = sqrt(1 - s/n), a = 2 pi s / phi, b = 2 pi s / psi.
    """
    s = np.arange(n) + 0.5
    r, rr = np.sqrt(s / n), np.sqrt(1 - s / n)
    a, b = 2 * np.pi * s / _PHI, 2 * np.pi * s / _PSI
    x, y, z, w = r * np.sin(a), r * np.cos(a), rr * np.sin(b), rr * np.cos(b)
    return horn.quaternion_to_matrix(np.stack([w, x, y, z], -1))


@dataclass
class Registration:
    R: np.ndarray  # (3,3) model-to-camera
    t: np.ndarray  # (3,)
    agreement: float
    coverage: float
    visible: float
    from_hint: bool = False  # the hint's own refinement won (no other start beat it by the margin)
    # the best supported other pose refined, farther than RIVAL_DISTANCE x the diameter from this
    # one (ADD, or ADD-S for a symmetric object): its support (0 when none) and that distance
    rival_support: float = 0.0
    rival_distance: float = 0.0

    @property
    def support(self) -> float:
        return candidates.support(self.agreement, self.coverage)


RIVAL_DISTANCE = 0.1  # x the diameter: a pose this far from another is a different answer (the 10% line)
RIVAL_POINTS = 300  # model points for the distance between two poses


@dataclass(frozen=True)
class RegisterSettings:
    starts: int = 64  # rotations over SO(3), besides the hint
    keep: int = 4  # starts refined after the coarse steps
    coarse_points: int = 150  # blob points for the coarse steps and their support
    coarse_iterations: int = 6
    fine_points: int = 500
    fine_iterations: int = 12
    model_step: int = 8  # every 8th model point for the coarse coverage
    margin: float = 0.02  # support another start needs over the hint's own refinement
    lookup: str = "fine"  # the fine step's model points (edge.icp.refine_many)


def register(points: np.ndarray, surface: icp.ModelSurface, diameter: float, K: np.ndarray, depth: np.ndarray,
             distance: float, sensor: str = "none", hint: tuple[np.ndarray, np.ndarray] | None = None,
             settings: RegisterSettings = RegisterSettings(), symmetric: bool = False) -> Registration | None:
    """The best supported pose of the model on a blob (module docstring); None without points.

    points: (N,3) camera-frame points of the blob (metres); K, depth: the grid they come from
    (for the coverage); distance, sensor: the inlier distance and depth noise model of the
    support; hint: a pose (R (3,3), t (3,)) to start from as it is, besides the spread
    rotations (the voted pose). It is always refined, and the returned registration is the
    hint's own refinement unless another start beats its support by more than settings.margin.
    symmetric: poses are compared by ADD-S (the rival, Registration.rival_*).
    """
    pts = np.asarray(points, np.float64)
    if len(pts) < 3:
        return None
    st = settings
    Rs = rotations(st.starts)
    centre = surface.points.mean(0)
    c = np.median(pts, axis=0)
    behind = c + c / np.linalg.norm(c) * 0.25 * diameter
    ts = behind[None] - Rs @ centre
    if hint is not None:
        Rs = np.concatenate([np.asarray(hint[0], np.float64)[None], Rs])
        ts = np.concatenate([np.asarray(hint[1], np.float64).reshape(1, 3), ts])

    coarse = pts[voting.subsample(len(pts), st.coarse_points)]
    b = icp.refine_many(coarse, surface, Rs, ts, max_distance=0.5 * diameter, iterations=st.coarse_iterations,
                        lookup="coarse")
    best = np.argsort(-_coarse_support(coarse, surface, b, K, depth, distance, sensor, st), kind="stable")[:st.keep]
    if hint is not None:  # the hint is refined whatever its coarse support, as the first
        best = np.concatenate([[0], best[best != 0]])
        # from its own pose: the local refinement of a pose already near
        b.R[0], b.t[0] = Rs[0], ts[0]

    fR, ft, a, cov, vis = _refined_support(pts, surface, diameter, b.R[best], b.t[best], K, depth, distance, sensor,
                                           st)
    sup = a * cov
    i = int(np.argmax(sup))
    if hint is not None and sup[i] <= sup[0] + st.margin:
        i = 0
    rival, gap = _rival(surface, fR, ft, sup, i, RIVAL_DISTANCE * diameter, symmetric)
    return Registration(fR[i], ft[i], float(a[i]), float(cov[i]), float(vis[i]),
                        from_hint=hint is not None and i == 0, rival_support=rival, rival_distance=gap)


def _coarse_support(sample: np.ndarray, surface: icp.ModelSurface, b: icp.IcpBatch, K: np.ndarray,
                    depth: np.ndarray, distance: float, sensor: str, st: RegisterSettings) -> np.ndarray:
    """(H,) support of the coarse poses b on the sample they were refined on (coarse lookups)."""
    return (candidates.agreement_many(sample, surface, b.R, b.t, distance, sensor, coarse=True)
            * candidates.coverage_many(sample, surface, b.R, b.t, K, depth, distance, sensor, st.model_step)[0])


def _refined_support(pts: np.ndarray, surface: icp.ModelSurface, diameter: float, R: np.ndarray, t: np.ndarray,
                     K: np.ndarray, depth: np.ndarray, distance: float, sensor: str, st: RegisterSettings):
    """The fine step (refine) of poses R (H,3,3), t (H,3) and their figures on all the blob's points:
    (R, t, agreement (H,), coverage (H,), visible (H,))."""
    fR, ft = refine(pts, surface, diameter, R, t, st)
    a = candidates.agreement_many(pts, surface, fR, ft, distance, sensor)
    cov, vis = candidates.coverage_many(pts, surface, fR, ft, K, depth, distance, sensor)
    return fR, ft, a, cov, vis


def _distances(surface: icp.ModelSurface, R: np.ndarray, t: np.ndarray, R0: np.ndarray, t0: np.ndarray,
               symmetric: bool) -> np.ndarray:
    """ADD(-S) (H,) of poses R (H,3,3), t (H,3) from the pose R0 (3,3), t0 (3,) (edge.metrics.add,
    adi with pose R0 as the reference), on RIVAL_POINTS model points, all poses at once. For ADD-S
    each pose's nearest points come from one tree of the model points: the reference points moved
    into each pose's model frame, R^T (R0 x + t0 - t)."""
    pts = surface.points[voting.subsample(len(surface.points), RIVAL_POINTS)]
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    if not symmetric:
        d = pts @ (R - R0).transpose(0, 2, 1) + (t - t0)[:, None, :]
        return np.linalg.norm(d, axis=2).mean(1)
    q = ((pts @ np.asarray(R0).T + t0)[None] - t[:, None, :]) @ R  # rows: R^T (y - t)
    dist, _ = cKDTree(pts).query(q.reshape(-1, 3), k=1)
    return dist.reshape(len(R), len(pts)).mean(1)


def _rival(surface: icp.ModelSurface, R: np.ndarray, t: np.ndarray, sup: np.ndarray, i: int, far: float,
           symmetric: bool) -> tuple[float, float]:
    """The support and distance of the best supported pose of R (H,3,3), t (H,3) (supports sup (H,))
    farther than `far` metres from pose i; (0, 0) when none is."""
    d = _distances(surface, R, t, R[i], t[i], symmetric)
    for j in np.argsort(-sup, kind="stable"):
        if j != i and d[j] > far:
            return float(sup[j]), float(d[j])
    return 0.0, 0.0


TURNS = np.deg2rad([20.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0, 340.0])  # about each principal axis


def turns(surface: icp.ModelSurface, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose R (3,3), t (3,) turned about each principal axis of the model (through its centre)
    by each of TURNS: (R (3T,3,3), t (3T,3)). The model centre stays where the pose puts it."""
    c = surface.points.mean(0)
    axes = geometry.principal_axes(surface.points)
    dR = geometry.rotation_vectors((axes.T[:, None, :] * TURNS[None, :, None]).reshape(-1, 3))
    Rs = np.asarray(R, np.float64) @ dR
    return Rs, np.asarray(t, np.float64) + R @ c - Rs @ c


def turned_rival(points: np.ndarray, surface: icp.ModelSurface, diameter: float, R: np.ndarray, t: np.ndarray,
                 K: np.ndarray, depth: np.ndarray, distance: float, sensor: str = "none", symmetric: bool = False,
                 settings: RegisterSettings = RegisterSettings()) -> tuple[float, float]:
    """(support, ADD(-S) distance) of the best supported of the pose's turns (turns) farther than
    RIVAL_DISTANCE x the diameter from the pose; (0, 0) when none is. Each turn takes the
    coarse steps on a sample of the blob's points (N,3) (settings.coarse_points, pair threshold from a
    tenth of the diameter); the settings.keep best supported take the fine step (refine).

    The registration's starts are spread over SO(3), so a pose a few tens of degrees about a
    near-symmetry axis from the kept one (a mug whose handle is hidden) is seldom among those it
    refines; turned from the kept pose, it is found where the scene cannot tell the two apart."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 3:
        return 0.0, 0.0
    Rs, ts = turns(surface, R, t)
    sample = pts[voting.subsample(len(pts), settings.coarse_points)]
    b = icp.refine_many(sample, surface, Rs, ts, max_distance=0.1 * diameter, iterations=settings.coarse_iterations,
                        lookup=settings.lookup)
    s = _coarse_support(sample, surface, b, K, depth, distance, sensor, settings)
    # only a turn the coarse steps left far from the pose can be its rival: the best supported of
    # those take the fine step (a near one, better supported, would crowd them out and slide home)
    far = _distances(surface, b.R, b.t, R, t, symmetric) > RIVAL_DISTANCE * diameter
    if not far.any():
        return 0.0, 0.0
    best = np.flatnonzero(far)[np.argsort(-s[far], kind="stable")][:settings.keep]
    # then refined as the registration's fine step: one that slides back towards the pose ends on
    # it, not a few millimetres past the rival distance
    fR, ft, a, cov, _ = _refined_support(pts, surface, diameter, b.R[best], b.t[best], K, depth, distance, sensor,
                                         settings)
    R_all = np.concatenate([np.asarray(R, np.float64)[None], fR])
    t_all = np.concatenate([np.asarray(t, np.float64)[None], ft])
    sup = np.concatenate([[np.inf], a * cov])  # the pose itself is never its own rival
    return _rival(surface, R_all, t_all, sup, 0, RIVAL_DISTANCE * diameter, symmetric)


def refine(points: np.ndarray, surface: icp.ModelSurface, diameter: float, R: np.ndarray, t: np.ndarray,
           settings: RegisterSettings = RegisterSettings()) -> tuple[np.ndarray, np.ndarray]:
    """The fine step alone: poses R (H,3,3), t (H,3) refined on a blob's points (N,3) by
    point-to-plane ICP (settings.fine_points of them, settings.fine_iterations steps, pair
    threshold from a tenth of the diameter); returns (R (H,3,3), t (H,3))."""
    pts = np.asarray(points, np.float64)
    fine = pts[voting.subsample(len(pts), settings.fine_points)]
    f = icp.refine_many(fine, surface, np.asarray(R, np.float64), np.asarray(t, np.float64),
                        max_distance=0.1 * diameter, iterations=settings.fine_iterations, lookup=settings.lookup)
    return f.R, f.t


def warm_up(surface: icp.ModelSurface, diameter: float) -> None:
    """Build the model's grids and compile (or load from the cache) the numba kernels of the
    registration, the refinement and their figures, so the first frame is not slow."""
    t = np.array([0.0, 0.0, 2.0 * diameter + 0.1])
    pts = surface.points[::max(1, len(surface.points) // 200)] + t
    K = np.array([[100.0, 0.0, 8.0], [0.0, 100.0, 8.0], [0.0, 0.0, 1.0]])
    register(pts, surface, diameter, K, np.full((16, 16), t[2]), 0.01, hint=(np.eye(3), t),
             settings=RegisterSettings(starts=4, keep=2, coarse_iterations=2, fine_iterations=2))
