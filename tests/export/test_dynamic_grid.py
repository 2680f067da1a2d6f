"""export.dynamic_grid: a traced network runs on any multiple-of-32 grid, the same where it was traced."""
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from edge.bundle import load_bundle
from edge.infer import BundleNetworks
from export.dynamic_grid import dynamic_bundle, dynamic_grid, is_dynamic
from tests.support import synthetic as synth

torch = pytest.importorskip("torch", reason="torch (the train extra) is not installed")


def _run(model, x):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {"image": x})


def _tiny_net():
    from export.network import NetworkConfig, RCVPoseNet

    torch.manual_seed(0)
    net = RCVPoseNet(NetworkConfig(depth=18, width=0.125, num_radius=3)).eval()
    for m in net.modules():  # non-trivial BatchNorm statistics, so the check is not of zeros
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    return net


@pytest.mark.slow
def test_exported_network_matches_torch_on_other_grids(tmp_path):
    from export.dynamic_grid import dynamic_file
    from export.onnx_export import export_onnx

    net = _tiny_net()
    dynamic_file(export_onnx(net, tmp_path / "n.onnx", 64, 96), tmp_path / "d.onnx")
    model = onnx.load(str(tmp_path / "d.onnx"))
    assert is_dynamic(model) and {n.op_type for n in model.graph.node} >= {"Resize"}
    rng = np.random.default_rng(1)
    for h, w in [(64, 96), (96, 96), (128, 64), (32, 32)]:
        x = rng.normal(size=(1, 3, h, w)).astype(np.float32)
        with torch.no_grad():
            ts, tr = net(torch.from_numpy(x))
        os_, or_ = _run(model, x)
        assert os_.shape == (1, 1, h, w) and or_.shape == (1, 3, h, w)
        assert np.abs(os_ - ts.numpy()).max() < 1e-4 and np.abs(or_ - tr.numpy()).max() < 1e-4


def _upsampler(factor: int):
    """image (1,2,8,8) -> Resize to 8*factor (bilinear, constant sizes) -> out."""
    sizes = numpy_helper.from_array(np.array([1, 2, 8 * factor, 8 * factor], np.int64), "sizes")
    node = helper.make_node("Resize", ["image", "", "", "sizes"], ["out"], name="up", mode="linear",
                            coordinate_transformation_mode="half_pixel")
    g = helper.make_graph([node], "up", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 2, 8, 8])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 2, 8 * factor, 8 * factor])],
                          [sizes])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def test_a_doubling_resize_becomes_scales_and_others_are_refused():
    x = np.random.default_rng(0).normal(size=(1, 2, 8, 8)).astype(np.float32)
    m = _upsampler(2)
    ref = _run(m, x)[0]
    d = dynamic_grid(_upsampler(2))
    assert is_dynamic(d) and "sizes" not in {i.name for i in d.graph.initializer}
    assert np.array_equal(_run(d, x)[0], ref)
    assert _run(d, np.zeros((1, 2, 5, 7), np.float32))[0].shape == (1, 2, 10, 14)
    assert dynamic_grid(d) is d  # already dynamic: as it is
    with pytest.raises(ValueError, match="not x2"):
        dynamic_grid(_upsampler(3))


def test_bundle_networks_become_dynamic_and_stay_the_same(tmp_path):
    box = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
    src = synth.make_decoder_bundle(tmp_path / "b", box, zoom={"object_px": 52, "max_zoom": 2.0})
    rep = dynamic_bundle(src, tmp_path / "d")
    assert rep["decoder.onnx"]["max_abs_vs_traced"] == 0.0
    a, b = load_bundle(src), load_bundle(tmp_path / "d")
    assert not BundleNetworks(a, threads=1).dynamic and BundleNetworks(b, threads=1).dynamic
    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["networks"][0]["sha256"] == b.networks[0].sha256
    with pytest.raises(ValueError, match="new folder"):
        dynamic_bundle(src, tmp_path / "d")
