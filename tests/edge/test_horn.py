import numpy as np
import pytest

from edge.horn import DegenerateError, absolute_orientation, quaternion_to_matrix


def random_rotation(rng):
    return quaternion_to_matrix(rng.normal(size=4))


def test_exact_on_noise_free_correspondences():
    rng = np.random.default_rng(0)
    for n in (3, 4, 50):
        R, t = random_rotation(rng), rng.normal(size=3)
        m = rng.normal(size=(n, 3)) * 0.1
        R_est, t_est = absolute_orientation(m, m @ R.T + t)
        assert np.allclose(R_est, R, atol=1e-10) and np.allclose(t_est, t, atol=1e-10)
        assert np.isclose(np.linalg.det(R_est), 1.0)


def test_rotation_near_180_degrees():
    R = np.diag([1.0, -1.0, -1.0])  # 180 deg about x
    m = np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.05, 0.05, 0]])
    R_est, t_est = absolute_orientation(m, m @ R.T)
    assert np.allclose(R_est, R, atol=1e-10) and np.allclose(t_est, 0, atol=1e-12)


def test_proper_rotation_for_reflected_scene():
    """A mirrored scene has no exact rigid fit; the result is still a rotation (det +1)."""
    m = np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0, 0, 0]])
    s = m * [1, 1, -1]
    R, _ = absolute_orientation(m, s)
    assert np.isclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.T, np.eye(3))


def test_weights_ignore_outlier():
    rng = np.random.default_rng(1)
    R, t = random_rotation(rng), rng.normal(size=3)
    m = rng.normal(size=(5, 3))
    s = m @ R.T + t
    s[4] += 10.0
    R_est, t_est = absolute_orientation(m, s, weights=[1, 1, 1, 1, 0])
    assert np.allclose(R_est, R, atol=1e-9) and np.allclose(t_est, t, atol=1e-9)


@pytest.mark.parametrize("m", [
    np.zeros((2, 3)),
    np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]),  # collinear
    np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.0]]),  # coincident
])
def test_degenerate_input_raises(m):
    with pytest.raises(DegenerateError):
        absolute_orientation(m, m + 1.0)


def test_mismatched_shapes_raise():
    with pytest.raises(DegenerateError, match="matching"):
        absolute_orientation(np.zeros((3, 3)), np.zeros((4, 3)))
