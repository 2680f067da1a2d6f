"""Camera image formation on renders: physical order, identity at strength 0, seeded."""
import numpy as np
import pytest

from export.sim.appearance import camera_effects, linear_to_srgb, srgb_to_linear


def _frame():
    y, x = np.mgrid[0:96, 0:128]
    return np.stack([x * 2, y * 2, (x + y) % 256], -1).astype(np.uint8)


def test_srgb_round_trip():
    v = np.linspace(0, 1, 257, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(v)), v, atol=1e-5)
    assert srgb_to_linear(np.float32(0.5)) == pytest.approx(0.214, abs=1e-3)


def test_strength_zero_is_identity_and_draws_are_seeded():
    img = _frame()
    assert camera_effects(img, np.random.default_rng(0), 0.0) is img
    a = camera_effects(img, np.random.default_rng(4))
    np.testing.assert_array_equal(a, camera_effects(img, np.random.default_rng(4)))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert not np.array_equal(a, camera_effects(img, np.random.default_rng(5)))


def test_shot_noise_grows_with_the_signal():
    # flat grey patches: the noise std (in linear light) rises with brightness, as photon noise does
    stds = []
    for level in (40, 200):
        flat = np.full((120, 160, 3), level, np.uint8)
        devs = []
        for seed in range(6):
            out = camera_effects(flat, np.random.default_rng(seed), 1.0).astype(np.float32) / 255.0
            lin = srgb_to_linear(out)
            devs.append(float(lin[10:-10, 10:-10].std(axis=(0, 1)).mean()))
        stds.append(np.median(devs))
    assert stds[1] > 1.5 * stds[0]


def test_every_effect_stays_in_range_and_keeps_the_picture():
    img = _frame()
    for seed in range(8):
        out = camera_effects(img, np.random.default_rng(seed), 1.0)
        # exposure moves the level, but the structure is kept: strong correlation with the input
        c = np.corrcoef(out[..., 0].ravel().astype(float), img[..., 0].ravel().astype(float))[0, 1]
        assert c > 0.8
