"""export.requantize: a QDQ network folds back to the float graph it computes, and quantizes again."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.quantize import quantize_int8
from export.requantize import fold_qdq


def _conv_net(path, seed=0):
    """image (1,3,16,16) -> Conv 3x3 -> Relu -> Conv 3x3 -> Relu -> Conv 1x1 -> out (1,4,16,16)."""
    rng = np.random.default_rng(seed)
    inits, nodes, x = [], [], "image"
    for i, (cin, cout, k) in enumerate([(3, 8, 3), (8, 8, 3), (8, 4, 1)]):
        w = numpy_helper.from_array(rng.normal(0, 0.4, (cout, cin, k, k)).astype(np.float32), f"w{i}")
        b = numpy_helper.from_array(rng.normal(0, 0.1, cout).astype(np.float32), f"b{i}")
        inits += [w, b]
        nodes.append(helper.make_node("Conv", [x, f"w{i}", f"b{i}"], [f"c{i}"], name=f"conv{i}", pads=[k // 2] * 4))
        x = f"c{i}"
        if i < 2:
            nodes.append(helper.make_node("Relu", [x], [f"r{i}"], name=f"relu{i}"))
            x = f"r{i}"
    nodes.append(helper.make_node("Identity", [x], ["out"], name="out"))
    g = helper.make_graph(nodes, "net", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 16, 16])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, 16, 16])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return path


def _run(model_or_path, x):
    data = model_or_path.SerializeToString() if isinstance(model_or_path, onnx.ModelProto) else str(model_or_path)
    return ort.InferenceSession(data, providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]


@pytest.mark.parametrize("reduce_range", [False, True])
def test_folding_gives_the_int8_network_without_its_rounding(tmp_path, reduce_range):
    rng = np.random.default_rng(1)
    calib = [rng.uniform(-1, 1, (1, 3, 16, 16)).astype(np.float32) for _ in range(16)]
    fp32 = _conv_net(tmp_path / "net.onnx")
    q = tmp_path / "net.int8.onnx"
    quantize_int8(fp32, q, calib, keep_head_fp32=False, reduce_range=reduce_range)
    folded = fold_qdq(onnx.load(str(q)))
    assert not {n.op_type for n in folded.graph.node} & {"QuantizeLinear", "DequantizeLinear"}
    assert "Clip" in {n.op_type for n in folded.graph.node}  # the removed Relus, as uint8 ranges
    x = calib[3]
    ref, f, i8 = _run(fp32, x), _run(folded, x), _run(q, x)
    scale = float(np.abs(ref).max())
    # folded = INT8 weights in float: as close to the fp32 net as the weight rounding allows
    assert np.abs(f - ref).max() < 0.05 * scale
    if reduce_range:
        # 7-bit weights cannot saturate the int16 pair sums of CPUs without VNNI, so on every
        # CPU the INT8 net is within its activation rounding of the folded one (8-bit weights:
        # 19% of the output range off on an AVX2-only CPU)
        assert np.abs(i8 - f).max() < 0.08 * scale
    # folding again after re-quantizing the folded graph stays in the same place
    f2 = tmp_path / "folded.onnx"
    onnx.save(folded, str(f2))
    q2 = tmp_path / "again.int8.onnx"
    quantize_int8(f2, q2, calib, keep_head_fp32=False)
    assert np.abs(_run(q2, x) - ref).max() < 0.1 * scale


def test_a_graph_that_is_not_qdq_is_refused(tmp_path):
    m = onnx.load(str(_conv_net(tmp_path / "net.onnx")))
    s = numpy_helper.from_array(np.array(0.1, np.float32), "s")
    z = numpy_helper.from_array(np.array(0, np.uint8), "z")
    m.graph.initializer.extend([s, z])
    dq = helper.make_node("DequantizeLinear", ["c2", "s", "z"], ["dq"], name="stray")
    m.graph.node.append(dq)
    with pytest.raises(ValueError, match="stray.*not a QuantizeLinear"):
        fold_qdq(m)
