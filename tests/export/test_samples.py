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
        R, up = resting_rotation(rng, np.eye(3)[None], np.ones(1), elevation=(10, 85), tilt_deg=0,
                                 uniform_fraction=0)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1)
        up_cam = R @ np.array([0, 0, 1.0])  # the plane normal in the camera frame
        assert np.allclose(up, up_cam)  # the rest is on model z (no tilt): the support's normal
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


def test_missing_ranges_skip_finished_parts_in_any_order(tmp_path):
    import json

    from export.samples import missing_ranges

    c = tmp_path / "cache"
    c.mkdir()
    assert missing_ranges(c, 1200, chunk=500) == [(0, 500), (500, 500), (1000, 200)]
    (c / "cache_000500.json").write_text(json.dumps({"part": 500, "count": 500}))  # a later part finished first
    assert missing_ranges(c, 1200, chunk=500) == [(0, 500), (1000, 200)]
    (c / "cache_000000.json").write_text(json.dumps({"part": 0, "count": 300}))
    assert missing_ranges(c, 1200, chunk=500) == [(300, 200), (1000, 200)]
    assert missing_ranges(c, 400, chunk=500) == [(300, 100)]


@pytest.mark.slow
def test_parallel_rendering_gives_the_frames_of_one_process(tmp_path):
    from export.dataset import load_cache
    from export.samples import render_frames
    from export.sim.objects import duck
    from export.workdir import define_object

    caches = []
    for workers in (1, 2):
        work = tmp_path / f"w{workers}"
        define_object(work, duck())
        assert render_frames(work, 4, seed=3, poses="resting", workers=workers, chunk=2) == 4
        assert render_frames(work, 4, seed=3, poses="resting", workers=workers, chunk=2) == 0  # all there
        caches.append(load_cache(work / "cache"))
    a, b = caches
    for k in ("rgb", "depth", "depth_sensor", "mask", "R", "t"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
