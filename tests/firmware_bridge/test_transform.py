"""firmware_bridge.transform: quaternions, pose_from_rt, message_from_result, the camera-to-base target frame."""
import json
import os
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from firmware_bridge import protocol as P
from firmware_bridge.transform import (MAX_FILE_BYTES, CameraToBase, TransformError, check_rotation,
                                       matrix_from_quat, message_from_result, pose_from_rt, quat_from_matrix,
                                       quat_multiply)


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
    assert p.frame is P.TargetFrame.CAMERA and d.frame is P.TargetFrame.CAMERA  # R, t are model-to-camera
    b = pose_from_rt(4, R, [0.1, -0.2, 0.7], frame=P.TargetFrame.BASE)
    assert P.decode(P.encode(b)).frame is P.TargetFrame.BASE
    with pytest.raises(ValueError):
        pose_from_rt(4, R, [0.1, -0.2, 0.7], frame=7)
    assert p.instance == 0 and pose_from_rt(4, R, [0.1, -0.2, 0.7], instance=2).instance == 2
    with pytest.raises(ValueError, match=r"instance=255 is outside"):
        P.encode(pose_from_rt(4, R, [0.1, -0.2, 0.7], instance=255))


def result(status="ok", **kw):
    """An estimator result as edge.estimator.PoseResult has it (no instance attribute unless given)."""
    has = status in ("ok", "low_confidence")
    r = SimpleNamespace(obj_id=5, status=status, confidence=kw.pop("confidence", 0.8),
                        R=axis_angle((0, 0, 1), 30.0) if has else None, t=np.array([0.1, 0.2, 0.6]) if has else None,
                        has_pose=has, **kw)
    return r


def test_message_from_result_takes_the_instance_when_the_result_has_one():
    before = message_from_result(result(), frame_seq=9, capture_ts_us=100, latency_us=20)  # no .instance yet
    assert isinstance(before, P.Pose) and before.instance == 0
    assert (before.obj_id, before.status, before.frame_seq, before.capture_ts_us, before.latency_us) == \
        (5, P.Status.OK, 9, 100, 20)
    assert np.allclose(matrix_from_quat(before.q), axis_angle((0, 0, 1), 30.0), atol=1e-12)
    several = [message_from_result(result(instance=i), frame_seq=9) for i in range(3)]
    assert [m.instance for m in several] == [0, 1, 2]
    assert [P.decode(P.encode(m)).instance for m in several] == [0, 1, 2]
    assert message_from_result(result(instance=np.uint8(4))).instance == 4  # a numpy int from the estimator
    low = message_from_result(result("low_confidence", confidence=1.5, instance=1))
    assert low.status is P.Status.LOW_CONFIDENCE and low.confidence == 1.0  # clipped to the wire's [0, 1]


def test_message_from_result_without_a_pose_is_a_status_of_that_instance():
    m = message_from_result(result("error", instance=3), frame_seq=9, capture_ts_us=100)
    assert m == P.ObjectStatus(5, P.Status.ERROR, 0.0, 9, 100, instance=3)
    nf = message_from_result(result("not_found"))
    assert isinstance(nf, P.ObjectStatus) and nf.status is P.Status.NOT_FOUND and nf.instance == 0
    assert message_from_result(result(P.Status.NOT_FOUND)).status is P.Status.NOT_FOUND
    with pytest.raises(ValueError, match=r"instance=255 is outside"):
        P.encode(message_from_result(result("error", instance=255)))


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
    assert pose.frame is P.TargetFrame.CAMERA and out.frame is P.TargetFrame.BASE
    assert P.decode(P.encode(out)).frame is P.TargetFrame.BASE  # the wire says so (protocol v2)
    assert c2b.apply(pose_from_rt(2, R_cam, [0.05, 0.02, 0.6], instance=4)).instance == 4  # kept (protocol v3)


def test_camera_to_base_is_not_applied_twice():
    c2b = CameraToBase(make_T())
    once = c2b.apply(pose_from_rt(2, np.eye(3), [0.0, 0.0, 0.6]))
    with pytest.raises(TransformError, match="frame BASE, not CAMERA"):
        c2b.apply(once)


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


def one_line_error(path, match):
    """CameraToBase.load(path) refuses with a one-line TransformError naming the file."""
    with pytest.raises(TransformError, match=match) as e:
        CameraToBase.load(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("t", [[1e39, 0.0, 0.0], [0.0, 0.0, 100.001], [400.0, -100.0, 800.0]])  # the last: mm
def test_camera_to_base_refuses_an_implausible_translation(t, tmp_path):
    T = make_T()
    T[:3, 3] = t
    with pytest.raises(TransformError, match=r"translation .* beyond 100 m"):
        CameraToBase(T)
    (tmp_path / "far.json").write_text(json.dumps(T.tolist()))
    np.save(tmp_path / "far.npy", T)
    for name in ("far.json", "far.npy"):
        assert "camera_to_base translation" in one_line_error(tmp_path / name, "beyond 100 m")


def test_camera_to_base_accepts_a_far_but_plausible_translation():
    T = make_T()
    T[:3, 3] = [0.0, 60.0, 79.0]  # |t| = 99.2 m: a camera across a hall; POSEs still encode
    c2b = CameraToBase(T)
    P.encode(c2b.apply(pose_from_rt(1, np.eye(3), [0.1, 0.2, 0.3])))


def test_camera_to_base_non_finite_entry_is_named(tmp_path):
    T = make_T()
    T[1, 3] = np.inf
    with pytest.raises(TransformError, match=r"non-finite entries: \[1\]\[3\] = inf"):
        CameraToBase(T)
    (tmp_path / "inf.json").write_text(json.dumps(T.tolist()))  # json writes Infinity
    one_line_error(tmp_path / "inf.json", r"\[1\]\[3\] = inf")


@pytest.mark.parametrize("name, text, match", [
    ("deep.json", "[" * 100_000, "nested too deeply"),
    ("deep_dict.json", '{"camera_to_base": ' + "[" * 100_000, "nested too deeply"),
    ("bigint.json", json.dumps([[10**400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "4x4 of numbers"),
    ("nokey.json", json.dumps({"T": np.eye(4).tolist()}), 'no "camera_to_base" key'),
    ("text.json", json.dumps("eye(4)"), "4x4"),
    ("binary.json", b"\xff\xfe\x00garbage", "cannot read"),
])
def test_camera_to_base_bad_files_are_one_line_errors(name, text, match, tmp_path):
    path = tmp_path / name
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    one_line_error(path, match)


def test_camera_to_base_npy_with_objects_is_not_unpickled(tmp_path):
    np.save(tmp_path / "pickled.npy", np.array([{"camera_to_base": 1}], dtype=object), allow_pickle=True)
    one_line_error(tmp_path / "pickled.npy", "allow_pickle=False")


def test_camera_to_base_huge_file_is_refused_unread(tmp_path):
    path = tmp_path / "huge.json"
    with open(path, "wb") as f:
        f.write(json.dumps(np.eye(4).tolist()).encode())
        f.truncate(2 * MAX_FILE_BYTES)  # valid JSON then NUL bytes; sparse, so cheap
    one_line_error(path, f"larger than {MAX_FILE_BYTES} bytes")


def test_camera_to_base_refuses_what_is_not_a_regular_file_without_blocking(tmp_path):
    fifo = tmp_path / "hand_eye.json"
    os.mkfifo(fifo)  # opening a FIFO for reading blocks until a writer comes
    result = []
    th = threading.Thread(target=lambda: result.append(pytest.raises(TransformError, CameraToBase.load, fifo)),
                          daemon=True)
    th.start()
    th.join(10)
    assert not th.is_alive(), "CameraToBase.load blocked on a FIFO"
    assert "not a regular file" in str(result[0].value)
    one_line_error(tmp_path, "not a regular file")  # a directory
    one_line_error("/dev/null", "not a regular file")  # a device
