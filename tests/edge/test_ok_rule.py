"""The ok rule (Estimator.distrust): enough scene points on the posed model, and the pose explains
the surface it would show and shows enough of it. A patch of the object fits wrong poses as well as
the right one, so agreement alone trusted wrong poses on occluded scenes."""
import numpy as np
import pytest

from edge import metrics, register
from edge.bundle import load_bundle
from edge.estimator import Estimator, EstimatorConfig
from tests.support import synthetic as synth

K = synth.K_DEFAULT
BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)


def _frame(boxes):
    rgb, depth, _ = synth.render(boxes)
    return rgb, depth.astype(np.float32) / 1000


def _board(dx: float) -> synth.Box:
    """A thin board in front of BOX, hiding more of it the larger dx (0: about 56% hidden)."""
    return synth.Box(np.array([0.2, 0.2, 0.01]), np.eye(3), np.array([-0.08 + dx, -0.01, 0.42]))


def test_a_mostly_hidden_pose_is_not_ok_even_when_right(tmp_path):
    boxes = [BOX, _board(0.01)]  # about 29% of the box in view
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, which=0))
    rgb, d = _frame(boxes)
    r = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9)).estimate(rgb, d, K)[0]
    assert metrics.adi(r.R, r.t, BOX.R, BOX.t, b.model_points) < 0.05 * b.diameter  # right, though the patch in view lets the refinement slide
    assert r.status == "low_confidence" and "camera-facing surface is in view" in r.reason
    assert r.visible < 0.4 and r.coverage > 0.9
    lenient = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9, ok_min_visible=0.2)).estimate(rgb, d, K)[0]
    assert lenient.status == "ok" and lenient.reason == ""
    # about half hidden: not ok by default (0.5), ok for a cell that accepts 40%
    boxes = [BOX, _board(0.0)]
    b = load_bundle(synth.make_bundle(tmp_path / "c", boxes, which=0))
    r = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9)).estimate(*_frame(boxes), K)[0]
    assert r.status == "low_confidence" and 0.4 < r.visible < 0.5
    r = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9, ok_min_visible=0.4)).estimate(*_frame(boxes), K)[0]
    assert r.status == "ok"
    # less hidden: ok
    boxes = [BOX, _board(-0.02)]
    b = load_bundle(synth.make_bundle(tmp_path / "d", boxes, which=0))
    r = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9)).estimate(*_frame(boxes), K)[0]
    assert r.status == "ok" and r.visible > 0.5


def test_a_pose_that_explains_part_of_its_surface_is_not_ok(tmp_path):
    # the network segments the left half of the box only: every segmented point lies on the posed
    # model (agreement ~1), but half the surface the pose shows has no segmented point near it
    seg, _ = synth.baked_maps([BOX], 0, K, synth.keypoints_of())
    cut = int(np.median(np.nonzero(seg > 0.5)[1]))
    keep = np.zeros(seg.shape, bool)
    keep[:, :cut] = True
    b = load_bundle(synth.make_bundle(tmp_path / "b", [BOX], seg_keep=keep))
    rgb, d = _frame([BOX])
    for mode in ("off", "auto"):  # the registration of the half finds no pose the rule trusts either
        r = Estimator([b], EstimatorConfig(threads=1, register=mode)).estimate(rgb, d, K)[0]
        assert r.confidence > 0.99 and r.coverage < 0.9, mode
        assert r.status == "low_confidence" and "a partial fit" in r.reason, mode
        assert r.registered == (mode == "auto")
    off = Estimator([b], EstimatorConfig(threads=1, register="off", ok_min_coverage=0.5)).estimate(rgb, d, K)[0]
    assert off.status == "ok" and metrics.adi(off.R, off.t, BOX.R, BOX.t, b.model_points) < 0.02 * b.diameter
    # the whole box segmented: ok, and nothing registered
    whole = load_bundle(synth.make_bundle(tmp_path / "w", [BOX]))
    r = Estimator([whole], EstimatorConfig(threads=1)).estimate(rgb, d, K)[0]
    assert r.status == "ok" and not r.registered and r.coverage > 0.95 and r.visible > 0.9


def test_the_rule_names_the_first_figure_that_fails(tmp_path):
    b = load_bundle(synth.make_bundle(tmp_path / "b", [BOX]))
    est = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.95))
    obj = est.objects[0]
    assert est.distrust(obj, 0.96, 0.95, 0.5) == ""
    assert "(< 95.0%)" in est.distrust(obj, 0.94, 0.1, 0.1)
    assert "explain 85%" in est.distrust(obj, 0.96, 0.85, 0.1) and "(< 90%)" in est.distrust(obj, 0.96, 0.85, 0.1)
    assert "30% of the posed model's camera-facing surface" in est.distrust(obj, 0.96, 0.95, 0.3)
    obj.min_confidence = float("inf")  # the bundle's threshold was not reached: nothing is ok
    assert "not reached" in est.distrust(obj, 1.0, 1.0, 1.0)


@pytest.mark.parametrize("key", ["ok_min_coverage", "ok_min_visible", "ok_max_flush", "refine"])
def test_the_floors_are_config_keys(tmp_path, key):
    from edge import config as C

    assert C.SPEC[f"estimator.{key}"].default == getattr(EstimatorConfig(), key)
    f = tmp_path / "cell.toml"
    f.write_text(f"[estimator]\n{key} = 1.5\n")
    with pytest.raises(C.ConfigError, match=f"estimator.{key}"):
        C.resolve(f, {})


def test_no_refine_on_the_command_line():
    import argparse

    from edge.app import add_estimator_options, estimator_config

    p = argparse.ArgumentParser()
    add_estimator_options(p)
    assert estimator_config(p.parse_args([])).refine
    assert not estimator_config(p.parse_args(["--no-refine"])).refine


def test_an_ok_pose_the_scene_supports_another_way_is_not_ok(tmp_path, monkeypatch):
    # a box turned half about an axis shows the same surface: declared asymmetric, its right pose
    # has a rival as well supported, 0.1 d or more away; declared symmetric, the rival is the same pose
    b = load_bundle(synth.make_bundle(tmp_path / "b", [BOX], symmetric=False))
    rgb, d = _frame([BOX])
    plain = Estimator([b], EstimatorConfig(threads=1, ok_unique=False)).estimate(rgb, d, K)[0]
    assert plain.status == "ok" and plain.rival == 0.0
    r = Estimator([b], EstimatorConfig(threads=1)).estimate(rgb, d, K)[0]
    assert metrics.add(r.R, r.t, BOX.R, BOX.t, b.model_points) < 0.02 * b.diameter  # the pose stays
    assert r.status == "low_confidence" and "fits the scene as well" in r.reason and r.rival > 0.1 * b.diameter
    # with no spread starts the registration only refines the pose itself: the pose's turns about
    # the model's axes (edge.register.turned_rival) find the rival
    hint_only = Estimator([b], EstimatorConfig(threads=1, register_starts=0))
    r = hint_only.estimate(rgb, d, K)[0]
    assert r.status == "low_confidence" and "fits the scene as well" in r.reason and r.rival > 0.1 * b.diameter
    with monkeypatch.context() as m:
        m.setattr(register, "turned_rival", lambda *a, **k: (0.0, 0.0))
        assert hint_only.estimate(rgb, d, K)[0].status == "ok"
    sym = load_bundle(synth.make_bundle(tmp_path / "s", [BOX]))
    r = Estimator([sym], EstimatorConfig(threads=1)).estimate(rgb, d, K)[0]
    assert r.status == "ok" and r.rival == 0.0


def test_a_pose_is_not_ok_when_another_blob_fits_the_object_as_well(tmp_path):
    # with one instance expected, a second place the object fits as well (a look-alike, a second
    # copy) means the depth cannot say which one it is; a blob the object does not fit changes nothing
    copy = synth.Box(synth.EXTENT, synth.rotation(-0.3, 0.4, 1.1), np.array([-0.13, 0.03, 0.55]))
    decoy = synth.Box(np.array([0.05, 0.04, 0.04]), synth.rotation(0.2, 0.4, -0.3), np.array([0.14, 0.08, 0.45]))
    b = load_bundle(synth.make_bundle(tmp_path / "b", [BOX, copy], decoys={1: (copy.R, copy.t)}))
    rgb, d = _frame([BOX, copy])
    r = Estimator([b], EstimatorConfig(threads=1)).estimate(rgb, d, K)[0]
    assert r.n_candidates == 2 and r.status == "low_confidence" and "fits the scene as well" in r.reason
    centres = sorted(np.linalg.norm(x.t - r.t) for x in (BOX, copy))
    assert centres[0] < 0.02 * b.diameter and 0.5 * b.diameter < r.rival < 1.5 * centres[1]  # the other copy
    off = Estimator([b], EstimatorConfig(threads=1, ok_blob_margin=-1)).estimate(rgb, d, K)[0]
    assert off.status == "ok" and off.rival == 0.0
    several = Estimator([b], EstimatorConfig(threads=1, max_instances=2)).estimate(rgb, d, K)
    assert [x.status for x in several] == ["ok", "ok"]  # two instances expected: each its own answer
    b = load_bundle(synth.make_bundle(tmp_path / "c", [BOX, decoy], decoys={1: None}))
    r = Estimator([b], EstimatorConfig(threads=1)).estimate(*_frame([BOX, decoy]), K)[0]
    assert r.n_candidates == 2 and r.status == "ok" and r.rival == 0.0


def _with_colour(root, rgb):
    return load_bundle(synth.edit_manifest(root, lambda m: m["object"].update(colour=list(rgb))))


def test_a_pose_whose_pixels_lack_the_parts_known_colour_is_not_ok(tmp_path):
    root = synth.make_bundle(tmp_path / "b", [BOX])
    rgb, d = _frame([BOX])  # synth.render paints the box (200, 40, 30)
    cfg = EstimatorConfig(threads=1, min_confidence=0.9)
    plain = Estimator([load_bundle(root)], cfg).estimate(rgb, d, K)[0]
    assert plain.status == "ok" and plain.colour is None  # no colour in the bundle: not computed
    right = Estimator([_with_colour(root, (210, 45, 35))], cfg).estimate(rgb, d, K)[0]
    assert right.status == "ok" and right.colour < 0.02
    blue = _with_colour(root, (40, 60, 200))  # the same shape, another part's colour
    r = Estimator([blue], cfg).estimate(rgb, d, K)[0]
    assert r.status == "low_confidence" and "colour is" in r.reason and "another thing of its shape" in r.reason
    assert r.colour > 0.3 and metrics.adi(r.R, r.t, BOX.R, BOX.t, blue.model_points) < 0.02 * blue.diameter
    off = Estimator([blue], EstimatorConfig(threads=1, min_confidence=0.9, ok_max_colour=1.0)).estimate(rgb, d, K)[0]
    assert off.status == "ok" and off.colour is None
