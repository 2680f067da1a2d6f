import numpy as np
import pytest

from edge.bundle import INPUT_CHANNELS
from export.dataset import CropSampler, load_cache, normalize
from export.targets import backproject_image, keypoints_in_camera, radius_targets, scale_intrinsics


def test_radius_target_is_distance_to_posed_keypoint():
    K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    depth = np.full((30, 40), 0.5, np.float32)
    mask = np.zeros((30, 40), bool)
    mask[10:20, 10:30] = True
    depth[12, 12] = 0  # no depth: excluded
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    kp = np.array([[0.1, 0.0, 0.0], [0.0, -0.05, 0.02]])
    r, valid = radius_targets(depth, K, mask, R, t, kp, radius_scale=0.1)
    assert r.shape == (2, 30, 40) and not valid[12, 12] and valid[15, 25]
    X = np.array([(25 - 20) / 100 * 0.5, (15 - 15) / 100 * 0.5, 0.5])
    assert np.isclose(r[0, 15, 25], np.linalg.norm(X - (kp[0] + t)) / 0.1, atol=1e-5)
    assert np.isclose(r[1, 15, 25], np.linalg.norm(X - (kp[1] + t)) / 0.1, atol=1e-5)
    assert np.all(r[:, ~valid] == 0)


def test_backproject_inverts_projection():
    K = np.array([[90.0, 0, 10.2], [0, 95.0, 7.7], [0, 0, 1]])
    depth = np.random.default_rng(0).uniform(0.3, 2, (16, 20)).astype(np.float32)
    P = backproject_image(depth, K)
    uvw = P.reshape(-1, 3) @ K.T
    u, v = np.meshgrid(np.arange(20), np.arange(16))
    assert np.allclose(uvw[:, 0] / uvw[:, 2], u.ravel(), atol=1e-3)
    assert np.allclose(uvw[:, 1] / uvw[:, 2], v.ravel(), atol=1e-3)


def test_scale_intrinsics_keeps_pixel_centres():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    K2 = scale_intrinsics(K, 0.5, 0.5)
    # the image centre stays the image centre
    assert np.isclose(K2[0, 2], 159.5) and np.isclose(K2[1, 2], 119.5) and K2[0, 0] == 250


def test_keypoints_in_camera():
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    kc = keypoints_in_camera(np.array([[1.0, 0, 0]]), R, np.array([0, 0, 2.0]))
    assert np.allclose(kc, [[0, 1, 2]])


def test_crops_carry_exact_targets(work):
    cache = load_cache(work / "cache")
    kp = np.array([[0.05, 0.0, 0.0]])
    s = CropSampler(cache, kp, crop=32, augment=False, object_fraction=1.0)
    rng = np.random.default_rng(0)
    img, mask, rad, valid = s.batch(np.arange(4), rng)
    assert img.shape == (4, 3, 32, 32) and rad.shape == (4, 1, 32, 32)
    assert mask.sum() > 0 and np.array_equal(mask, valid)  # depth everywhere on the patch
    # cropping shifts K: every crop target equals the full frame's target at the same scene pixel
    r_full, v_full = radius_targets(cache.depth_m(0), cache.K[0], cache.mask[0].astype(bool), cache.R[0],
                                    cache.t[0], kp)
    full = np.sort(r_full[0][v_full])
    crop = rad[0, 0][valid[0, 0] > 0]
    nearest = full[np.clip(np.searchsorted(full, crop), 0, len(full) - 1)]
    nearest_lo = full[np.clip(np.searchsorted(full, crop) - 1, 0, len(full) - 1)]
    assert np.all(np.minimum(np.abs(nearest - crop), np.abs(nearest_lo - crop)) < 1e-5)
    assert np.all(rad[valid.repeat(1, 1) == 0] == 0)


def test_crop_outside_frame_is_zero_padding(work):
    cache = load_cache(work / "cache")
    s = CropSampler(cache, np.zeros((1, 3)), crop=200, augment=False)
    img, mask, _, _ = s.item(0, np.random.default_rng(1))
    assert img.shape == (3, 200, 200)
    # a 200 px crop of a 64x48 frame is mostly padding, exactly 0 after normalisation
    assert (np.abs(img).sum(0) == 0).mean() > 0.8
    assert np.allclose(normalize(np.full((1, 1, 3), 255 * 0.485, np.float32))[0], 0, atol=1e-2)


@pytest.mark.parametrize("kind", ["rgbn", "rgbns"])
def test_depth_input_crops_carry_the_whole_frames_depth_channels(work, kind):
    from export.dataset import frame_input

    cache = load_cache(work / "cache")
    kp = np.array([[0.05, 0.0, 0.0]])
    rgb = CropSampler(cache, kp, crop=32, object_fraction=0.5)
    rgbn = CropSampler(cache, kp, crop=32, object_fraction=0.5, channels=kind)
    h, w = cache.mask.shape[1:]
    g = INPUT_CHANNELS[kind] - 3
    for i, seed in [(0, 0), (1, 1), (2, 2), (3, 5), (5, 7)]:
        a = rgb.item(i, np.random.default_rng(seed))
        b = rgbn.item(i, np.random.default_rng(seed))
        assert b[0].shape == (3 + g, 32, 32)
        np.testing.assert_array_equal(a[0], b[0][:3])  # same colour (and augmentation draws) as rgb
        for x, y in zip(a[1:], b[1:]):
            np.testing.assert_array_equal(x, y)
        # the depth channels are the whole frame's (what the edge computes), cut out, 0 outside
        y0, x0 = rgbn._origin(i, np.random.default_rng(seed))
        whole = np.zeros((g, h + 64, w + 64), np.float32)
        whole[:, 32:32 + h, 32:32 + w] = frame_input(cache, i, kind)[3:]
        np.testing.assert_allclose(b[0][3:], whole[:, y0 + 32:y0 + 64, x0 + 32:x0 + 64], atol=1e-6)
    n = frame_input(cache, 0, kind)[3:6]
    on = np.linalg.norm(n, axis=0) > 0
    assert on.mean() > 0.8 and np.allclose(n[:, on].T, [0, 0, -1], atol=1e-5)  # the patch faces the camera


def test_training_frames_sample_depth_where_the_edge_does():
    from edge.infer import output_to_frame_pixels
    from export.targets import resize_sample

    rng = np.random.default_rng(1)
    depth = rng.uniform(0.4, 1.0, (480, 640)).astype(np.float32)
    mask = depth > 0.7
    rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    _, d2, m2, _ = resize_sample(rgb, depth, mask, np.eye(3), 320, 240)
    rows, cols = output_to_frame_pixels((240, 320), (480, 640))
    np.testing.assert_array_equal(d2, depth[rows][:, cols])  # the estimator's depth_m[rows][:, cols]
    np.testing.assert_array_equal(m2, mask[rows][:, cols])


def test_the_cache_keeps_the_sensor_depth_and_the_normals_come_from_it(tmp_path):
    from types import SimpleNamespace

    from edge.geometry import depth_normals
    from export.dataset import DEPTH_UNIT, write_cache

    K = np.array([[120.0, 0, 63.5], [0, 120.0, 47.5], [0, 0, 1]])
    clean = np.full((96, 128), 0.6, np.float32)
    rng = np.random.default_rng(0)
    noisy = clean + rng.normal(0, 0.004, clean.shape).astype(np.float32)
    noisy[:10] = 0  # a hole the sensor left
    s = SimpleNamespace(rgb=np.full((96, 128, 3), 90, np.uint8), depth=clean, depth_noisy=noisy,
                        mask_visib=np.ones((96, 128), bool), R=np.eye(3), t=np.array([0, 0, 0.6]), K=K)
    write_cache([s], tmp_path / "c", 64, 48, 1, progress=False)
    cache = load_cache(tmp_path / "c")
    assert cache.depth_sensor is not None and cache.depth_sensor.shape == cache.depth.shape
    np.testing.assert_allclose(cache.depth_m(0), 0.6, atol=DEPTH_UNIT)  # targets stay noise-free
    assert (cache.depth_sensor[0, :5] == 0).all() and cache.depth_sensor[0, 10:].std() > 0
    expect = depth_normals(cache.depth_sensor[0].astype(np.float32) * np.float32(DEPTH_UNIT), cache.K[0])
    np.testing.assert_allclose(cache.depth_channels(0, "rgbn"), expect, atol=1e-6)
    assert not np.allclose(cache.depth_channels(0, "rgbn")[10:], [0, 0, -1], atol=0.05)  # noisy, not the clean plane's
    ns = cache.depth_channels(0, "rgbns")  # the normals, then the scale of the sensor depth: 0 in its hole
    np.testing.assert_array_equal(ns[..., :3], cache.depth_channels(0, "rgbn"))
    assert ns.shape == (48, 64, 4) and (ns[:5, :, 3] == 0).all()
    np.testing.assert_allclose(ns[10:, :, 3], np.log2(0.6e3 / cache.K[0][0, 0]), atol=0.05)
    # caches written before the sensor depth: normals from the clean depth, as then
    with np.load(next((tmp_path / "c").glob("shard_*.npz"))) as z:
        np.savez(tmp_path / "old.npz", **{k: z[k] for k in z.files if k != "depth_sensor"})
    (tmp_path / "old").mkdir()
    (tmp_path / "old.npz").rename(tmp_path / "old" / "shard_000000_0000.npz")
    old = load_cache(tmp_path / "old")
    assert old.depth_sensor is None and np.allclose(old.depth_channels(0, "rgbn")[2:-2, 2:-2], [0, 0, -1], atol=1e-4)
