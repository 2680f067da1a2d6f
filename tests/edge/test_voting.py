import numpy as np
import pytest

from edge.voting import VotingError, vote_keypoint, vote_keypoint_detailed, vote_keypoints

from edge.bench import visible_cap as _cap


def visible_cap(n, object_radius, keypoint_distance, rng):
    """Cap points of an object at 0.8 m and a keypoint keypoint_distance from its centre."""
    u = rng.normal(size=3)
    return _cap(n, object_radius, rng), np.array([0.0, 0.0, 0.8]) + keypoint_distance * u / np.linalg.norm(u)

# (object radius, keypoint distance, points): covers 30-150 mm objects,
# 50-300 mm keypoint distances, 500-10000 points
GEOMETRIES = [
    (0.03, 0.05, 500),
    (0.05, 0.10, 1000),
    (0.06, 0.25, 3000),
    (0.10, 0.20, 2000),
    (0.15, 0.30, 10000),
    (0.15, 0.16, 3000),
]


def _radii(points, keypoint):
    return np.linalg.norm(points - keypoint, axis=1)


@pytest.mark.parametrize("obj_r,kp_d,n", GEOMETRIES)
def test_exact_radii_sub_voxel(obj_r, kp_d, n):
    rng = np.random.default_rng(n + int(kp_d * 1000))
    for _ in range(3):
        p, k = visible_cap(n, obj_r, kp_d, rng)
        est, score = vote_keypoint(p, _radii(p, k), voxel_size=0.005)
        assert np.linalg.norm(est - k) < 0.0003
        assert score > 0.95


@pytest.mark.parametrize("obj_r,kp_d,n", GEOMETRIES)
def test_gaussian_radius_noise(obj_r, kp_d, n):
    rng = np.random.default_rng(7 + n)
    p, k = visible_cap(n, obj_r, kp_d, rng)
    r = _radii(p, k) + rng.normal(scale=0.002, size=n)
    est, _ = vote_keypoint(p, r)
    assert np.linalg.norm(est - k) < 0.001


@pytest.mark.parametrize("obj_r,kp_d,n", GEOMETRIES)
def test_outlier_radii(obj_r, kp_d, n):
    rng = np.random.default_rng(11 + n)
    p, k = visible_cap(n, obj_r, kp_d, rng)
    r = _radii(p, k)
    bad = rng.random(n) < 0.3
    r[bad] = rng.uniform(0.01, 1.5 * r.max(), bad.sum())
    est, score = vote_keypoint(p, r)
    assert np.linalg.norm(est - k) < 0.002
    assert 0.5 < score < 0.85  # about 70% of the spheres agree


def test_full_method_matches_coarse_to_fine():
    rng = np.random.default_rng(3)
    p, k = visible_cap(800, 0.05, 0.1, rng)
    r = _radii(p, k) + rng.normal(scale=0.001, size=len(p))
    a = vote_keypoint_detailed(p, r, method="full")
    b = vote_keypoint_detailed(p, r, method="coarse_to_fine")
    assert np.linalg.norm(a.keypoint - k) < 0.001
    assert np.linalg.norm(a.keypoint - b.keypoint) < 0.0005
    assert a.peak_votes > 0.5 * len(p)  # most shells pass through the peak voxel


def test_unrefined_peak_within_a_voxel():
    rng = np.random.default_rng(4)
    p, k = visible_cap(2000, 0.06, 0.15, rng)
    res = vote_keypoint_detailed(p, _radii(p, k), refine=False)
    assert np.abs(res.keypoint - k).max() < 0.005  # argmax + parabola, no least squares


def test_single_shell_votes_one_voxel_thick():
    """One sphere in the full grid casts about 4 pi r^2 / v^2 votes, none off the shell."""
    from edge.voting import _grid, _vote

    p = np.array([[0.0012, -0.0031, 0.5004]])
    r = np.array([0.0737])
    v = 0.005
    origin, shape = _grid(p, r[0], v, 1 << 26)
    acc = _vote(p, r, origin, v, shape)
    assert acc.max() == 1
    expected = 4 * np.pi * (r[0] / v) ** 2
    assert abs(acc.sum() / expected - 1) < 0.05
    k, j, i = np.nonzero(acc)
    centres = origin + (np.stack([i, j, k], 1) + 0.5) * v
    d = np.linalg.norm(centres - p[0], axis=1)
    assert np.all(np.abs(d - r[0]) <= v / 2 + 1e-12)


def test_batched_keypoints():
    rng = np.random.default_rng(5)
    p, _ = visible_cap(1500, 0.05, 0.1, rng)
    kps = np.array([[0.1, 0.0, 0.8], [-0.05, 0.08, 0.75], [0.0, -0.1, 0.9]])
    radii = np.stack([_radii(p, k) for k in kps], axis=1)
    est, scores = vote_keypoints(p, radii)
    assert est.shape == (3, 3) and scores.shape == (3,)
    assert np.linalg.norm(est - kps, axis=1).max() < 0.0003


def test_thread_count_does_not_change_result():
    import numba

    rng = np.random.default_rng(6)
    p, k = visible_cap(1000, 0.05, 0.12, rng)
    r = _radii(p, k) + rng.normal(scale=0.002, size=len(p))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = vote_keypoint_detailed(p, r, method="full")
        numba.set_num_threads(before)
        b = vote_keypoint_detailed(p, r, method="full")
    finally:
        numba.set_num_threads(before)
    assert a.peak_votes == b.peak_votes
    assert np.array_equal(a.keypoint, b.keypoint)


def test_memory_cap_refuses_room_sized_input():
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, size=(500, 3)) + [0, 0, 4]  # a bad mask spread over the room
    r = rng.uniform(0.05, 0.3, size=500)
    with pytest.raises(VotingError, match="cap"):
        vote_keypoint(p, r, method="full")
    with pytest.raises(VotingError, match="cap"):
        vote_keypoint(p, r, max_bytes=1 << 20)


@pytest.mark.parametrize("points,radii,msg", [
    (np.zeros((0, 3)), np.zeros(0), "at least 3"),
    (np.zeros((5, 2)), np.ones(5), r"\(N,3\)"),
    (np.zeros((5, 3)), np.ones(4), "matching"),
    (np.full((5, 3), np.nan), np.ones(5), "NaN"),
    (np.zeros((5, 3)), -np.ones(5), "positive radius"),
])
def test_bad_input_is_refused(points, radii, msg):
    with pytest.raises(VotingError, match=msg):
        vote_keypoint(points, radii)


def test_subvoxel_finds_a_parabola_peak_between_voxels():
    """Counts sampled from a parabola peaking 0.3 voxel past the x centre, 0.2 before the y one:
    the sub-voxel peak is there (exact for a parabola), and on the voxel centre along z (flat)."""
    from edge.voting import _subvoxel

    z, y, x = np.meshgrid(*[np.arange(3) - 1] * 3, indexing="ij")
    acc = np.round(1e6 - 1e5 * ((x - 0.3) ** 2 + (y + 0.2) ** 2 + z ** 2)).astype(np.int32)
    origin, v = np.array([0.1, 0.2, 0.3]), 0.005
    c = _subvoxel(acc, 1, 1, 1, origin, v)
    np.testing.assert_allclose(c, origin + (np.array([1.5, 1.5, 1.5]) + [0.3, -0.2, 0.0]) * v, atol=0.01 * v)


def test_argmax3_is_numpys_first_largest():
    from edge.voting import _argmax3

    rng = np.random.default_rng(2)
    for _ in range(20):
        acc = rng.integers(0, 4, size=(4, 5, 6)).astype(np.int32)  # many ties
        val, k, j, i = _argmax3(acc)
        assert (k, j, i) == np.unravel_index(int(np.argmax(acc)), acc.shape) and val == acc.max()
