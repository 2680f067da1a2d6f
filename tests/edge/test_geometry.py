import numpy as np
import pytest

from edge.geometry import (KEYPOINT_CORNERS, backproject, bbox_keypoints, depth_to_metres, project,
                           select_keypoints, transform)
from edge.horn import absolute_orientation, quaternion_to_matrix
from edge.metrics import add
from edge.voting import vote_keypoints

K = np.array([[450.0, 0, 319.5], [0, 450.0, 239.5], [0, 0, 1]])


def test_depth_to_metres_and_scale():
    raw = np.array([[0, 1000], [5000, 65535]], dtype=np.uint16)
    assert np.allclose(depth_to_metres(raw, 1.0), [[0, 1.0], [5.0, 65.535]])
    assert np.allclose(depth_to_metres(raw, 0.1), [[0, 0.1], [0.5, 6.5535]])
    with pytest.raises(ValueError):
        depth_to_metres(raw, 0.0)


def test_backproject_inverts_projection_and_skips_invalid():
    depth = np.full((480, 640), 0.8, np.float32)
    depth[0, 0] = 0
    depth[1, 1] = np.nan
    pts, pix = backproject(depth, K)
    assert len(pts) == 480 * 640 - 2
    uv = project(pts, K)
    assert np.allclose(uv, pix, atol=1e-3)
    mask = np.zeros_like(depth, bool)
    mask[100:110, 200:205] = True
    pts_m, pix_m = backproject(depth, K, mask)
    assert len(pts_m) == 50 and pix_m[:, 0].min() == 200 and pix_m[:, 1].max() == 109
    # principal point maps onto the optical axis
    p, _ = backproject(np.full((1, 1), 2.0, np.float32), np.array([[450.0, 0, 0], [0, 450.0, 0], [0, 0, 1]]))
    assert np.allclose(p, [[0, 0, 2]])


def test_backproject_rejects_bad_shapes():
    with pytest.raises(ValueError):
        backproject(np.zeros((4, 4, 1)), K)
    with pytest.raises(ValueError):
        backproject(np.zeros((4, 4)), K, np.zeros((3, 4), bool))
    with pytest.raises(ValueError):
        backproject(np.zeros((4, 4)), np.eye(2))


def test_bbox_keypoints_scaled_twice():
    pts = np.array([[0, 0, 0], [2, 4, 6.0]])
    c = bbox_keypoints(pts)
    assert c.shape == (8, 3)
    assert np.allclose(c.min(0), [-1, -2, -3]) and np.allclose(c.max(0), [3, 6, 9])
    kp = select_keypoints(pts)
    assert np.allclose(kp, c[list(KEYPOINT_CORNERS)])
    # the 3 chosen corners are pairwise face diagonals: not collinear
    assert np.linalg.matrix_rank(kp[1:] - kp[0]) == 2


def test_full_loop_vote_three_keypoints_then_horn():
    """Exact radii from a posed object -> 3 voted keypoints -> Horn -> ADD < 1 mm."""
    rng = np.random.default_rng(0)
    # model: points on a 80 x 60 x 50 mm box surface
    half = np.array([0.04, 0.03, 0.025])
    model = rng.uniform(-1, 1, size=(6000, 3)) * half
    face, idx = rng.integers(0, 3, 6000), np.arange(6000)
    model[idx, face] = np.sign(model[idx, face]) * half[face]
    kps = select_keypoints(model)
    for _ in range(3):
        R = quaternion_to_matrix(rng.normal(size=4))
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 1.0)])
        cam = transform(model, R, t)
        # visible side only: points whose outward direction faces the camera
        normal = np.zeros_like(model)
        normal[idx, face] = np.sign(model[idx, face])
        vis = np.einsum("ij,ij->i", transform(normal, R, np.zeros(3)), cam) < 0
        pts = cam[vis][:3000].astype(np.float32)
        radii = np.linalg.norm(pts[:, None, :] - transform(kps, R, t)[None], axis=2)
        scene_kps, _ = vote_keypoints(pts, radii)
        R_est, t_est = absolute_orientation(kps, scene_kps)
        assert add(R_est, t_est, R, t, model) < 0.001


def test_rotation_vectors_turn_about_their_axis_by_their_length():
    from scipy.spatial.transform import Rotation

    from edge.geometry import rotation_vectors

    w = np.random.default_rng(3).normal(size=(50, 3))
    w[0] = 0.0
    R = rotation_vectors(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(R[0], np.eye(3))
