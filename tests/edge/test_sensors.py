"""edge.sensors: depth noise per sensor model, and the confidence widening with it."""
import numpy as np
import pytest

from edge import icp, sensors
from edge.estimator import surface_agreement


def test_depth_sigma_models():
    z = np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(sensors.depth_sigma("oak-d", z), z ** 2 * 0.25 / (441.25 * 0.075))
    assert sensors.depth_sigma("oak-d", 1.0) == pytest.approx(7.55e-3, rel=1e-3)
    np.testing.assert_allclose(sensors.depth_sigma("kinect", z), 0.0012 + 0.0019 * (z - 0.4) ** 2)
    assert not sensors.depth_sigma("none", z).any()
    with pytest.raises(ValueError, match="sensor must be one of none, oak-d, kinect"):
        sensors.depth_sigma("lidar", z)


def test_a_noisier_sensor_keeps_far_points_on_the_model():
    g = np.linspace(-0.05, 0.05, 41)
    model = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    model = np.column_stack([model, np.zeros(len(model))])  # a plane facing the camera
    surface = icp.model_surface(model.astype(np.float32))
    R, t = np.eye(3), np.array([0.0, 0.0, 1.2])
    scene = model[:500] + t + np.array([0.0, 0.0, 0.015])  # 15 mm of depth noise at 1.2 m
    assert surface_agreement(scene, surface, R, t, 0.01) < 0.5
    assert surface_agreement(scene, surface, R, t, 0.01, "oak-d") == 1.0  # 3 sigma = 33 mm at 1.2 m
    near = model[:500] + np.array([0.0, 0.0, 0.5]) + np.array([0.0, 0.0, 0.015])
    # at 0.5 m the stereo noise is small (3 sigma = 5.7 mm): the 1 cm floor decides, as without a model
    assert surface_agreement(near, surface, R, np.array([0.0, 0.0, 0.5]), 0.01, "oak-d") == \
        surface_agreement(near, surface, R, np.array([0.0, 0.0, 0.5]), 0.01)
