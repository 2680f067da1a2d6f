"""load_bundle refuses what it must not trust: out-of-range fields, degenerate keypoints, files
outside the bundle or not regular, ONNX external data, hostile JSON, and networks that load but
fail on a blank input. Real files, real onnxruntime sessions, one-line BundleErrors."""
import json
import os
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from tests.support import synthetic as synth
from edge.bundle import MANIFEST, BundleError, file_sha256, forbid_external_data, load_bundle, uses_external_data
from edge.infer import BundleNetworks, preprocess, session_options

SHIPPED = Path(__file__).resolve().parents[2] / "sim_inputs" / "duck" / "bundle"
H, W = 128, 160  # the tiny bundles' input


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return synth.make_bundle(tmp_path_factory.mktemp("trust") / "box")


@pytest.fixture
def root(pristine, tmp_path):
    return Path(shutil.copytree(pristine, tmp_path / "box"))


def _refused(root: Path, *parts: str, check_onnx: bool = True) -> str:
    """The one-line refusal of root; it names the bundle and contains every part."""
    with pytest.raises(BundleError) as e:
        load_bundle(root, check_onnx=check_onnx)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"bundle {root}: "), msg
    for p in parts:
        assert p in msg, msg
    return msg


def _net(out: Path, nodes: list, inits: list, in_shape=(1, 3, H, W), seg_shape=(1, 1, H, W),
         radius_shape=(1, 3, H, W), external: bool = False) -> Path:
    """A real ONNX graph image -> (seg, radius) from onnx.helper nodes."""
    graph = helper.make_graph(
        nodes, "probe", [helper.make_tensor_value_info("image", TensorProto.FLOAT, list(in_shape))],
        [helper.make_tensor_value_info("seg", TensorProto.FLOAT, list(seg_shape)),
         helper.make_tensor_value_info("radius", TensorProto.FLOAT, list(radius_shape))], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    if external:
        onnx.save_model(model, str(out), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=out.name + ".data", size_threshold=0)
    else:
        onnx.save_model(model, str(out))
    return out


def _maps(seg_value: float = 0.0) -> list:
    return [numpy_helper.from_array(np.full((1, 1, H, W), seg_value, np.float32), "seg_map"),
            numpy_helper.from_array(np.ones((1, 3, H, W), np.float32), "radius_map"),
            numpy_helper.from_array(np.zeros((), np.float32), "zero")]


def _from_scalar(src: str) -> list:
    """seg = seg_map + 0*src, radius = radius_map + 0*src."""
    return [helper.make_node("Mul", [src, "zero"], ["m0"]),
            helper.make_node("Add", ["seg_map", "m0"], ["seg"]),
            helper.make_node("Add", ["radius_map", "m0"], ["radius"])]


def _install(root: Path, net: Path) -> Path:
    """Make net the bundle's network (kp0.onnx), with its sha256 in the manifest."""
    if net != root / "kp0.onnx":
        shutil.move(net, root / "kp0.onnx")
    return synth.edit_manifest(root, lambda m: m["networks"][0].update(sha256=file_sha256(root / "kp0.onnx")))


# --- the shipped bundle and the test builders pass with margin --------------------------------

def test_shipped_bundle_loads_and_keeps_the_verified_bytes():
    b = load_bundle(SHIPPED)
    net = b.networks[0]
    assert net.model == (SHIPPED / "shared.onnx").read_bytes() and not uses_external_data(net.model)
    k, d = b.keypoints, b.diameter
    assert 0.5 * np.linalg.norm(np.cross(k[1] - k[0], k[2] - k[0])) / d ** 2 > 100 * 1e-3  # 0.12


def test_sessions_run_the_hashed_bytes_not_the_file_on_disk(root):
    b = load_bundle(root)
    rgb, _, _ = synth.render([synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)])
    x = preprocess(rgb, b.input)
    (before,) = BundleNetworks(b, threads=1).run(x)
    (root / "kp0.onnx").write_bytes(b"swapped after the check")
    (after,) = BundleNetworks(b, threads=1).run(x)
    np.testing.assert_array_equal(before.radius, after.radius)
    _refused(root, "kp0.onnx: sha256 mismatch with manifest.json networks[0].sha256")


# --- manifest fields --------------------------------------------------------------------------

@pytest.mark.parametrize("obj_id", [70000, 0, -1])
def test_obj_id_must_fit_the_u16_wire_field(root, obj_id):
    synth.edit_manifest(root, lambda m: m["object"].update(obj_id=obj_id))
    _refused(root, f"manifest.json object.obj_id must be an integer in 1..65535, got {obj_id}")


def test_obj_id_bounds_are_accepted(root):
    for obj_id in (1, 65535):
        synth.edit_manifest(root, lambda m: m["object"].update(obj_id=obj_id))
        assert load_bundle(root, check_onnx=False).obj_id == obj_id


@pytest.mark.parametrize("value", ["false", 0, None])
def test_symmetric_must_be_a_json_boolean(root, value):
    synth.edit_manifest(root, lambda m: m["object"].update(symmetric=value))
    _refused(root, "manifest.json object.symmetric must be a JSON boolean (true/false), got")


@pytest.mark.parametrize("value", [[255, 0], [256, 0, 0], [1.5, 2, 3], [True, 0, 0], "orange"])
def test_colour_must_be_three_srgb_integers(root, value):
    synth.edit_manifest(root, lambda m: m["object"].update(colour=value))
    _refused(root, "manifest.json object.colour must be")


def test_colour_is_optional_and_read(root):
    assert load_bundle(root, check_onnx=False).colour is None
    synth.edit_manifest(root, lambda m: m["object"].update(colour=[230, 140, 80]))
    b = load_bundle(root, check_onnx=False)
    assert b.colour == (230, 140, 80) and "colour 230,140,80" in b.summary()


def test_other_fields_refuse_booleans_and_strings(root):
    synth.edit_manifest(root, lambda m: m["networks"][0].update(keypoints=[True, 1, 2]))
    _refused(root, "manifest.json networks[0].keypoints must be indices")
    synth.edit_manifest(root, lambda m: (m["networks"][0].update(keypoints=[0, 1, 2]), m.update(keypoints=[[0, 0, "1"]] * 3)))
    _refused(root, "manifest.json keypoints[0] must be a list of 3 numbers")
    synth.edit_manifest(root, lambda m: (m.update(keypoints=synth.keypoints_of().tolist()), m["units"].update(radius=["dm"])))
    _refused(root, "manifest.json units.radius must be a string")


def _collinear(m):
    k = np.asarray(m["keypoints"])
    m["keypoints"] = [k[0].tolist(), k[1].tolist(), (0.5 * (k[0] + k[1])).tolist()]


def _coincident(m):
    m["keypoints"][2] = list(m["keypoints"][0])


@pytest.mark.parametrize("edit", [_collinear, _coincident])
def test_degenerate_keypoint_triangle_is_refused(root, edit):
    synth.edit_manifest(root, edit)
    _refused(root, "manifest.json keypoints are collinear or coincident: triangle area", "need >= 0.001")


def test_keypoints_far_from_the_model_are_refused(root):
    synth.edit_manifest(root, lambda m: m["keypoints"][1].__setitem__(0, 1.0))  # 1 m away from a 11 cm box
    _refused(root, "manifest.json keypoints[1] is", "diameters from the model points' centre (at most 3)")


@pytest.mark.parametrize("thr", [1e-300, 0.0, 0.995, float("nan")])
def test_seg_threshold_must_be_sensible(root, thr):
    synth.edit_manifest(root, lambda m: m.update(seg_threshold=thr))
    _refused(root, "manifest.json seg_threshold must be in [0.01, 0.99], got")


@pytest.mark.parametrize("key, value, why", [
    ("mean", [float("nan"), 0.4, 0.4], "manifest.json input.mean must be finite"),
    ("std", [0.2, float("nan"), 0.2], "manifest.json input.std must be finite"),
    ("std", [0.2, float("inf"), 0.2], "manifest.json input.std must be finite"),
    ("std", [0.2, 0.0, 0.2], "manifest.json input.std must be > 0"),
    ("mean", [0.4, 0.4], "manifest.json input.mean must be a list of 3 numbers"),
])
def test_normalisation_must_be_finite(root, key, value, why):
    synth.edit_manifest(root, lambda m: m["input"].update({key: value}))
    _refused(root, why)


def test_input_size_is_bounded(root):
    synth.edit_manifest(root, lambda m: m["input"].update(width=1 << 20))
    _refused(root, "manifest.json input sizes must be in 1..4096")


def test_input_channels_default_to_rgb_and_unknown_ones_are_refused(root):
    m = json.loads((SHIPPED / MANIFEST).read_text())
    assert load_bundle(SHIPPED, check_onnx=False).input.channels == m["input"].get("channels", "rgb")
    assert "channels" not in json.loads((root / MANIFEST).read_text())["input"]  # absent: rgb
    assert load_bundle(root).input.num_channels == 3
    synth.edit_manifest(root, lambda m: m["input"].update(channels="rgbd"))
    _refused(root, "manifest.json input.channels must be one of rgb, rgbn, rgbns, got 'rgbd'", check_onnx=False)
    synth.edit_manifest(root, lambda m: m["input"].update(channels=6))
    _refused(root, "manifest.json input.channels must be a string, got 6", check_onnx=False)


def test_input_channels_must_match_the_networks_input(root, tmp_path):
    synth.edit_manifest(root, lambda m: m["input"].update(channels="rgbn"))  # a 3-channel network
    _refused(root, "kp0.onnx: input shape [1, 3, 128, 160] != [1, 6, 128, 160] (manifest.json input.channels 'rgbn'")
    n = synth.make_normals_bundle(tmp_path / "n")
    assert load_bundle(n).input.num_channels == 6
    synth.edit_manifest(n, lambda m: m["input"].pop("channels"))  # a 6-channel network read as rgb
    _refused(n, "kp0.onnx: input shape [1, 6, 128, 160] != [1, 3, 128, 160] (manifest.json input.channels 'rgb'")


# --- files: inside the bundle, regular, read once ---------------------------------------------

def test_symlink_leaving_the_bundle_is_refused(root, tmp_path):
    outside = tmp_path / "elsewhere.npy"
    shutil.move(root / "model_points.npy", outside)
    (root / "model_points.npy").symlink_to(outside)  # same bytes, same sha256
    _refused(root, "manifest.json model_points.file 'model_points.npy' resolves outside the bundle folder")


def test_symlink_inside_the_bundle_is_allowed(root):
    (root / "data").mkdir()
    shutil.move(root / "model_points.npy", root / "data" / "points.npy")
    (root / "model_points.npy").symlink_to(Path("data") / "points.npy")
    assert len(load_bundle(root, check_onnx=False).model_points) > 3


def test_manifest_symlinked_from_outside_is_refused(root, tmp_path):
    shutil.move(root / MANIFEST, tmp_path / "m.json")
    (root / MANIFEST).symlink_to(tmp_path / "m.json")
    _refused(root, "manifest.json resolves outside the bundle folder")


@pytest.mark.parametrize("name", ["../box/kp0.onnx", "/etc/hostname", ""])
def test_file_names_must_be_relative_and_inside(root, name):
    synth.edit_manifest(root, lambda m: m["networks"][0].update(file=name))
    _refused(root, f"manifest.json networks[0].file {name!r} must be a relative name inside the bundle")


@pytest.mark.parametrize("name", [MANIFEST, "model_points.npy", "kp0.onnx"])
def test_fifo_is_refused_without_blocking(root, name):
    (root / name).unlink()
    os.mkfifo(root / name)  # nobody writes: an open() for reading would block for ever
    _refused(root, f"{name}", "is a FIFO, not a regular file")


def test_folder_in_place_of_a_file_is_refused(root):
    (root / "kp0.onnx").unlink()
    (root / "kp0.onnx").mkdir()
    _refused(root, "kp0.onnx (manifest.json networks[0].file): is a directory, not a regular file")


def test_huge_manifest_is_refused(root):
    synth.edit_manifest(root, lambda m: m["training"].update(note="x" * (1 << 20)))
    _refused(root, ": manifest.json:", "bytes, over the 1048576-byte cap")


def test_deeply_nested_manifest_is_refused_not_a_traceback(root):
    (root / MANIFEST).write_text("[" * 100000)
    _refused(root, "manifest.json: not valid JSON: nested too deeply")
    (root / MANIFEST).write_text('{"training": ' + "[" * 40 + "]" * 40 + "}")
    _refused(root, "manifest.json nests deeper than 32 levels")


# --- ONNX external data -----------------------------------------------------------------------

@pytest.mark.parametrize("check_onnx", [True, False])
def test_external_data_network_is_refused(root, tmp_path, check_onnx):
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1)] + _from_scalar("m")
    _install(root, _net(tmp_path / "kp0.onnx", nodes, _maps(), external=True))
    shutil.move(tmp_path / "kp0.onnx.data", root / "kp0.onnx.data")
    # the weights file is not covered by the .onnx sha256: tampering with it must not pass
    data = bytearray((root / "kp0.onnx.data").read_bytes())
    data[-4:] = np.float32(7.0).tobytes()
    (root / "kp0.onnx.data").write_bytes(bytes(data))
    _refused(root, "kp0.onnx: uses ONNX external data", "re-export with external_data=False",
             check_onnx=check_onnx)


def test_sessions_never_read_external_data_from_the_working_directory(tmp_path, monkeypatch):
    import onnxruntime as ort

    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1)] + _from_scalar("m")
    model = _net(tmp_path / "ext.onnx", nodes, _maps(), external=True).read_bytes()
    monkeypatch.chdir(tmp_path)  # where ext.onnx.data is: onnxruntime alone loads it from bytes
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    forbid_external_data(so)
    with pytest.raises(Exception, match="[Ee]xternal data"):
        ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    with pytest.raises(Exception):  # the runtime's options carry the same guard
        ort.InferenceSession(model, session_options(1), providers=["CPUExecutionProvider"])


def test_external_data_is_found_in_node_attributes_too(tmp_path):
    const = helper.make_node("Constant", [], ["seg_map"], value=numpy_helper.from_array(
        np.zeros((1, 1, H, W), np.float32), "c"))
    nodes = [const, helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1)] + _from_scalar("m")
    inits = _maps()[1:]
    plain = _net(tmp_path / "plain.onnx", nodes, inits)
    assert not uses_external_data(plain.read_bytes())
    model = onnx.load(str(plain))
    onnx.save_model(model, str(tmp_path / "attr.onnx"), save_as_external_data=True, all_tensors_to_one_file=True,
                    location="attr.data", size_threshold=0, convert_attribute=True)
    assert uses_external_data((tmp_path / "attr.onnx").read_bytes())


def test_network_file_that_is_not_onnx_is_refused(root):
    (root / "kp0.onnx").write_bytes(b"hello, not a protobuf")
    _install(root, root / "kp0.onnx")
    _refused(root, "kp0.onnx: not an ONNX model", check_onnx=False)


# --- networks that load but do not run --------------------------------------------------------

def test_network_that_fails_at_run_time_is_refused_at_load(root, tmp_path):
    shape = numpy_helper.from_array(np.array([7, -1], np.int64), "shape")  # 3*128*160 is not a multiple of 7
    nodes = [helper.make_node("Reshape", ["image", "shape"], ["r"]),
             helper.make_node("ReduceMean", ["r"], ["m"], keepdims=0)] + _from_scalar("m")
    _install(root, _net(tmp_path / "bad.onnx", nodes, _maps() + [shape], in_shape=(1, 3, "h", "w")))
    _refused(root, "kp0.onnx: fails on a blank 160x128 input (", "Reshape")
    assert load_bundle(root, check_onnx=False).networks[0].file.name == "kp0.onnx"  # only the run finds it


def test_control_network_of_the_same_kind_loads(root, tmp_path):
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1)] + _from_scalar("m")
    _install(root, _net(tmp_path / "ok.onnx", nodes, _maps(), in_shape=(1, 3, "h", "w")))
    assert load_bundle(root).networks[0].input_name == "image"


def test_outputs_smaller_than_the_resize_area_are_refused_at_load(root, tmp_path):
    # declared (1,1,h,w): only running it shows the maps are half the resize area
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["m0"]),
             helper.make_node("Add", ["seg_map", "m0"], ["seg_full"]),
             helper.make_node("Add", ["radius_map", "m0"], ["radius_full"])]
    nodes += [helper.make_node("AveragePool", [o + "_full"], [o], kernel_shape=[2, 2], strides=[2, 2])
              for o in ("seg", "radius")]
    _install(root, _net(tmp_path / "half.onnx", nodes, _maps(), seg_shape=(1, 1, "h", "w"),
                        radius_shape=(1, 3, "h", "w")))
    _refused(root, "kp0.onnx: on a blank input, seg output shape (1, 1, 64, 80), expected (1,1,>=120,>=160)")


def test_seg_that_is_not_a_probability_is_refused(root, tmp_path):
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1)] + _from_scalar("m")
    _install(root, _net(tmp_path / "logit.onnx", nodes, _maps(seg_value=5.0)))
    _refused(root, "kp0.onnx: seg output 5..5 on a blank input is not a probability in [0, 1]")


# --- the verify command reports the refusal ---------------------------------------------------

def test_verify_command_reports_the_refusal(root, capsys):
    from export import verify

    synth.edit_manifest(root, lambda m: m["object"].update(obj_id=70000))
    assert verify.main([str(root)]) == 1
    out = capsys.readouterr().out
    assert out == (f"INVALID: bundle {root}: manifest.json object.obj_id must be an integer in 1..65535, "
                   f"got 70000\n")


@pytest.mark.parametrize("section, why", [({"min_confidence": 1.5}, "confidence.min_confidence must be in [0, 1]"),
                                          ({"min_confidence": "high"}, "confidence.min_confidence"),
                                          (0.9, "confidence must be an object")])
def test_the_ok_threshold_must_be_sensible(root, section, why):
    _refused(synth.edit_manifest(root, lambda m: m.__setitem__("confidence", section)), why, check_onnx=False)


def test_the_bundle_threshold_applies_unless_the_config_sets_one(root):
    from edge.estimator import DEFAULT_MIN_CONFIDENCE, EstimatorConfig, ok_threshold

    assert load_bundle(root, check_onnx=False).min_confidence is None
    assert ok_threshold(load_bundle(root, check_onnx=False), EstimatorConfig()) == DEFAULT_MIN_CONFIDENCE
    b = load_bundle(synth.edit_manifest(root, lambda m: m.__setitem__("confidence", {"min_confidence": 0.93})), check_onnx=False)
    assert b.min_confidence == 0.93 and "ok threshold 0.930" in b.summary()
    assert ok_threshold(b, EstimatorConfig()) == 0.93
    assert ok_threshold(b, EstimatorConfig(min_confidence=0.5)) == 0.5
    # a target precision not reached on the held-out frames: no confidence makes a pose ok
    b = load_bundle(synth.edit_manifest(root, lambda m: m.__setitem__("confidence", {"min_confidence": 1.0, "reached": False})),
                    check_onnx=False)
    assert b.min_confidence == float("inf") and "ok threshold not reached" in b.summary()
    assert ok_threshold(b, EstimatorConfig()) == float("inf") and ok_threshold(b, EstimatorConfig(min_confidence=0.9)) == 0.9
    _refused(synth.edit_manifest(root, lambda m: m.__setitem__("confidence", {"min_confidence": 1.0, "reached": 0})),
             "confidence.reached", check_onnx=False)
