"""edge.geometry.depth_scale and depth_channels: the depth channels an input kind puts after the colour."""
import numpy as np
import pytest

from edge.bundle import INPUT_CHANNELS
from edge.geometry import DEPTH_CHANNELS, depth_channels, depth_normals, depth_scale

K = np.array([[250.0, 0.0, 160.0], [0.0, 250.0, 120.0], [0.0, 0.0, 1.0]])  # the OAK-D at 320x240


def test_the_scale_is_log2_of_the_millimetres_a_pixel_spans():
    z = np.array([[0.5, 1.0, 0.25], [2.0, 0.0, np.nan]], np.float32)
    s = depth_scale(z, K)
    assert s.shape == (2, 3, 1) and s.dtype == np.float32
    np.testing.assert_allclose(s[0, :, 0], [1.0, 2.0, 0.0], atol=1e-6)  # 2, 4, 1 mm per pixel
    np.testing.assert_allclose(s[1, 0, 0], 3.0, atol=1e-6)
    assert s[1, 1, 0] == 0 and s[1, 2, 0] == 0  # no depth: 0


def test_a_thing_twice_as_far_on_a_grid_twice_as_fine_has_the_same_scale():
    # a zoomed grid (K x2) of a thing at twice the distance shows it at the same size and scale
    K2 = K.copy()
    K2[:2] *= 2
    np.testing.assert_allclose(depth_scale(np.full((4, 4), 1.2, np.float32), K2),
                               depth_scale(np.full((4, 4), 0.6, np.float32), K), atol=1e-6)


@pytest.mark.parametrize("kind", list(DEPTH_CHANNELS))
def test_each_input_kind_gets_its_channels_after_the_colour(kind):
    v, u = np.mgrid[0:48, 0:64]
    z = (0.6 + 0.002 * u + 0.001 * v).astype(np.float32)
    g = depth_channels(z, K, kind)
    assert g.shape == (48, 64, INPUT_CHANNELS[kind] - 3) and g.dtype == np.float32
    if kind != "rgb":
        np.testing.assert_array_equal(g[..., :3], depth_normals(z, K))
    if kind == "rgbns":
        np.testing.assert_array_equal(g[..., 3:], depth_scale(z, K))


def test_channels_of_a_cut_out_equal_the_whole_images():
    rng = np.random.default_rng(0)
    z = (0.7 + rng.normal(0, 0.003, (60, 80))).astype(np.float32)
    z[5:9, 10:30] = 0  # a hole
    whole = depth_channels(z, K, "rgbns")
    y0, y1, x0, x1 = 3, 40, 7, 52
    Kc = K.copy()
    Kc[0, 2] -= x0 - 1
    Kc[1, 2] -= y0 - 1
    part = depth_channels(z[y0 - 1:y1 + 1, x0 - 1:x1 + 1], Kc, "rgbns")[1:-1, 1:-1]
    np.testing.assert_allclose(part, whole[y0:y1, x0:x1], atol=1e-5)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="input must be one of rgb, rgbn, rgbns, got 'rgbd'"):
        depth_channels(np.ones((4, 4), np.float32), K, "rgbd")
    with pytest.raises(ValueError, match="depth"):
        depth_scale(np.ones((4, 4, 1), np.float32), K)
    with pytest.raises(ValueError, match="pinhole"):
        depth_scale(np.ones((4, 4), np.float32), np.diag([0.0, 250.0, 1.0]))
    assert set(DEPTH_CHANNELS) == set(INPUT_CHANNELS)  # one list of input kinds
