"""Stereo noise model: sigma_Z ~ Z^2, range limits, occlusion shadows, dropouts."""
import numpy as np
import pytest

from export.sim.depth_noise import (NO_NOISE, StereoNoise, apply_stereo_noise, discontinuities, occlusion_shadow,
                                    to_uint16_mm)

QUIET = StereoNoise(shadow=False, edge_drop_prob=0.0, dropout_prob=0.0, blob_rate=0.0, depth_step_m=0.0)


def _std_at(z: float, params: StereoNoise, n=200) -> float:
    depth = np.full((n, n), z, np.float32)
    out = apply_stereo_noise(depth, np.random.default_rng(0), params)
    return float((out[out > 0] - z).std())


def test_sigma_z_grows_as_z_squared():
    zs = np.array([0.5, 0.8, 1.2, 2.0])
    sig = np.array([_std_at(z, QUIET) for z in zs])
    # Gaussian + uniform quantisation (step 1/8 px) in disparity
    p = QUIET
    sd = np.sqrt(p.subpixel_sigma_px ** 2 + (1 / p.subpixel_levels) ** 2 / 12)
    pred = zs ** 2 * sd / (p.focal_at(200) * p.baseline_m)
    np.testing.assert_allclose(sig, pred, rtol=0.1)
    slope = np.polyfit(np.log(zs), np.log(sig), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.1)


def test_sigma_z_formula():
    p = StereoNoise()
    assert p.sigma_z(1.0, 640) == pytest.approx(p.subpixel_sigma_px / (441.25 * 0.075))


def test_near_and_far_limits_invalid():
    p = QUIET
    f = p.focal_at(640)
    z_min = f * p.baseline_m / p.max_disparity_px  # ~0.348 m
    depth = np.zeros((100, 640), np.float32)
    depth[:50] = z_min * 0.95
    depth[50:] = z_min * 1.05
    out = apply_stereo_noise(depth, np.random.default_rng(1), p)
    assert (out[:50] == 0).all()
    assert (out[50:] > 0).mean() > 0.999
    far = apply_stereo_noise(np.full((10, 640), 40.0, np.float32), np.random.default_rng(1), p)
    assert (far == 0).all()


def test_occlusion_shadow_band_width():
    """Foreground box in front of a wall: the band left of the box (second camera at +x) is
    f B (1/Z_fg - 1/Z_bg) pixels wide."""
    f, B = 441.25, 0.075
    depth = np.full((10, 300), 2.0)
    depth[:, 150:200] = 0.5
    d = f * B / depth
    shadow = occlusion_shadow(d, side=1)
    width = f * B * (1 / 0.5 - 1 / 2.0)  # 49.6 px
    row = np.nonzero(shadow[5])[0]
    border = int(np.ceil(f * B / 2.0 - 0.5))  # left strip the second camera never sees
    assert (row[:border] == np.arange(border)).all()
    row = row[border:]
    assert row.max() == 149 and abs(len(row) - width) <= 1
    assert not shadow[:, 150:].any()
    right = np.nonzero(occlusion_shadow(d, side=-1)[5])[0]
    right = right[right < 300 - border]
    assert right.min() == 200 and abs(len(right) - width) <= 1


def test_discontinuities_mark_both_sides():
    z = np.full((5, 10), 1.0)
    z[:, 5:] = 2.0
    e = discontinuities(z, 0.03)
    assert e[:, 4].all() and e[:, 5].all() and not e[:, :4].any() and not e[:, 6:].any()


def test_dropouts_and_determinism():
    depth = np.full((200, 300), 0.8, np.float32)
    p = StereoNoise(dropout_prob=0.05, blob_rate=0.0, shadow=False, edge_drop_prob=0.0)
    a = apply_stereo_noise(depth, np.random.default_rng(5), p)
    b = apply_stereo_noise(depth, np.random.default_rng(5), p)
    np.testing.assert_array_equal(a, b)
    assert (a == 0).mean() == pytest.approx(0.05, abs=0.01)
    blobs = apply_stereo_noise(depth, np.random.default_rng(5), StereoNoise(dropout_prob=0, blob_rate=20.0))
    assert 0.01 < (blobs == 0).mean() < 0.5


def test_quantisation_steps_and_mm_output():
    p = StereoNoise(subpixel_sigma_px=0.0, shadow=False, edge_drop_prob=0, dropout_prob=0, blob_rate=0,
                    depth_step_m=0.0)
    z = np.linspace(0.5, 1.0, 640 * 6, dtype=np.float32).reshape(6, 640)
    out = apply_stereo_noise(z, np.random.default_rng(0), p)
    assert (out > 0).all()
    disp = p.focal_at(640) * p.baseline_m / out.astype(np.float64)
    np.testing.assert_allclose(disp * 8, np.round(disp * 8), atol=1e-3)
    mm = apply_stereo_noise(z, np.random.default_rng(0), StereoNoise(subpixel_sigma_px=0.0, edge_drop_prob=0, dropout_prob=0, shadow=False))
    assert (mm > 0).mean() > 0.95
    np.testing.assert_allclose(mm[mm > 0] * 1000, np.round(mm[mm > 0] * 1000), atol=1e-3)


def test_no_noise_is_identity_and_uint16():
    z = np.array([[0.0, 0.3, 1.234, 70.0]], np.float32)
    np.testing.assert_array_equal(apply_stereo_noise(z, np.random.default_rng(0), NO_NOISE), z)
    np.testing.assert_array_equal(to_uint16_mm(z), [[0, 300, 1234, 65535]])
    np.testing.assert_array_equal(to_uint16_mm(z, 0.1), [[0, 3000, 12340, 65535]])


# -- structured light (Kinect class) ----------------------------------------------------------
from export.sim.depth_noise import (SENSOR_NOISE, StructuredLightNoise, apply_sensor_noise,  # noqa: E402
                                    apply_structured_light_noise, sensor_noise)
from edge.sensors import depth_sigma  # noqa: E402

SL_QUIET = StructuredLightNoise(shadow=False, edge_drop_prob=0.0, dropout_prob=0.0, depth_step_m=0.0)


def test_structured_light_axial_noise_is_the_edge_kinect_model():
    for z in (0.6, 1.0, 2.0):
        depth = np.full((100, 640), z, np.float32)
        out = apply_structured_light_noise(depth, np.random.default_rng(0), SL_QUIET)
        p = SL_QUIET
        step = z * z / (p.subpixel_levels * p.focal_at(640) * p.baseline_m)
        pred = np.sqrt(depth_sigma("kinect", z) ** 2 + step ** 2 / 12)
        assert float((out[out > 0] - z).std()) == pytest.approx(pred, rel=0.12)


def test_structured_light_quantisation_grows_with_distance():
    p = StructuredLightNoise(axial_a_m=0.0, axial_b_per_m=0.0, shadow=False, edge_drop_prob=0.0, dropout_prob=0.0,
                             depth_step_m=0.0)
    steps = []
    for z in (1.0, 2.0):
        ramp = np.linspace(z, z + 0.05, 640, dtype=np.float32)[None, :].repeat(4, 0)
        levels = np.unique(np.round(apply_structured_light_noise(ramp, np.random.default_rng(0), p), 6))
        steps.append(float(np.median(np.diff(levels))))
    # step = Z^2 / (8 f B): 2.9 mm at 1 m, four times that at 2 m
    assert steps[0] == pytest.approx(1.0 / (8 * 580 * 0.075), rel=0.1)
    assert steps[1] / steps[0] == pytest.approx(4.0, rel=0.15)


def test_structured_light_range_and_dark_specular_grazing_holes():
    z = np.full((60, 80), 1.0, np.float32)
    z[:, :10] = 0.3   # closer than the minimum range
    z[:, 70:] = 4.5   # beyond the maximum
    rgb = np.full((60, 80, 3), 128, np.uint8)
    rgb[:20, 20:40] = 5     # dark surface
    rgb[40:, 20:40] = 255   # specular highlight
    p = StructuredLightNoise(shadow=False, edge_drop_prob=0.0, dropout_prob=0.0, hole_prob=1.0)
    out = apply_structured_light_noise(z, np.random.default_rng(1), p, rgb=rgb)
    assert (out[:, :10] == 0).all() and (out[:, 70:] == 0).all()
    assert (out[:20, 20:40] == 0).all() and (out[40:, 20:40] == 0).all()
    assert (out[20:40, 45:65] > 0).all()  # mid-grey, in range, facing the camera: measured
    # a plane seen at 85 degrees: grazing, no pattern comes back
    K = np.array([[80.0, 0, 40], [0, 80.0, 30], [0, 0, 1]])
    u = (np.arange(80) - 40) / 80.0
    tilt = np.tan(np.radians(85))
    plane = (1.0 / (1.0 - tilt * u))[None, :].repeat(60, 0).astype(np.float32)  # z = 1 + tilt x
    plane[plane <= 0] = 0
    plane[plane > 3.5] = 0
    grazing = apply_structured_light_noise(plane, np.random.default_rng(2), p, K=K)
    n = np.array([-tilt, 0.0, 1.0]) / np.hypot(tilt, 1.0)
    cos = np.abs(n[0] * u + n[2]) / np.sqrt(u * u + 1)  # |n . ray| per column
    in_range = (plane[30] >= 0.4) & (plane[30] <= 3.5)
    cols = np.flatnonzero(in_range & (cos < 0.15))[1:-1]
    assert len(cols) >= 5 and (grazing[2:-2, cols] == 0).all()


def test_sensor_noise_by_name_and_dispatch():
    assert set(SENSOR_NOISE) == {"oak-d", "kinect"}
    assert isinstance(sensor_noise("kinect"), StructuredLightNoise)
    with pytest.raises(ValueError, match="oak-d, kinect"):
        sensor_noise("realsense")
    z = np.full((30, 40), 0.8, np.float32)
    a = apply_sensor_noise(z, np.random.default_rng(3), sensor_noise("oak-d"))
    np.testing.assert_array_equal(a, apply_stereo_noise(z, np.random.default_rng(3), StereoNoise()))
    b = apply_sensor_noise(z, np.random.default_rng(3), sensor_noise("kinect"))
    np.testing.assert_array_equal(b, apply_structured_light_noise(z, np.random.default_rng(3)))
