"""edge.colour: the chromaticity of the pixels a pose shows against the part's known colour."""
import numpy as np
import pytest

from edge import colour, icp
from tests.support import synthetic as synth

K = synth.K_DEFAULT
BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
SURFACE = icp.model_surface(synth.box_points(synth.EXTENT))
PAINT = (200, 40, 30)  # synth.render's colour of box 0


def _frame(boxes):
    rgb, depth, masks = synth.render(boxes)
    return rgb, depth.astype(np.float32) / 1000, masks


def test_chromaticity_drops_brightness_and_keeps_hue():
    c = colour.chromaticity(np.array([[200, 40, 30], [100, 20, 15], [10, 10, 10], [0, 0, 0]]))
    assert c.shape == (4, 2)
    np.testing.assert_allclose(c[0], c[1])  # half as bright: the same chromaticity
    np.testing.assert_allclose(c[0], [200 / 270, 40 / 270])
    np.testing.assert_allclose(c[2:], 1 / 3)  # grey, and black by convention


def test_a_pose_on_the_part_reads_its_colour():
    rgb, depth, _ = _frame([BOX])
    d = colour.colour_distance(SURFACE, BOX.R, BOX.t, K, rgb, depth, PAINT, 0.01)
    assert d < 1e-6  # every pixel the pose shows is the box's flat colour
    grey = colour.colour_distance(SURFACE, BOX.R, BOX.t, K, rgb, depth, (128, 128, 128), 0.01)
    assert grey == pytest.approx(np.linalg.norm(colour.chromaticity(np.array(PAINT)) - 1 / 3), rel=1e-6)


def test_a_pose_on_another_thing_reads_that_things_colour():
    other = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT + np.array([0.12, 0.0, 0.0]))
    rgb, depth, _ = _frame([BOX, other])  # synth.render paints box 1 (200, 100, 30)
    d = colour.colour_distance(SURFACE, other.R, other.t, K, rgb, depth, PAINT, 0.01)
    expected = np.linalg.norm(colour.chromaticity(np.array([200, 100, 30])) - colour.chromaticity(np.array(PAINT)))
    assert d == pytest.approx(expected, rel=1e-6) and d > 0.2


def test_pixels_in_front_of_or_behind_the_model_are_not_read():
    # a pose floating 15 cm before the box (more than its size): no pixel has the model's depth there
    rgb, depth, _ = _frame([BOX])
    assert np.isnan(colour.colour_distance(SURFACE, BOX.R, BOX.t - [0, 0, 0.15], K, rgb, depth, PAINT, 0.01))
    # a board hiding the box: its pixels are nearer than the model, so they do not count
    board = synth.Box(np.array([0.3, 0.3, 0.01]), np.eye(3), np.array([0.0, 0.0, 0.4]))
    rgb, depth, _ = _frame([BOX, board])
    assert np.isnan(colour.colour_distance(SURFACE, BOX.R, BOX.t, K, rgb, depth, PAINT, 0.01))


def test_dark_pixels_are_not_judged_and_shapes_are_checked():
    rgb, depth, masks = _frame([BOX])
    dark = rgb.copy()
    dark[masks[0]] = (20, 10, 5)  # R + G + B below colour.DARK: no hue to read
    assert np.isnan(colour.colour_distance(SURFACE, BOX.R, BOX.t, K, dark, depth, PAINT, 0.01))
    with pytest.raises(ValueError, match="one grid"):
        colour.colour_distance(SURFACE, BOX.R, BOX.t, K, rgb[:-1], depth, PAINT, 0.01)
