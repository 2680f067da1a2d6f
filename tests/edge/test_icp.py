import numpy as np

from tests.support import synthetic as synth
from edge import geometry
from edge.icp import estimate_normals, model_surface, refine


def _scene_points():
    box = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
    _, depth, masks = synth.render([box])
    pts, _ = geometry.backproject(depth.astype(np.float32) / 1000, synth.K_DEFAULT, None)
    return box, pts


def test_normals_of_a_box_face_are_axis_aligned():
    pts = synth.box_points()
    n = estimate_normals(pts)
    face = np.isclose(pts[:, 2], synth.EXTENT[2] / 2) & (np.abs(pts[:, 0]) < 0.03) & (np.abs(pts[:, 1]) < 0.02)
    np.testing.assert_allclose(np.abs(n[face]), np.tile([0, 0, 1], (face.sum(), 1)), atol=1e-6)


def test_icp_recovers_a_perturbed_pose_and_ignores_the_background():
    box, pts = _scene_points()  # includes the whole background plane
    surf = model_surface(synth.box_points(n_side=30))
    dR = synth.rotation(0.05, -0.04, 0.03)
    R0, t0 = dR @ box.R, box.t + np.array([0.006, -0.004, 0.005])
    # keep points near the object, as the estimator's ROI does
    near = np.linalg.norm(pts - box.t, axis=1) < 0.08
    r = refine(pts[near], surf, R0, t0, max_distance=0.02, iterations=30)
    pm = synth.box_points()
    before = np.linalg.norm(geometry.transform(pm, R0, t0) - geometry.transform(pm, box.R, box.t), axis=1).mean()
    after = np.linalg.norm(geometry.transform(pm, r.R, r.t) - geometry.transform(pm, box.R, box.t), axis=1).mean()
    assert before > 0.005
    assert after < 0.0015, after
    assert np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-9)
    assert r.inlier_fraction > 0.3


def test_icp_without_pairs_returns_the_input_pose():
    surf = model_surface(synth.box_points())
    far = np.full((100, 3), 5.0)
    r = refine(far, surf, np.eye(3), np.array([0, 0, 0.5]), max_distance=0.01)
    assert not r.converged
    np.testing.assert_array_equal(r.t, [0, 0, 0.5])
