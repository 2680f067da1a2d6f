"""firmware_bridge.transform: quaternions, pose_from_rt, the camera-to-base target frame."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from firmware_bridge import protocol as P
from firmware_bridge.transform import (CameraToBase, TransformError, check_rotation, matrix_from_quat,
                                       pose_from_rt, quat_from_matrix, quat_multiply)


def random_rotations(n, seed=0):
    return Rotation.random(n, random_state=seed).as_matrix()


def axis_angle(axis, deg):
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()


def same_rotation(qa, qb, atol=1e-12):
    return min(np.max(np.abs(qa - qb)), np.max(np.abs(qa + qb))) <= atol


def test_quat_from_matrix_matches_scipy_on_random_rotations():
    for R in random_rotations(200):
        q = quat_from_matrix(R)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        assert same_rotation(q, np.array([w, x, y, z]), 1e-12)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
        assert np.allclose(matrix_from_quat(q), R, atol=1e-12)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -2, 3), (-0.3, 0.1, 0.9)])
@pytest.mark.parametrize("deg", [180.0, 179.9999, 179.0, 90.0, 1e-6, 0.0])
def test_quat_from_matrix_near_180_degrees(axis, deg):
    R = axis_angle(axis, deg)
    q = quat_from_matrix(R)
    assert np.allclose(matrix_from_quat(q), R, atol=1e-12)
    half = np.radians(deg) / 2
    assert abs(q[0] - np.cos(half)) < 1e-9  # w = cos(angle / 2)
    if deg > 1:
        assert np.allclose(np.abs(q[1:]) / np.linalg.norm(q[1:]), np.abs(axis) / np.linalg.norm(axis), atol=1e-9)


def test_quat_from_matrix_tolerates_rounded_input():
    R = np.round(axis_angle((1, 2, 3), 179.99), 6)  # as a file with 6 decimals would hold it
    q = quat_from_matrix(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-15
    assert np.allclose(matrix_from_quat(q), R, atol=1e-5)


def test_quat_multiply_composes_rotations():
    Ra, Rb = random_rotations(2, seed=3)
    q = quat_multiply(quat_from_matrix(Ra), quat_from_matrix(Rb))
    assert np.allclose(matrix_from_quat(q), Ra @ Rb, atol=1e-12)


def test_pose_from_rt_fields_and_wire_validity():
    R = axis_angle((0, 1, 1), 180.0)
    p = pose_from_rt(4, R, [0.1, -0.2, 0.7], P.Status.LOW_CONFIDENCE, 0.42, 17, 123456789, 25000)
    assert (p.obj_id, p.status, p.confidence, p.frame_seq, p.capture_ts_us, p.latency_us) == \
        (4, P.Status.LOW_CONFIDENCE, 0.42, 17, 123456789, 25000)
    assert p.t == (0.1, -0.2, 0.7)
    assert np.allclose(matrix_from_quat(p.q), R, atol=1e-12)
    d = P.decode(P.encode(p))  # float32 on the wire still a valid unit quaternion
    assert np.allclose(matrix_from_quat(d.q), R, atol=1e-6)


@pytest.mark.parametrize("R, why", [
    (np.diag([1.0, 1.0, -1.0]), "det"),
    (np.eye(3) * 1.01, "orthonormal"),
    (np.full((3, 3), np.nan), "non-finite"),
    (np.eye(4), "3x3"),
])
def test_pose_from_rt_refuses_bad_rotations(R, why):
    with pytest.raises(TransformError, match=why):
        pose_from_rt(1, R, [0, 0, 1])


def test_pose_from_rt_refuses_bad_translation():
    with pytest.raises(TransformError, match="t must be"):
        pose_from_rt(1, np.eye(3), [0, np.inf, 1])
    with pytest.raises(TransformError, match="t must be"):
        pose_from_rt(1, np.eye(3), [0, 1])


def test_check_rotation_accepts_small_rounding():
    R = np.round(random_rotations(1, seed=5)[0], 6)
    assert check_rotation(R).shape == (3, 3)


def make_T(seed=1):
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, seed=seed)[0]
    T[:3, 3] = [0.4, -0.1, 0.8]
    return T


def test_camera_to_base_apply_equals_matrix_product():
    T = make_T()
    c2b = CameraToBase(T)
    R_cam = axis_angle((1, 0, 1), 120)
    pose = pose_from_rt(2, R_cam, [0.05, 0.02, 0.6], frame_seq=9)
    out = c2b.apply(pose)
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 0.05
    # points in the base frame: T @ (R x + t)
    want = (T[:3, :3] @ (R_cam @ pts.T + np.array(pose.t)[:, None]) + T[:3, 3:4]).T
    got = (matrix_from_quat(out.q) @ pts.T + np.array(out.t)[:, None]).T
    assert np.allclose(got, want, atol=1e-12)
    assert out.frame_seq == 9 and out.obj_id == 2 and out.q[0] >= 0


@pytest.mark.parametrize("mutate, why", [
    (lambda T: T[:3], "4x4"),
    (lambda T: np.where(np.eye(4, dtype=bool), np.nan, T), "non-finite"),
    (lambda T: T + np.array([[0, 0, 0, 0]] * 3 + [[0.1, 0, 0, 0]]), "last row"),
    (lambda T: T @ np.diag([1, 1, -1, 1]), "det"),
    (lambda T: T @ np.diag([1.01, 1, 1, 1]), "orthonormal"),
])
def test_camera_to_base_validated_on_load(mutate, why, tmp_path):
    bad = mutate(make_T())
    with pytest.raises(TransformError, match=why):
        CameraToBase(bad)
    path = tmp_path / "hand_eye.json"
    path.write_text(json.dumps({"camera_to_base": np.asarray(bad).tolist()}))
    with pytest.raises(TransformError, match="hand_eye.json"):
        CameraToBase.load(path)


def test_camera_to_base_load_formats(tmp_path):
    T = make_T(seed=7)
    (tmp_path / "a.json").write_text(json.dumps(np.round(T, 7).tolist()))
    (tmp_path / "b.json").write_text(json.dumps({"camera_to_base": T.tolist()}))
    np.save(tmp_path / "c.npy", T)
    for name in ("a.json", "b.json", "c.npy"):
        c2b = CameraToBase.load(tmp_path / name)
        assert np.allclose(c2b.matrix(), T, atol=1e-6)
        assert np.allclose(c2b.R.T @ c2b.R, np.eye(3), atol=1e-14)  # re-orthonormalised
    (tmp_path / "d.json").write_text("{not json")
    with pytest.raises(TransformError, match="cannot read"):
        CameraToBase.load(tmp_path / "d.json")
    with pytest.raises(TransformError, match="cannot read"):
        CameraToBase.load(tmp_path / "missing.json")
    (tmp_path / "e.json").write_text(json.dumps({"camera_to_base": [["a"] * 4] * 4}))
    with pytest.raises(TransformError, match="e.json"):
        CameraToBase.load(tmp_path / "e.json")
