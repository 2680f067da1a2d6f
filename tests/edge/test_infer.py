import json

import numpy as np
import pytest

from tests.support import synthetic as synth
from edge.bundle import BundleError, load_bundle
from edge.infer import (BundleNetworks, output_to_frame_pixels, preprocess, scale_intrinsics,
                        session_options)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(synth.make_bundle(tmp_path_factory.mktemp("b") / "box"))


def test_preprocess_normalises_resizes_and_pads(bundle):
    spec = bundle.input
    img = np.zeros((480, 640, 3), np.uint8)
    img[..., 0] = 255  # pure red
    x = preprocess(img, spec)
    assert x.shape == (1, 3, spec.height, spec.width) and x.dtype == np.float32
    inside = x[0, :, :spec.resize_height, :spec.resize_width]
    want = (np.array([1.0, 0.0, 0.0]) - np.array(spec.mean)) / np.array(spec.std)
    np.testing.assert_allclose(inside.reshape(3, -1).mean(1), want, atol=1e-5)
    assert np.all(x[0, :, spec.resize_height:, :] == 0) and np.all(x[0, :, :, spec.resize_width:] == 0)


def test_preprocess_channel_order(bundle):
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3)).astype(np.uint8)
    a = preprocess(img, bundle.input, order="RGB")
    b = preprocess(img[:, :, ::-1].copy(), bundle.input, order="BGR")
    np.testing.assert_array_equal(a, b)


def test_preprocess_refuses_bad_image(bundle):
    with pytest.raises(ValueError):
        preprocess(np.zeros((10, 10), np.uint8), bundle.input)
    with pytest.raises(ValueError):
        preprocess(np.zeros((10, 10, 3), np.float32), bundle.input)


def test_output_pixel_mapping_matches_scaled_intrinsics():
    K = synth.K_DEFAULT
    rows, cols = output_to_frame_pixels((120, 160), (480, 640))
    assert rows[0] == 2 and cols[0] == 2 and rows[-1] == 478  # (v'+0.5)*4 - 0.5 = 1.5 -> nearest 2
    Ks = scale_intrinsics(K, (120, 160), (480, 640))
    u_out = np.array([0.0, 17.0, 159.0])
    u_frame = (u_out + 0.5) * 4 - 0.5
    np.testing.assert_allclose((u_out - Ks[0, 2]) / Ks[0, 0], (u_frame - K[0, 2]) / K[0, 0], atol=1e-12)


def test_sessions_return_cropped_maps(bundle):
    nets = BundleNetworks(bundle, threads=1)
    rgb, _, masks = synth.render([synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)])
    (out,) = nets.run(preprocess(rgb, bundle.input))
    assert out.seg.shape == (120, 160) and out.radius.shape == (3, 120, 160)
    assert out.keypoints == (0, 1, 2)
    # the baked mask covers the object's pixels: area scales by (160/640)^2
    assert abs(out.seg.sum() - masks[0].sum() / 16) < 0.1 * masks[0].sum() / 16


def test_per_keypoint_bundle_has_three_sessions_without_spinning(tmp_path):
    b = load_bundle(synth.make_bundle(tmp_path / "pk", shared=False))
    nets = BundleNetworks(b, threads=1)
    assert len(nets.sessions) == 3
    so = session_options(1, several=True)
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_tampered_network_is_refused(tmp_path):
    root = synth.make_bundle(tmp_path / "t")
    with open(root / "kp0.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="sha256"):
        load_bundle(root)
    m = json.loads((root / "manifest.json").read_text())
    assert m["networks"][0]["file"] == "kp0.onnx"


def test_two_single_network_bundles_also_stop_spinning(tmp_path):
    from edge.estimator import Estimator, EstimatorConfig

    bs = [load_bundle(synth.make_bundle(tmp_path / f"b{i}", obj_id=i + 1)) for i in range(2)]
    est = Estimator(bs)
    opts = [s.session.get_session_options() for o in est.objects for s in o.networks.sessions]
    assert len(opts) == 2
    assert all(o.get_session_config_entry("session.intra_op.allow_spinning") == "0" for o in opts)
    single = Estimator(bs[:1]).objects[0].networks.sessions[0].session.get_session_options()
    assert single.intra_op_num_threads == 2
    assert single.get_session_config_entry("session.intra_op.allow_spinning") == "0"  # the default
    spin = Estimator(bs[:1], EstimatorConfig(spinning=True)).objects[0].networks.sessions[0].session
    with pytest.raises(Exception):  # not set at all: onnxruntime's default (spinning)
        spin.get_session_options().get_session_config_entry("session.intra_op.allow_spinning")
    two = Estimator(bs, EstimatorConfig(spinning=True)).objects[1].networks.sessions[0].session
    assert two.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"


# --- "rgbn" bundles: the colour, then the depth normals on the network grid -----------------

@pytest.fixture(scope="module")
def rgbn(tmp_path_factory):
    return load_bundle(synth.make_normals_bundle(tmp_path_factory.mktemp("n") / "box"))


def _frame():
    rgb, depth, _ = synth.render([synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)])
    return rgb, depth.astype(np.float32) / 1000.0


def test_rgbn_input_is_the_colour_then_the_normals_of_the_grid_depth(bundle, rgbn):
    from edge.geometry import depth_normals

    rgb, depth = _frame()
    spec = rgbn.input
    assert spec.channels == "rgbn" and spec.num_channels == 6 and bundle.input.channels == "rgb"
    x = preprocess(rgb, spec, depth_m=depth, K=synth.K_DEFAULT)
    assert x.shape == (1, 6, spec.height, spec.width) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:, :3], preprocess(rgb, bundle.input))  # same colour as rgb
    hw = (spec.resize_height, spec.resize_width)
    rows, cols = output_to_frame_pixels(hw, depth.shape)
    want = depth_normals(depth[rows][:, cols], scale_intrinsics(synth.K_DEFAULT, hw, depth.shape))
    np.testing.assert_array_equal(x[0, 3:, :hw[0], :hw[1]], want.transpose(2, 0, 1))
    assert np.all(x[0, :, hw[0]:] == 0) and np.all(x[0, :, :, hw[1]:] == 0)  # padded like the image
    n = x[0, 3:, :hw[0], :hw[1]]
    on = np.linalg.norm(n, axis=0) > 0
    assert on.mean() > 0.9 and np.all(n[2][on] < 0)  # unit normals facing the camera nearly everywhere


def test_rgbns_input_adds_the_pixels_scale_after_the_normals(rgbn):
    from dataclasses import replace

    from edge.geometry import depth_scale

    rgb, depth = _frame()
    spec = replace(rgbn.input, channels="rgbns")
    x = preprocess(rgb, spec, depth_m=depth, K=synth.K_DEFAULT)
    assert x.shape == (1, 7, spec.height, spec.width)
    np.testing.assert_array_equal(x[:, :6], preprocess(rgb, rgbn.input, depth_m=depth, K=synth.K_DEFAULT))
    hw = (spec.resize_height, spec.resize_width)
    rows, cols = output_to_frame_pixels(hw, depth.shape)
    want = depth_scale(depth[rows][:, cols], scale_intrinsics(synth.K_DEFAULT, hw, depth.shape))
    np.testing.assert_array_equal(x[0, 6, :hw[0], :hw[1]], want[..., 0])
    assert np.all(x[0, 6, hw[0]:] == 0) and (x[0, 6, :hw[0], :hw[1]] != 0).mean() > 0.9


def test_rgbn_needs_the_depth_and_rgb_ignores_it(bundle, rgbn):
    rgb, depth = _frame()
    with pytest.raises(ValueError, match="needs the frame's depth_m and K"):
        preprocess(rgb, rgbn.input)
    with pytest.raises(ValueError, match="differ in size"):
        preprocess(rgb, rgbn.input, depth_m=depth[:100], K=synth.K_DEFAULT)
    np.testing.assert_array_equal(preprocess(rgb, bundle.input, depth_m=depth, K=synth.K_DEFAULT),
                                  preprocess(rgb, bundle.input))


def test_rgbn_session_takes_six_channels_and_follows_the_normals(rgbn):
    rgb, depth = _frame()
    nets = BundleNetworks(rgbn, threads=1)
    x = preprocess(rgb, rgbn.input, depth_m=depth, K=synth.K_DEFAULT)
    (out,) = nets.run(x)
    seg, _ = synth.baked_maps([synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)], 0, synth.K_DEFAULT,
                              rgbn.keypoints)
    on = out.seg > 0.5
    assert not (on & (seg == 0)).any() and on.sum() > 0.8 * seg.sum()  # gated by normals facing the camera
    x[:, 3:] = 0
    assert nets.run(x)[0].seg.max() == 0  # no normals, no object
    from edge.infer import InferenceError

    with pytest.raises(InferenceError):
        nets.run(x[:, :3].copy())
