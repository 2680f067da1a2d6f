"""Radial voting: each scene point votes on the sphere of its predicted radius.

RCVPose (ECCV 2022), with a rasterizer instead of the reference's
points x whole-cube test:

1. Accumulator: the per-axis bounding box of the points grown by the largest
   radius (plus one voxel), int32 counts.
2. Each sphere (p, r) is rasterized shell-only, slice by slice: a voxel is "on
   the surface" when its centre c satisfies r - v/2 <= ||c - p|| < r + v/2
   (v the voxel size), i.e. the shell one voxel thick centred on the sphere,
   so each sphere casts about 4 pi r^2 / v^2 votes and radii are never
   rounded to whole voxels. Per z slice and y row the voxels on the shell are
   one or two x runs, found with two square roots.
3. Peak: argmax, then a parabola through the peak and its neighbours per
   axis (sub-voxel), then a robust least-squares fit of the keypoint k to the
   inlier points: min_k sum_i rho(||p_i - k|| - r_i), Tukey's rho, by
   Gauss-Newton. The final keypoint is far more accurate than the voxel.

Coarse-to-fine (the default, chosen by measurement; see `rcvpose-edge bench
voting`): vote a subsample of points into a grid `coarse_factor` times
coarser, keep the few strongest separated peaks (a one-sided view also votes
near the mirror image of the keypoint through the visible surface), vote
again at full resolution only in a small window around each, keep the
strongest, refine. method="full" votes everything at full resolution.

Threads split the accumulator into disjoint blocks of z slices, so no two
threads ever write the same voxel (no atomics, no race).

numba kernels are compiled with cache=True: the first call in a fresh
environment compiles them (a few seconds, written to __pycache__); later
processes load the cache (~0.1 s). `warm_up()` triggers it explicitly.
"""
from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

DEFAULT_VOXEL = 0.005
DEFAULT_MAX_BYTES = 64 * 1024 * 1024


class VotingError(ValueError):
    """Input that cannot be voted on (empty, non-finite, accumulator over the memory cap)."""


@dataclass
class VoteResult:
    """One voted keypoint.

    keypoint: (3,) metres. score: inlier fraction (0..1). peak_votes: votes at
    the accumulator peak. inlier_threshold: final |residual| bound (m).
    grid_shape: the largest accumulator used. n_points: points that voted.
    """
    keypoint: np.ndarray
    score: float
    peak_votes: int
    inlier_threshold: float
    grid_shape: tuple[int, int, int]
    n_points: int


# ---------------------------------------------------------------- kernels

@nb.njit(cache=True, nogil=True, inline="always")
def _first_above(a):
    """Smallest integer i > a, clipped at 0 (a is in voxel units)."""
    return int(a) + 1 if a >= 0.0 else 0


@nb.njit(cache=True, nogil=True, inline="always")
def _first_at_or_above(a):
    """Smallest integer i >= a, clipped at 0."""
    if a <= 0.0:
        return 0
    i = int(a)
    return i if i == a else i + 1


@nb.njit(cache=True, nogil=True)
def _cast_votes_slices(points, radii, origin, voxel, acc, k_lo, k_hi):
    """Add each sphere's shell to acc[k_lo:k_hi] (the slices this call owns).

    Coordinates are shifted to voxel units with voxel centres on integers, so
    a run of centres with a <= x < b is i in [ceil(a), ceil(b) - 1].
    """
    nz, ny, nx = acc.shape
    inv = 1.0 / voxel
    for n in range(points.shape[0]):
        # point in voxel units, centre of voxel (i, j, k) at (i, j, k)
        px = (points[n, 0] - origin[0]) * inv - 0.5
        py = (points[n, 1] - origin[1]) * inv - 0.5
        pz = (points[n, 2] - origin[2]) * inv - 0.5
        r = radii[n] * inv
        ro2 = (r + 0.5) * (r + 0.5)
        ri2 = (r - 0.5) * (r - 0.5) if r > 0.5 else -1.0
        k0 = max(k_lo, _first_at_or_above(pz - r - 0.5))
        k1 = min(k_hi - 1, int(math.floor(pz + r + 0.5)))
        for k in range(k0, k1 + 1):
            dz = k - pz
            ao = ro2 - dz * dz
            if ao < 0.0:
                continue
            ai = ri2 - dz * dz if ri2 > 0.0 else -1.0
            yo = math.sqrt(ao)
            j0 = _first_at_or_above(py - yo)
            j1 = min(ny - 1, int(math.floor(py + yo)))
            for j in range(j0, j1 + 1):
                dy = j - py
                bo = ao - dy * dy
                if bo < 0.0:
                    continue
                xo = math.sqrt(bo)
                bi = ai - dy * dy
                # on the shell: ri <= ||c - p|| < ro, i.e. xi <= |dx| < xo
                if bi > 0.0:
                    xi = math.sqrt(bi)
                    i0 = _first_above(px - xo)
                    i1 = min(nx - 1, int(math.floor(px - xi)))
                    for i in range(i0, i1 + 1):
                        acc[k, j, i] += 1
                    i0 = _first_at_or_above(px + xi)
                    i1 = min(nx - 1, _first_at_or_above(px + xo) - 1)
                    for i in range(i0, i1 + 1):
                        acc[k, j, i] += 1
                else:
                    i0 = _first_above(px - xo)
                    i1 = min(nx - 1, _first_at_or_above(px + xo) - 1)
                    for i in range(i0, i1 + 1):
                        acc[k, j, i] += 1


@nb.njit(cache=True, nogil=True, parallel=True)
def _cast_votes(points, radii, origin, voxel, acc, n_blocks):
    """Rasterize all shells; thread b owns a disjoint block of z slices."""
    nz = acc.shape[0]
    step = (nz + n_blocks - 1) // n_blocks
    for b in nb.prange(n_blocks):
        k_lo = b * step
        k_hi = min(nz, k_lo + step)
        if k_lo < k_hi:
            _cast_votes_slices(points, radii, origin, voxel, acc, k_lo, k_hi)


@nb.njit(cache=True, nogil=True)
def _refine_least_squares(points, radii, k_init, c_init, c_min, max_step, iters):
    """Tukey-weighted Gauss-Newton on r_i(k) = ||p_i - k|| - radius_i.

    Returns (k, c, inliers): the scale c shrinks towards a robust estimate of
    the residual spread (MAD), bounded below by c_min.
    """
    k = k_init.copy()
    c = c_init
    n = points.shape[0]
    res = np.empty(n)
    for it in range(iters):
        A = np.zeros((3, 3))
        g = np.zeros(3)
        for i in range(n):
            d0 = k[0] - points[i, 0]
            d1 = k[1] - points[i, 1]
            d2 = k[2] - points[i, 2]
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            e = dist - radii[i]
            res[i] = e
            if abs(e) >= c or dist < 1e-12:
                continue
            w = 1.0 - (e / c) ** 2
            w = w * w
            u0, u1, u2 = d0 / dist, d1 / dist, d2 / dist
            A[0, 0] += w * u0 * u0
            A[0, 1] += w * u0 * u1
            A[0, 2] += w * u0 * u2
            A[1, 1] += w * u1 * u1
            A[1, 2] += w * u1 * u2
            A[2, 2] += w * u2 * u2
            g[0] += w * e * u0
            g[1] += w * e * u1
            g[2] += w * e * u2
        A[1, 0] = A[0, 1]
        A[2, 0] = A[0, 2]
        A[2, 1] = A[1, 2]
        tr = A[0, 0] + A[1, 1] + A[2, 2]
        if tr <= 0.0:
            break
        # small damping: a one-sided view leaves the lateral directions weak
        for a in range(3):
            A[a, a] += 1e-6 * tr
        step = -np.linalg.solve(A, g)
        norm = math.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2)
        if norm > max_step:
            step *= max_step / norm
        k += step
        # robust spread of the near residuals sets the scale (first iterations
        # only: the median is the costly part)
        near = np.abs(res[np.abs(res) < c]) if it < 3 else res[:0]
        if near.size >= 8:
            c = max(c_min, min(c, 4.685 * 1.4826 * np.median(near)))
        if norm < 1e-6 and it >= 3:  # 1 um
            break
    inl = 0
    for i in range(n):
        d0 = k[0] - points[i, 0]
        d1 = k[1] - points[i, 1]
        d2 = k[2] - points[i, 2]
        if abs(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - radii[i]) < c:
            inl += 1
    return k, c, inl


@nb.njit(cache=True, nogil=True)
def _subvoxel(acc, k, j, i, origin, voxel):
    """The centre (3,) of accumulator voxel (k, j, i) plus a 3-point parabola offset per axis (clamped to
    +-0.5 voxel): the sub-voxel peak."""
    nz, ny, nx = acc.shape
    c = float(acc[k, j, i])
    out = np.empty(3)
    for axis in range(3):  # x, y, z; the accumulator is (z, y, x)
        at = i if axis == 0 else (j if axis == 1 else k)
        n = nx if axis == 0 else (ny if axis == 1 else nz)
        off = 0.0
        if 0 < at < n - 1:
            if axis == 0:
                m, p = float(acc[k, j, i - 1]), float(acc[k, j, i + 1])
            elif axis == 1:
                m, p = float(acc[k, j - 1, i]), float(acc[k, j + 1, i])
            else:
                m, p = float(acc[k - 1, j, i]), float(acc[k + 1, j, i])
            den = m - 2 * c + p
            if den < 0:
                off = min(max(0.5 * (m - p) / den, -0.5), 0.5)
        out[axis] = origin[axis] + (at + 0.5) * voxel + off * voxel
    return out


@nb.njit(cache=True, nogil=True)
def _argmax3(acc):
    """(value, k, j, i) of the first largest count (C order, as np.argmax)."""
    nz, ny, nx = acc.shape
    best, bk, bj, bi = acc[0, 0, 0], 0, 0, 0
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                if acc[k, j, i] > best:
                    best, bk, bj, bi = acc[k, j, i], k, j, i
    return best, bk, bj, bi


@nb.njit(cache=True, nogil=True)
def _fine_peak(acc_c, origin, vc, pf, rf, voxel, w, candidates, separation, min_ratio):
    """Steps 2-3 of coarse-to-fine after the coarse vote: up to `candidates` coarse peaks at least
    `separation` coarse voxels apart and >= min_ratio of the best (strongest first), each at its
    sub-voxel centre; the one most fine spheres (pf (N,3), rf (N,)) pass within half a coarse voxel
    of; the fine vote in the (2w+1)^3 window of `voxel` around it, and that accumulator's sub-voxel
    peak. Returns (peak votes, keypoint (3,)); peak 0: no vote landed."""
    work = acc_c.copy()
    best_support, best_c = -1, np.zeros(3)
    top = 0
    for _ in range(candidates):
        val, k, j, i = _argmax3(work)
        if val <= 0 or (top > 0 and val < min_ratio * top):
            break
        if top == 0:
            top = val
        c = _subvoxel(acc_c, k, j, i, origin, vc)
        support = 0
        for n in range(pf.shape[0]):
            d0, d1, d2 = pf[n, 0] - c[0], pf[n, 1] - c[1], pf[n, 2] - c[2]
            if abs(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - rf[n]) < 0.5 * vc:
                support += 1
        if support > best_support:
            best_support, best_c = support, c
        work[max(0, k - separation):k + separation + 1, max(0, j - separation):j + separation + 1,
             max(0, i - separation):i + separation + 1] = 0
    if best_support < 0:
        return 0, best_c
    o_w = best_c - (w + 0.5) * voxel
    acc = np.zeros((2 * w + 1, 2 * w + 1, 2 * w + 1), np.int32)
    _cast_votes_slices(pf, rf, o_w, voxel, acc, 0, 2 * w + 1)
    val, k, j, i = _argmax3(acc)
    return val, _subvoxel(acc, k, j, i, o_w, voxel)


# ---------------------------------------------------------------- helpers

def _n_blocks() -> int:
    return max(1, nb.get_num_threads())


def _grid(points: np.ndarray, rmax: float, voxel: float, max_bytes: int
          ) -> tuple[np.ndarray, tuple[int, int, int]]:
    lo = points.min(0) - rmax - voxel
    hi = points.max(0) + rmax + voxel
    shape_xyz = np.ceil((hi - lo) / voxel).astype(np.int64)
    nbytes = int(np.prod(shape_xyz)) * 4
    if nbytes > max_bytes:
        ext = (hi - lo) * 1000
        raise VotingError(
            f"accumulator {shape_xyz.tolist()} voxels of {voxel * 1000:g} mm = {nbytes / 2**20:.0f} MiB exceeds the "
            f"{max_bytes / 2**20:.0f} MiB cap (points span {ext[0]:.0f} x {ext[1]:.0f} x {ext[2]:.0f} mm "
            f"with radii up to {rmax * 1000:.0f} mm: is the mask spread over the scene?)")
    return lo, (int(shape_xyz[2]), int(shape_xyz[1]), int(shape_xyz[0]))


def _vote(points: np.ndarray, radii: np.ndarray, origin: np.ndarray, voxel: float,
          shape_zyx: tuple[int, int, int]) -> np.ndarray:
    acc = np.zeros(shape_zyx, dtype=np.int32)
    blocks = min(_n_blocks(), shape_zyx[0])
    if blocks > 1:
        _cast_votes(points, radii, origin, voxel, acc, blocks)
    else:  # one block: the same votes without numba's threading layer (threads may vote at once)
        _cast_votes_slices(points, radii, origin, voxel, acc, 0, shape_zyx[0])
    return acc


def subsample(n: int, cap: int) -> np.ndarray | slice:
    """Indices of at most cap of n items, evenly spread and deterministic (all of them when cap <= 0 or n <= cap)."""
    if cap <= 0 or n <= cap:
        return slice(None)
    return np.linspace(0, n - 1, cap).round().astype(np.int64)


def _validate_points(points: np.ndarray, voxel_size: float) -> np.ndarray:
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise VotingError(f"points must be (N,3), got {p.shape}")
    if len(p) < 3:
        raise VotingError(f"need at least 3 points to vote, got {len(p)}")
    if not np.all(np.isfinite(p)):
        raise VotingError("points or radii contain NaN or inf")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise VotingError(f"voxel_size must be > 0, got {voxel_size}")
    return p


def _validate_radii(p: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.ascontiguousarray(radii, dtype=np.float64)
    if r.ndim != 1 or len(r) != len(p):
        raise VotingError(f"radii must be (N,) matching points, got {r.shape} for {len(p)} points")
    if not np.all(np.isfinite(r)):
        raise VotingError("points or radii contain NaN or inf")
    keep = r > 0  # a non-positive radius is no vote
    if np.count_nonzero(keep) < 3:
        raise VotingError("fewer than 3 points with a positive radius")
    if not np.all(keep):
        p, r = np.ascontiguousarray(p[keep]), np.ascontiguousarray(r[keep])
    return p, r


# ---------------------------------------------------------------- public API

def vote_keypoint_detailed(points: np.ndarray, radii: np.ndarray, voxel_size: float = DEFAULT_VOXEL, *,
                           method: str = "coarse_to_fine", coarse_factor: int = 6,
                           coarse_points: int = 200, fine_points: int = 400, candidates: int = 3,
                           window: float = 0.75, max_bytes: int = DEFAULT_MAX_BYTES,
                           refine: bool = True, refine_iters: int = 15) -> VoteResult:
    """Vote one keypoint; see the module docstring for the algorithm.

    Args:
        points: (N,3) scene points, metres.
        radii: (N,) predicted distance of each point to the keypoint, metres.
        voxel_size: accumulator voxel edge (m), 5 mm by default.
        method: "coarse_to_fine" (default) or "full".
        coarse_factor: coarse voxel = coarse_factor * voxel_size.
        coarse_points / fine_points: points voting in each stage (evenly
            subsampled; 0 = all). The least-squares refinement uses all points.
        candidates: coarse peaks examined (mirror-image ambiguity).
        window: half-size of the fine window, in coarse voxels.
        max_bytes: accumulator memory cap; larger grids raise VotingError.
    """
    return _vote_checked(_validate_points(points, voxel_size), radii, voxel_size, method=method,
                         coarse_factor=coarse_factor, coarse_points=coarse_points, fine_points=fine_points,
                         candidates=candidates, window=window, max_bytes=max_bytes, refine=refine,
                         refine_iters=refine_iters)


def _vote_checked(p: np.ndarray, radii: np.ndarray, voxel_size: float, *, method: str, coarse_factor: int,
                  coarse_points: int, fine_points: int, candidates: int, window: float, max_bytes: int,
                  refine: bool, refine_iters: int) -> VoteResult:
    """vote_keypoint_detailed on points already checked by _validate_points."""
    p, r = _validate_radii(p, radii)
    v = float(voxel_size)
    if method == "full":
        origin, shape = _grid(p, float(r.max()), v, max_bytes)
        acc = _vote(p, r, origin, v, shape)
        peak, k, j, i = _argmax3(acc)
        k0, grid_shape = _subvoxel(acc, k, j, i, origin, v), shape
    elif method == "coarse_to_fine":
        vc = v * coarse_factor
        origin, shape = _grid(p, float(r.max()), vc, max_bytes)
        sc = subsample(len(p), coarse_points)
        acc_c = _vote(np.ascontiguousarray(p[sc]), np.ascontiguousarray(r[sc]), origin, vc, shape)
        sf = subsample(len(p), fine_points)
        pf, rf = np.ascontiguousarray(p[sf]), np.ascontiguousarray(r[sf])
        w = int(math.ceil(window * coarse_factor))
        # the strongest coarse peak is not always the keypoint (mirror image of
        # a one-sided view): pick the candidate most spheres pass near
        peak, k0 = _fine_peak(acc_c, origin, vc, pf, rf, v, w, candidates, 2, 0.5)
        grid_shape = shape
    else:
        raise VotingError(f"unknown voting method {method!r}")
    peak = int(peak)
    if peak <= 0:
        raise VotingError("no votes landed in the accumulator")
    if not refine:
        c = v
        inl = int(np.count_nonzero(np.abs(np.linalg.norm(p - k0, axis=1) - r) < c))
        return VoteResult(k0, inl / len(p), peak, c, grid_shape, len(p))
    k, c, inl = _refine_least_squares(p, r, k0, 2.0 * v, 0.5 * v, v, refine_iters)
    return VoteResult(np.asarray(k), inl / len(p), peak, float(c), grid_shape, len(p))


# the batched form calls _vote_checked directly: its options default as the public signature says
_DEFAULTS = {k: v.default for k, v in inspect.signature(vote_keypoint_detailed).parameters.items()
             if v.kind is v.KEYWORD_ONLY}


def vote_keypoint(points: np.ndarray, radii: np.ndarray, voxel_size: float = DEFAULT_VOXEL, **options
                  ) -> tuple[np.ndarray, float]:
    """Keypoint (3,) metres and score (inlier fraction, 0..1) voted by N points (N,3) with radii (N,).

    Keyword options as vote_keypoint_detailed.
    """
    res = vote_keypoint_detailed(points, radii, voxel_size, **options)
    return res.keypoint, res.score


def vote_keypoints(points: np.ndarray, radii: np.ndarray, voxel_size: float = DEFAULT_VOXEL, **options
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Batched form for the K keypoints of one object: points (N,3), radii (N,K) -> (K,3), (K,)."""
    r = np.asarray(radii)
    if r.ndim != 2 or r.shape[0] != len(points):
        raise VotingError(f"radii must be (N,K) for {len(points)} points, got {r.shape}")
    p = _validate_points(points, voxel_size)  # once for all K columns
    opts = {**_DEFAULTS, **options}
    kps = np.empty((r.shape[1], 3))
    scores = np.empty(r.shape[1])
    for j in range(r.shape[1]):
        res = _vote_checked(p, r[:, j], voxel_size, **opts)
        kps[j], scores[j] = res.keypoint, res.score
    return kps, scores


def warm_up() -> None:
    """Compile (or load from cache) the numba kernels."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3)) * 0.02
    k = np.array([0.1, 0.0, 0.0])
    vote_keypoint(p, np.linalg.norm(p - k, axis=1))
