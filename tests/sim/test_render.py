"""Rendered masks and depth agree with the GT pose and K."""
import cv2
import numpy as np

from export.sim.camera import project
from export.sim.render import Renderer
from export.sim.training import random_rotation

from .helpers import iou, projected_silhouette

W, H = 160, 120


def test_model_points_project_onto_mask_and_silhouette_iou(duck_obj, small_K):
    rng = np.random.default_rng(3)
    with Renderer(W, H, small_K) as r:
        body = r.add(duck_obj)
        for _ in range(5):
            R = random_rotation(rng)
            t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(0.3, 0.6)])
            r.set_pose(body, R, t)
            res = r.render(np.eye(3), np.zeros(3))
            mask = res.seg == body
            uv = np.round(project(duck_obj.vertices @ R.T + t, small_K)).astype(int)
            near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert near[uv[:, 1], uv[:, 0]].all()  # every vertex within 1 px of the mask
            assert mask[uv[:, 1], uv[:, 0]].mean() > 0.8
            sil = projected_silhouette(duck_obj.vertices, duck_obj.faces, R, t, small_K, (H, W))
            assert iou(sil, mask) > 0.99  # exact rasterisation: measured 1.0
            # depth on the mask lies within the model's depth range at this pose
            z = (duck_obj.vertices @ R.T + t)[:, 2]
            assert res.depth[mask].min() >= z.min() - 1e-3 and res.depth[mask].max() <= z.max() + 1e-3
            assert (res.depth[~mask] == 0).all()


def test_dynamic_body_pose_is_the_model_frame(duck_obj, small_K):
    """Physics bodies keep their centre of mass off the model origin; poses still refer to the model frame."""
    R = random_rotation(np.random.default_rng(0))
    t = np.array([0.01, -0.01, 0.45])
    with Renderer(W, H, small_K) as r:
        b = r.add(duck_obj, R, t, mass=0.1)
        R2, t2 = r.get_pose(b)
        np.testing.assert_allclose(R2, R, atol=1e-6)
        np.testing.assert_allclose(t2, t, atol=1e-6)
        mask = r.render(np.eye(3), np.zeros(3)).seg == b
        sil = projected_silhouette(duck_obj.vertices, duck_obj.faces, R, t, small_K, (H, W))
        assert iou(sil, mask) > 0.99


def test_silhouette_window_matches_full_render(duck_obj, small_K):
    R = random_rotation(np.random.default_rng(1))
    t = np.array([0.02, 0.01, 0.5])
    with Renderer(W, H, small_K) as r:
        b = r.add(duck_obj, R, t)
        full = r.render(np.eye(3), np.zeros(3))
        m, d = r.silhouette(b, np.eye(3), np.zeros(3), duck_obj.vertices @ R.T + t)
        np.testing.assert_array_equal(m, full.seg == b)
        np.testing.assert_allclose(d, np.where(m, full.depth, 0), atol=1e-6)


def test_occluder_hides_part_of_the_object(duck_obj, small_K):
    from export.sim.objects import MeshObject

    plate = MeshObject("plate", 0, np.array([[-0.01, -0.2, 0], [0.2, -0.2, 0], [0.2, 0.2, 0], [-0.01, 0.2, 0]],
                                            np.float32), np.array([[0, 2, 1], [0, 3, 2]], np.int32))
    R = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # duck seen from its side
    with Renderer(W, H, small_K) as r:
        b = r.add(duck_obj, R, [0, 0.04, 0.5])
        r.add(plate, np.eye(3), [0, 0, 0.3])
        res = r.render(np.eye(3), np.zeros(3))
    vis = res.seg == b
    sil = projected_silhouette(duck_obj.vertices, duck_obj.faces, R, np.array([0, 0.04, 0.5]), small_K, (H, W))
    frac = vis.sum() / sil.sum()
    assert 0.2 < frac < 0.8
    assert not (vis & ~sil).any()
