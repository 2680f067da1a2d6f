"""edge.geometry.depth_normals: the camera-frame surface normals of the "rgbn" input channels."""
import numpy as np
import pytest

from edge.geometry import depth_normals

K = np.array([[286.2, 0.0, 162.4], [0.0, 286.8, 121.0], [0.0, 0.0, 1.0]])  # 320x240
H, W = 240, 320


def plane_depth(n, d: float, K=K, shape=(H, W)) -> np.ndarray:
    """Depth of the plane n . X = -d (n unit, facing the camera) at every pixel: z = d / -(n . ray)."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return (d / -(ray @ np.asarray(n))).astype(np.float32)


@pytest.mark.parametrize("n", [(0.0, 0.0, -1.0), (0.3, -0.4, -1.0), (-0.8, 0.2, -0.6), (0.0, 0.9, -0.45)])
def test_a_tilted_plane_gives_its_normal(n):
    n = np.asarray(n) / np.linalg.norm(n)
    N = depth_normals(plane_depth(n, 0.5), K)
    assert N.shape == (H, W, 3) and N.dtype == np.float32
    inner = N[1:-1, 1:-1].reshape(-1, 3)
    assert np.abs(inner - n).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(inner, axis=1), 1.0, atol=1e-5)
    assert np.all(inner[:, 2] < 0)  # towards the camera
    # the border has no central difference
    assert not N[0].any() and not N[-1].any() and not N[:, 0].any() and not N[:, -1].any()


def test_missing_depth_zeroes_the_pixel_and_its_neighbours():
    z = plane_depth((0.0, 0.0, -1.0), 0.6)
    z[100, 150] = 0
    z[50, 60] = np.nan
    N = depth_normals(z, K)
    for (r, c) in ((100, 150), (50, 60)):
        for dr, dc in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
            assert not N[r + dr, c + dc].any()
        assert N[r + 1, c + 1, 2] == pytest.approx(-1.0, abs=1e-6)  # a diagonal neighbour keeps its normal
    assert np.count_nonzero(np.linalg.norm(N, axis=2) > 0) == (H - 2) * (W - 2) - 10


def test_a_depth_jump_is_no_surface():
    z = np.full((H, W), 0.5, np.float32)
    z[:, 160:] = 0.6  # a step of 20 % at column 160
    N = depth_normals(z, K)
    assert not N[:, 159].any() and not N[:, 160].any()  # both sides of the step
    np.testing.assert_allclose(N[1:-1, 158], [[0, 0, -1]] * (H - 2), atol=1e-6)
    np.testing.assert_allclose(N[1:-1, 161], [[0, 0, -1]] * (H - 2), atol=1e-6)
    # a step under the threshold is a (steep) surface; max_jump moves the threshold
    z[:, 160:] = 0.52
    assert N.shape == depth_normals(z, K).shape and depth_normals(z, K)[100, 160].any()
    assert not depth_normals(z, K, max_jump=0.01)[100, 160].any()


def test_normals_of_a_cut_out_equal_the_whole_image_ones():
    rng = np.random.default_rng(0)
    z = plane_depth((0.2, -0.3, -0.9) / np.linalg.norm((0.2, -0.3, -0.9)), 0.5)
    z = z + rng.normal(0, 0.002, z.shape).astype(np.float32)  # noisy: every normal differs
    whole = depth_normals(z, K)
    y0, y1, x0, x1 = 37, 101, 200, 264
    Kc = K.copy()
    Kc[0, 2] -= x0 - 1
    Kc[1, 2] -= y0 - 1
    part = depth_normals(z[y0 - 1:y1 + 1, x0 - 1:x1 + 1], Kc)[1:-1, 1:-1]
    np.testing.assert_allclose(part, whole[y0:y1, x0:x1], atol=1e-5)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="depth"):
        depth_normals(np.zeros((4, 4, 1), np.float32), K)
    with pytest.raises(ValueError, match="pinhole"):
        depth_normals(np.ones((4, 4), np.float32), np.zeros((3, 3)))
    assert not depth_normals(np.ones((2, 5), np.float32), K).any()  # too small for a difference
