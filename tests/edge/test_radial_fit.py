import numpy as np
import pytest

from edge.horn import absolute_orientation
from scipy.spatial.transform import Rotation

from edge.radial_fit import TUKEY_C, _gauss_newton, _rotate_by_exp, refine_pose, residuals, robust_scale, tukey_cost



def _exp_so3(w):
    return Rotation.from_rotvec(np.asarray(w, float)).as_matrix()


def _reference_gauss_newton(Rc, c, arm, p, r, j, iterations, max_step):
    """The kernel's loop written with whole-array numpy (the (N,6) Jacobian built explicitly)."""
    it = 0
    for it in range(1, iterations + 1):
        ra = arm @ Rc.T
        d = p - (ra + c)[j]
        n = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        e = n - r
        s = robust_scale(e)
        u = e / (TUKEY_C * s)
        w = np.where(np.abs(u) < 1.0, (1.0 - u ** 2) ** 2, 0.0)
        if w.sum() < 6:
            break
        g = -d / n[:, None]
        J = np.concatenate([np.cross(ra[j], g), g], axis=1)
        Jw = J * w[:, None]
        step = -np.linalg.solve(Jw.T @ J + 1e-12 * np.eye(6), Jw.T @ e)
        move = np.linalg.norm(step[3:]) + np.linalg.norm(step[:3]) * float(np.linalg.norm(arm, axis=1).max())
        if move > max_step:
            step *= max_step / move
        Rc = _exp_so3(step[:3]) @ Rc
        c = c + step[3:]
        if move < 1e-7:
            break
    return Rc, c, it


KPS = np.array([[-0.03, 0.02, -0.01], [0.015, 0.06, -0.01], [0.015, 0.02, 0.016]])


def _scene(seed=0, n=600, noise=0.0, outliers=0.0):
    rng = np.random.default_rng(seed)
    R = _exp_so3(rng.normal(size=3))
    t = np.array([0.05, -0.02, 0.8])
    # visible cap of a 40 mm sphere around the model origin, facing the camera
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])
    pts = t + 0.04 * d
    idx = np.repeat(np.arange(3), n // 3)
    p = pts[np.resize(np.arange(n), len(idx))]
    r = np.linalg.norm(p - (KPS @ R.T + t)[idx], axis=1)
    r = r + rng.normal(0, noise, len(r))
    bad = rng.random(len(r)) < outliers
    r[bad] += rng.uniform(-0.04, 0.04, bad.sum())
    return R, t, p, r, idx


def _perturb(R, t, deg=4.0, mm=8.0, seed=1):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    return _exp_so3(np.radians(deg) * w / np.linalg.norm(w)) @ R, t + rng.normal(size=3) * mm / 1000 / np.sqrt(3)


def _rot_err_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def test_exact_radii_recover_the_pose_from_a_perturbed_start():
    R, t, p, r, idx = _scene()
    R0, t0 = _perturb(R, t)
    f = refine_pose(R0, t0, KPS, p, r, idx, iterations=30)
    assert f.applied and f.cost_after < f.cost_before
    assert _rot_err_deg(f.R, R) < 0.05 and np.linalg.norm(f.t - t) < 1e-4
    assert np.allclose(f.R @ f.R.T, np.eye(3), atol=1e-9) and np.linalg.det(f.R) == pytest.approx(1.0)


def test_noise_and_outliers_still_land_near_the_pose():
    R, t, p, r, idx = _scene(seed=3, noise=0.002, outliers=0.3)
    R0, t0 = _perturb(R, t, deg=3, mm=6, seed=4)
    f = refine_pose(R0, t0, KPS, p, r, idx, iterations=30)
    kp_err = np.linalg.norm((KPS @ f.R.T + f.t) - (KPS @ R.T + t), axis=1).max()
    kp_err0 = np.linalg.norm((KPS @ R0.T + t0) - (KPS @ R.T + t), axis=1).max()
    assert f.applied and kp_err < 1.5e-3 < kp_err0


def test_keypoints_may_have_their_own_point_sets():
    R, t, p, r, idx = _scene(seed=5)
    keep = ~((idx == 2) & (np.arange(len(idx)) % 2 == 0))  # keypoint 2 sees half the points
    R0, t0 = _perturb(R, t, seed=6)
    f = refine_pose(R0, t0, KPS, p[keep], r[keep], idx[keep], iterations=30)
    assert f.applied and _rot_err_deg(f.R, R) < 0.05


def test_a_pose_that_already_fits_is_kept_and_bad_input_is_refused():
    R, t, p, r, idx = _scene(seed=7)
    f = refine_pose(R, t, KPS, p[:5], r[:5], idx[:5])  # too few votes
    assert not f.applied and np.array_equal(f.R, R)
    with pytest.raises(ValueError, match="same length"):
        refine_pose(R, t, KPS, p, r[:-1], idx)
    with pytest.raises(ValueError, match="index"):
        refine_pose(R, t, KPS, p, r, idx + 3)
    nan = r.copy()
    nan[::2] = np.nan  # NaN radii are dropped, the rest still fit
    assert np.isfinite(refine_pose(*_perturb(R, t), KPS, p, nan, idx).cost_after)


def test_residuals_and_cost():
    R, t, p, r, idx = _scene(seed=8)
    assert np.abs(residuals(R, t, KPS, p, r, idx)).max() < 1e-12
    e = np.array([0.0, 0.001, -0.001, 1.0])
    s = robust_scale(e)
    assert s == pytest.approx(1.4826 * 0.001)
    # the outlier costs the constant c^2 s^2 / 6, no more
    assert tukey_cost(e, s) == pytest.approx(tukey_cost(e[:3], s) + (4.685 * s) ** 2 / 6)


def test_horn_then_fit_beats_horn_alone_on_noisy_keypoints():
    R, t, p, r, idx = _scene(seed=9, noise=0.001)
    rng = np.random.default_rng(10)
    noisy = KPS @ R.T + t + rng.normal(0, 0.004, (3, 3))  # voted keypoints with 4 mm errors
    Rh, th = absolute_orientation(KPS, noisy)
    f = refine_pose(Rh, th, KPS, p, r, idx, iterations=30)
    assert _rot_err_deg(f.R, R) < _rot_err_deg(Rh, R)


@pytest.mark.parametrize("seed", [0, 3])
def test_kernel_matches_the_whole_array_loop(seed):
    R, t, p, r, idx = _scene(seed=seed, noise=0.002, outliers=0.2)
    R0, t0 = _perturb(R, t, seed=seed + 7)
    kbar = KPS.mean(0)
    arm = KPS - kbar
    for iters in (1, 3, 15):
        Rk, ck, itk = _gauss_newton(R0.copy(), R0 @ kbar + t0, arm, p, r, idx.astype(np.int64), iters, 0.02,
                                    float(np.linalg.norm(arm, axis=1).max()))
        Rr, cr, itr = _reference_gauss_newton(R0.copy(), R0 @ kbar + t0, arm, p, r, idx, iters, 0.02)
        assert itk == itr
        np.testing.assert_allclose(Rk, Rr, atol=1e-9)
        np.testing.assert_allclose(ck, cr, atol=1e-9)


def test_rotate_by_exp_is_rodrigues():
    rng = np.random.default_rng(5)
    R = _exp_so3(rng.normal(size=3))
    for w in (np.array([0.3, -1.2, 0.5]), np.array([1e-14, 0.0, -2e-14]), np.array([0.0, 0.0, np.pi])):
        np.testing.assert_allclose(_rotate_by_exp(*w, R), _exp_so3(w) @ R, atol=1e-12)
