"""The shipped demo bundle: it verifies, and the evaluation runs on the recorded scenes."""
from pathlib import Path

import pytest

from edge.bundle import load_bundle

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "sim_inputs" / "duck" / "bundle"
SCENE = ROOT / "sim_inputs" / "duck" / "000002"


@pytest.fixture(scope="module")
def shipped():
    if not (BUNDLE / "manifest.json").is_file() or not SCENE.is_dir():
        pytest.skip("demo bundle or scenes not in this checkout")
    return load_bundle(BUNDLE)


def test_shipped_bundle_is_small_and_int8(shipped):
    assert shipped.name == "duck" and all(n.precision == "int8" for n in shipped.networks)
    assert all(n.file.stat().st_size < 8e6 for n in shipped.networks)
    m = shipped.manifest
    assert m["quantization"]["networks"]["shared"]["shipped"] == "int8"
    assert m["training"]["networks"]["shared"]["minutes_per_epoch"] > 0


def test_evaluation_runs_and_exact_radii_recover_the_pose(shipped):
    from export.evaluate import evaluate_scene

    r = evaluate_scene(BUNDLE, SCENE, threads=1, limit=2, oracle=True)
    assert r["frames"] == 2 and 0 <= r["add_accuracy"] <= 1 and r["precision"] == ["int8"]
    o = r["oracle"]
    # the bundle's segmentation + exact radii through voting and Horn: the pose is right
    assert o["frames"] == 2 and o["mask_iou"] > 0.5
    assert o["add_accuracy_exact_radii_predicted_mask"] == 1.0


def test_accuracy_by_object_and_visibility_band():
    from edge.scoring import Target
    from export.evaluate import by_visibility

    ts = [Target(1, 0.001, True, visib_fract=0.9), Target(1, 0.05, False, visib_fract=0.6),
          Target(1, 0.002, True, visib_fract=0.4), Target(2, 0.001, True, visib_fract=1.0),
          Target(2, float("inf"), False, visib_fract=0.1), Target(2, 0.001, True)]
    d = by_visibility(ts)
    assert d["1"]["visib >= 0.5"] == {"n": 2, "right": 1, "accuracy": 0.5}
    assert d["1"]["visib 0.3-0.5"]["accuracy"] == 1.0
    assert d["2"]["visib >= 0.5"]["n"] == 1 and d["2"]["visib < 0.3"]["right"] == 0  # unknown visib left out


def test_a_bundle_of_several_objects_is_scored_per_object(tmp_path):
    """A schema-2 bundle: every object estimated and scored by obj_id; the oracle is single-object only."""
    import numpy as np

    from export.evaluate import evaluate_scene
    from tests.support import scenes, synthetic as synth

    other = synth.Box(synth.EXTENT, synth.rotation(-0.3, 0.4, 1.1), np.array([-0.13, 0.03, 0.55]), obj_id=2)
    multi = synth.make_multi_bundle(tmp_path / "two", [(scenes.BOX, "a", None), (other, "b", None)],
                                    [scenes.BOX, other])
    scene = scenes.write_box_scene(tmp_path / "scene", n=2)  # obj_id 1 only
    r = evaluate_scene(multi, scene, threads=1)
    assert r["frames"] == 2 and r["add_accuracy"] == 1.0 and list(r["by_visibility"]) == ["1"]
    assert r["false_positives"] == 2  # object 2 posed in a scene without it, once per frame
    with pytest.raises(ValueError, match="single-object"):
        evaluate_scene(multi, scene, oracle=True)
