import numpy as np
import pytest

pytest.importorskip("trimesh", reason="trimesh is not installed")

from export.samples import resting_rotation, stable_poses  # noqa: E402


class _Box:
    def __init__(self):
        import trimesh

        m = trimesh.creation.box(extents=(0.1, 0.06, 0.02))
        self.vertices, self.faces = np.asarray(m.vertices), np.asarray(m.faces)


def test_stable_poses_of_a_flat_box_rest_on_its_large_faces():
    R, p = stable_poses(_Box())
    assert np.isclose(p.sum(), 1) and np.allclose([np.linalg.det(r) for r in R], 1)
    up_model = R[np.argmax(p)].T @ np.array([0, 0, 1.0])  # the model axis pointing up in the likeliest rest
    assert abs(abs(up_model[2]) - 1) < 1e-6  # lying on a 0.1 x 0.06 face: model z up or down


def test_resting_rotation_sees_the_support_plane_from_above():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = resting_rotation(rng, np.eye(3)[None], np.ones(1), elevation=(10, 85), tilt_deg=0, uniform_fraction=0)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1)
        up_cam = R @ np.array([0, 0, 1.0])  # the plane normal in the camera frame
        # facing the camera: -sin(elevation) along the optical axis
        assert -np.sin(np.deg2rad(85)) - 1e-9 <= up_cam[2] <= -np.sin(np.deg2rad(10)) + 1e-9


def test_mirror_planes_and_keypoints_on_them():
    from export.workdir import mirror_plane_keypoints, mirror_planes

    box = _Box().vertices
    assert mirror_planes(box) == [0, 1, 2]
    wedge = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.05, 0], [0, 0, 0.02], [0.1, 0, 0.02], [0, 0.05, 0.02]], float)
    assert 0 not in mirror_planes(wedge) and 1 not in mirror_planes(wedge) and 2 in mirror_planes(wedge)
    k = mirror_plane_keypoints(wedge, np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 10]]), 2)
    assert np.allclose(k[:, 2], 0.01) and np.allclose(k[:, :2], [[1, 2], [4, 5], [7, 8]])
