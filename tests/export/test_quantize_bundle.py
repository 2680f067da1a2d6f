import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="torch (the train extra) is not installed")
onnx = pytest.importorskip("onnx", reason="onnx is not installed")

from edge.bundle import INPUT_CHANNELS, BundleError, load_bundle, write_manifest  # noqa: E402
from export import verify  # noqa: E402
from export.bundle_writer import write_bundle  # noqa: E402
from export.gate import compare  # noqa: E402
from export.onnx_export import ort_forward, ort_session  # noqa: E402
from export.quantize import gate_frames, head_nodes, quantize_all  # noqa: E402

SIZE = dict(height=64, width=64)


@pytest.fixture(scope="module")
def quantized(trained_work):
    reps = quantize_all(trained_work, calibration=8, **SIZE)
    return trained_work, reps


def test_quantize_writes_int8_and_a_verdict(quantized):
    work, reps = quantized
    (r,) = reps
    q = work / "onnx" / "shared.int8.onnx"
    m = onnx.load(str(q))
    ops = {n.op_type for n in m.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops  # QDQ format
    zp = [i for i in m.graph.initializer if i.name.endswith("_zero_point")]
    assert any(i.data_type == onnx.TensorProto.UINT8 for i in zp)  # uint8 activations
    assert any(i.data_type == onnx.TensorProto.INT8 for i in zp)  # int8 weights
    g = r["gate"]
    assert r["ship"] == ("int8" if g["passed"] else "fp32")
    assert np.isfinite(g["radius_increase"]) and 0 <= g["mask_iou_vs_fp32"] <= 1
    saved = json.loads((work / "onnx" / "shared.quant.json").read_text())
    assert saved["ship"] == r["ship"] and saved["fp32_nodes"]  # the head stays fp32


def test_gate_passes_identity_and_catches_a_broken_model(quantized, tmp_path):
    work, _ = quantized
    summary = json.loads((work / "nets" / "shared" / "summary.json").read_text())
    frames = gate_frames(work, summary, **SIZE)
    fp32 = ort_forward(ort_session(work / "onnx" / "shared.fp32.onnx"))
    same = compare(fp32, fp32, frames)
    assert same["passed"] and same["radius_increase"] == 0 and same["mask_iou_vs_fp32"] == 1
    # break the int8 model: flip and scale the fp32 head's weights
    m = onnx.load(str(work / "onnx" / "shared.int8.onnx"))
    heads = set(head_nodes(m))
    conv = next(n for n in m.graph.node if n.name in heads and n.op_type == "Conv")
    w = next(i for i in m.graph.initializer if i.name == conv.input[1])
    arr = onnx.numpy_helper.to_array(w) * -3.0
    w.CopyFrom(onnx.numpy_helper.from_array(arr.astype(np.float32), w.name))
    onnx.save(m, str(tmp_path / "broken.onnx"))
    bad = compare(fp32, ort_forward(ort_session(tmp_path / "broken.onnx")), frames)
    assert not bad["passed"] and bad["reasons"]


@pytest.fixture(scope="module")
def bundle_dir(quantized, tmp_path_factory):
    work, _ = quantized
    out = tmp_path_factory.mktemp("bundle") / "square"
    write_bundle(work, out, width=64, height=64, resize_width=64, resize_height=48)
    return out


def test_written_bundle_loads_and_verifies(bundle_dir, capsys):
    b = load_bundle(bundle_dir)
    assert b.name == "square" and len(b.networks) == 1 and b.networks[0].keypoints == (0, 1, 2)
    m = json.loads((bundle_dir / "manifest.json").read_text())
    q = m["quantization"]["networks"]["shared"]
    assert q["shipped"] == b.networks[0].precision and "radius_increase" in q
    assert m["training"]["networks"]["shared"]["minutes_per_epoch"] is not None
    assert m["training"]["layout"] == "shared"
    assert m["input"]["channels"] == "rgb" and b.input.num_channels == 3
    assert verify.main([str(bundle_dir)]) == 0
    assert capsys.readouterr().out.startswith("OK")
    # shipped for any multiple-of-32 grid (the zoom pass's small one); the work folder keeps the traced graph
    from edge.infer import BundleNetworks

    assert BundleNetworks(b, threads=1).dynamic
    x = np.zeros((1, 3, 96, 64), np.float32)
    out = BundleNetworks(b, threads=1).sessions[0].session.run(None, {"image": x})
    assert all(o.shape[2:] == (96, 64) for o in out)


def test_bundle_zoom_target_comes_from_the_training_frames(quantized, bundle_dir, tmp_path):
    from export.bundle_writer import auto_zoom_px
    from export.dataset import load_cache, object_sides

    work, _ = quantized
    b = load_bundle(bundle_dir)
    sides = object_sides(load_cache(work / "cache").mask)
    assert b.zoom is not None and b.zoom.object_px == auto_zoom_px(work) > 0
    assert sides.min() <= b.zoom.object_px <= sides.max() and b.zoom.max_zoom == 2.0
    out = tmp_path / "nozoom"
    write_bundle(work, out, width=64, height=64, resize_width=64, resize_height=48, zoom_px=0)
    assert load_bundle(out).zoom is None


def test_the_parts_known_colour_goes_into_the_manifest(quantized, tmp_path):
    work, _ = quantized
    w = Path(shutil.copytree(work, tmp_path / "work"))
    obj = json.loads((w / "object.json").read_text())
    plain = json.loads((_bundle_of(w, tmp_path / "a") / "manifest.json").read_text())
    assert "colour" not in obj and "colour" not in plain["object"]
    (w / "object.json").write_text(json.dumps(dict(obj, colour=[230, 140, 80])))
    assert load_bundle(_bundle_of(w, tmp_path / "b")).colour == (230, 140, 80)


def _bundle_of(work, out):
    write_bundle(work, out, width=64, height=64, resize_width=64, resize_height=48, zoom_px=0)
    return out


def _copy(src, tmp_path):
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    return dst


def test_verify_refuses_tampered_network(bundle_dir, tmp_path, capsys):
    b = _copy(bundle_dir, tmp_path)
    f = b / "shared.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    assert verify.main([str(b)]) == 1
    assert "sha256 mismatch" in capsys.readouterr().out


def test_verify_refuses_missing_file(bundle_dir, tmp_path, capsys):
    b = _copy(bundle_dir, tmp_path)
    (b / "model_points.npy").unlink()
    assert verify.main([str(b)]) == 1
    assert "no such file" in capsys.readouterr().out


def test_verify_refuses_inconsistent_manifest(bundle_dir, tmp_path, capsys):
    b = _copy(bundle_dir, tmp_path)
    m = json.loads((b / "manifest.json").read_text())
    m["networks"][0]["keypoints"] = [0, 1]  # keypoint 2 predicted by no network
    write_manifest(b, m)
    assert verify.main([str(b)]) == 1
    assert "each keypoint exactly once" in capsys.readouterr().out
    m["networks"][0]["keypoints"] = [0, 1, 2]
    m["radius_scale"] = 0.01  # says cm while units say dm
    write_manifest(b, m)
    with pytest.raises(BundleError, match="radius_scale"):
        load_bundle(b)


@pytest.mark.slow
def test_per_keypoint_layout_bundle(tmp_path, work_factory):
    from export.onnx_export import export_all
    from export.train import TrainConfig, train_all

    w = work_factory(tmp_path / "w", n=12)
    cfg = TrainConfig(epochs=1, batch=4, crop=32, val_fraction=0.25)
    sums = train_all(w, "per_keypoint", cfg, width=0.125, progress=False)
    assert [s["keypoints"] for s in sums] == [[0], [1], [2]]
    export_all(w, **SIZE)
    out = tmp_path / "bundle"
    write_bundle(w, out, prefer="fp32", width=64, height=64, resize_width=64, resize_height=48)
    b = load_bundle(out)
    assert [n.keypoints for n in b.networks] == [(0,), (1,), (2,)]
    assert all(n.precision == "fp32" for n in b.networks)


@pytest.mark.parametrize("kind", ["rgbn", "rgbns"])
def test_depth_input_work_folder_to_a_bundle_the_edge_feeds(tmp_path, work_factory, kind):
    from edge.estimator import ERROR, Estimator, EstimatorConfig
    from export.dataset import load_cache
    from export.onnx_export import export_all
    from export.quantize import calibration_inputs
    from export.train import TrainConfig, train_all

    w = work_factory(tmp_path / "w", n=12)
    cfg = TrainConfig(epochs=1, batch=4, crop=32, val_fraction=0.25)
    (s,) = train_all(w, "shared", cfg, width=0.125, progress=False, input=kind)
    (e,) = export_all(w, **SIZE)
    assert e["input"] == kind and e["parity_max_abs"] < 1e-3
    (q,) = quantize_all(w, calibration=4, **SIZE)
    assert q["input"] == kind and np.isfinite(q["gate"]["radius_increase"])
    # calibration and gate see what the edge feeds: colour, then the depth channels, padded to the export size
    cal = calibration_inputs(w, 2, 64, 64, s["held_out"], channels=kind)
    frames = gate_frames(w, s, **SIZE)
    assert cal[0].shape == frames[0].image.shape == (1, INPUT_CHANNELS[kind], 64, 64)
    assert np.abs(frames[0].image[0, 3:, :48]).max() > 0.9 and not frames[0].image[0, :, 48:].any()
    out = tmp_path / "bundle"
    m = write_bundle(w, out, width=64, height=64, resize_width=64, resize_height=48, zoom_px=0)
    assert m["input"]["channels"] == kind and m["networks"][0]["architecture"]["input"] == kind
    b = load_bundle(out)
    assert b.input.channels == kind and b.input.num_channels == INPUT_CHANNELS[kind]
    cache = load_cache(w / "cache")
    est = Estimator([b], EstimatorConfig(threads=1))
    est.warm_up()
    (r,) = est.estimate(cache.rgb[0], cache.depth_m(0), cache.K[0])
    assert r.status != ERROR, r.reason


def test_a_bundle_of_mixed_inputs_is_refused():
    from export.bundle_writer import input_channels

    assert input_channels([{"name": "a", "net_config": {}}]) == "rgb"  # summaries before the field
    with pytest.raises(ValueError, match="same input"):
        input_channels([{"name": "a", "net_config": {"input": "rgb"}}, {"name": "b", "net_config": {"input": "rgbn"}}])
