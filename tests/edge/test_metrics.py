import numpy as np
import pytest

from edge.horn import quaternion_to_matrix
from edge.metrics import add, add_auc, add_or_adi, adi, is_correct, keypoint_error, mspd, mssd


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_add_pure_translation_is_its_length():
    pts = np.random.default_rng(0).normal(size=(100, 3))
    I = np.eye(3)
    assert add(I, [0.003, 0.004, 0], I, [0, 0, 0], pts) == pytest.approx(0.005)


def test_add_hand_computed_rotation():
    # two points at +-1 on x, 180 deg about z swaps them: each moves by 2
    pts = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assert add(_rot_z(180), np.zeros(3), np.eye(3), np.zeros(3), pts) == pytest.approx(2.0)
    # ... but as a symmetric object they coincide
    assert adi(_rot_z(180), np.zeros(3), np.eye(3), np.zeros(3), pts) == pytest.approx(0.0, abs=1e-12)


def test_symmetric_object_adi_much_smaller_than_add():
    # a ring (rotationally symmetric about z), rotated by 40 degrees
    a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros_like(a)], 1)
    e_add = add(_rot_z(40), np.zeros(3), np.eye(3), np.zeros(3), ring)
    e_adi = adi(_rot_z(40), np.zeros(3), np.eye(3), np.zeros(3), ring)
    assert e_add == pytest.approx(2 * 0.05 * np.sin(np.deg2rad(20)), rel=1e-9)
    assert e_adi < 0.01 * e_add
    assert add_or_adi(_rot_z(40), np.zeros(3), np.eye(3), np.zeros(3), ring, symmetric=True) == e_adi


def test_is_correct_threshold():
    assert is_correct(0.0099, 0.1) and not is_correct(0.0101, 0.1)
    assert is_correct(0.019, 0.1, fraction=0.2)


def test_auc_hand_computed():
    # errors 0 and 5 cm: accuracy 1/2 on (0, 5 cm], 1 after -> AUC 0.5*0.5 + 0.5 = 0.75
    assert add_auc([0.0, 0.05]) == pytest.approx(0.75, abs=2e-3)
    assert add_auc([np.inf]) == 0.0
    assert add_auc([0.0]) == pytest.approx(1.0, abs=2e-3)


def test_keypoint_error():
    e = keypoint_error([[0, 0, 0], [1, 1, 1]], [[0, 0, 0.003], [1, 1, 1]])
    assert np.allclose(e, [0.003, 0.0])


def test_mssd_with_symmetry_and_mspd():
    pts = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0.5, 0]])
    R = _rot_z(180)
    t = np.array([0, 0, 5.0])
    assert mssd(R, t, np.eye(3), t, pts) == pytest.approx(2.0)
    assert mssd(R, t, np.eye(3), t, pts, symmetries=[(_rot_z(180), np.zeros(3))]) == pytest.approx(0.0, abs=1e-12)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    # translation 1 cm along x at 5 m is 1 px for f=500
    assert mspd(np.eye(3), t + [0.01, 0, 0], np.eye(3), t, K, pts) == pytest.approx(1.0, rel=1e-6)
    R_rand = quaternion_to_matrix([1, 0.1, 0.2, 0.3])
    assert mspd(R_rand, t, R_rand, t, K, pts) == pytest.approx(0.0, abs=1e-9)
