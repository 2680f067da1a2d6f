"""Pinhole K <-> pybullet projection: depth and pixel positions match K exactly."""
import numpy as np
import pytest

from export.sim.camera import (LINEMOD_K, OAK_D_K, default_K, gl_projection, gl_view, linearize_depth, look_at,
                               project, scale_K)
from export.sim.objects import MeshObject
from export.sim.render import Renderer

W, H = 160, 120


def _quad(half: float) -> MeshObject:
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], np.float32)
    return MeshObject("quad", 0, v, np.array([[0, 1, 2], [0, 2, 3]], np.int32))


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix()


@pytest.mark.parametrize("K", [default_K(W, H), scale_K(LINEMOD_K, W / 640, H / 480)])
def test_plane_renders_to_analytic_depth(K):
    """A plane n.x = d (camera frame) renders to Z = d / (n . K^-1 [u v 1]) within 0.5 mm."""
    with Renderer(W, H, K) as r:
        body = r.add(_quad(5.0))
        for Z, tilt in ((0.4, 0.0), (0.8, 25.0), (1.5, -40.0), (3.0, 10.0)):
            R = _rot([0.3, 1.0, 0.0] / np.linalg.norm([0.3, 1, 0]), tilt)
            # camera = world; the quad's normal (its z axis) towards the camera
            R = R @ _rot([1, 0, 0], 180)
            t = np.array([0.02, -0.01, Z])
            r.set_pose(body, R, t)
            res = r.render(np.eye(3), np.zeros(3))
            n = R[:, 2]
            d = n @ t
            u, v = np.meshgrid(np.arange(W), np.arange(H))
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
            Z_true = d / (rays @ n)
            hit = res.seg == body
            assert hit.mean() > 0.99
            err = np.abs(res.depth[hit] - Z_true[hit])
            assert err.max() < 5e-4, (Z, tilt, err.max())


def test_pixels_match_K_to_the_pixel():
    """A plate's silhouette covers exactly the pixels whose K-projected centres lie inside it."""
    rng = np.random.default_rng(0)
    K = OAK_D_K.copy()
    with Renderer(640, 480, K) as r:
        body = r.add(_quad(0.1))
        for _ in range(10):
            t = np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(0.35, 1.0)])
            r.set_pose(body, _rot([1, 0, 0], 180), t)  # front face towards the camera
            m = r.render(np.eye(3), np.zeros(3)).seg == body
            c = project(np.array([[-0.1, -0.1, 0], [0.1, 0.1, 0]]) + t, K)
            vs, us = np.nonzero(m)
            assert (us.min(), us.max()) == (int(np.ceil(c[0, 0])), int(np.floor(c[1, 0])))
            assert (vs.min(), vs.max()) == (int(np.ceil(c[0, 1])), int(np.floor(c[1, 1])))


def test_window_render_equals_crop(small_K):
    with Renderer(W, H, small_K) as r:
        body = r.add(_quad(0.05), np.eye(3), [0.01, 0.0, 0.5])
        full = r.render(np.eye(3), np.zeros(3))
        win = r.render(np.eye(3), np.zeros(3), window=(37, 21, 60, 50))
        np.testing.assert_array_equal(win.seg == body, full.seg[21:71, 37:97] == body)
        np.testing.assert_allclose(win.depth, full.depth[21:71, 37:97], atol=1e-6)


def test_projection_matrix_maps_K():
    """Pure math: clip coordinates of a camera point land at NDC 2u/W - 1 and 1 - 2(v+1)/H."""
    K = default_K(640, 480)
    P = gl_projection(K, 640, 480, 0.1, 10.0)
    X = np.array([0.1, -0.05, 0.7])  # OpenCV camera point
    u, v = project(X[None], K)[0]
    clip = P @ np.array([X[0], -X[1], -X[2], 1.0])
    ndc = clip[:3] / clip[3]
    assert ndc[0] == pytest.approx(2 * u / 640 - 1)
    assert ndc[1] == pytest.approx(1 - 2 * (v + 1) / 480)
    # NDC z -> buffer -> linearised depth
    buf = np.array([[0.5 * ndc[2] + 0.5, 1.0]])
    np.testing.assert_allclose(linearize_depth(buf, 0.1, 10.0), [[0.7, 0.0]], rtol=1e-6)


def test_look_at_and_view():
    R, t = look_at([1.0, 0.5, 0.8], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ np.zeros(3) + t, [0, 0, np.linalg.norm([1, 0.5, 0.8])], atol=1e-12)
    assert (R @ np.array([0, 0, 1.0]))[1] < 0  # world up is image up (-y)
    V = gl_view(R, t)
    np.testing.assert_allclose((V @ [0, 0, 0, 1.0])[:3], [0, 0, -np.linalg.norm([1, 0.5, 0.8])], atol=1e-12)


def test_scale_K_keeps_pixel_centres():
    K2 = scale_K(OAK_D_K, 0.5, 0.5)
    assert K2[0, 0] == pytest.approx(OAK_D_K[0, 0] / 2)
    assert K2[0, 2] == pytest.approx((OAK_D_K[0, 2] + 0.5) / 2 - 0.5)
