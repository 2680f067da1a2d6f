"""Several instances of one object per frame (EstimatorConfig.max_instances): one pose per blob the
scene supports, false blobs and second views of the same instance left out.

Real onnxruntime sessions on tiny baked bundles (tests.support.synthetic): the baked seg map
covers every copy; each copy's radii are those of its own pose, a false blob's point elsewhere.
"""
import numpy as np
import pytest

from edge import metrics
from edge.bundle import load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.scoring import score_frame
from edge.sources.bop_scene import GroundTruth
from tests.support import synthetic as synth

K = synth.K_DEFAULT
BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
# a second copy of the part, beside the first in the bin, another orientation
COPY = synth.Box(synth.EXTENT, synth.rotation(-0.3, 0.4, 1.1), np.array([-0.13, 0.03, 0.55]))
# a smaller thing the network also segments, with the radii of a box at another pose
DECOY = synth.Box(np.array([0.05, 0.04, 0.04]), synth.rotation(0.2, 0.4, -0.3), np.array([0.14, 0.08, 0.45]))


def _estimate(bundle, boxes, **cfg):
    rgb, depth, _ = synth.render(boxes)
    return Estimator([bundle], EstimatorConfig(threads=1, **cfg)).estimate(rgb, depth.astype(np.float32) / 1000, K)


def _add(r, bundle, box):
    return metrics.add(r.R, r.t, box.R, box.t, bundle.model_points)


def _gt(box, inst):
    return GroundTruth(obj_id=1, R=box.R, t=box.t, visib_fract=1.0)


@pytest.mark.parametrize("register", ["auto", "off"])
def test_two_copies_give_two_instances_each_posed_on_its_own(tmp_path, register):
    boxes = [BOX, COPY]
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: (COPY.R, COPY.t)}))
    (one,) = _estimate(b, boxes, register=register)  # the default: the best-supported pose only
    assert one.instance == 0
    rs = _estimate(b, boxes, max_instances=4, register=register)
    assert [r.instance for r in rs] == [0, 1] and all(r.status == OK and r.obj_id == 1 for r in rs)
    errs = np.array([[_add(r, b, box) for box in boxes] for r in rs])
    assert sorted(errs.argmin(1).tolist()) == [0, 1]  # one pose per copy
    assert errs.min(1).max() < 0.02 * b.diameter
    assert all(r.candidate >= 0 and r.coverage > 0.5 for r in rs)
    # scored BOP-style: both copies found, nothing extra
    s = score_frame(rs, [_gt(BOX, 0), _gt(COPY, 1)], [b])
    assert [t.correct for t in s.targets] == [True, True] and s.false_positives == 0
    # one instance asked for: the other copy is a miss, not a false positive
    s1 = score_frame([one], [_gt(BOX, 0), _gt(COPY, 1)], [b])
    assert sum(t.correct for t in s1.targets) == 1 and s1.false_positives == 0


def test_a_false_blob_is_not_an_instance(tmp_path):
    boxes = [BOX, COPY, DECOY]
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes,
                                      decoys={1: (COPY.R, COPY.t), 2: (synth.rotation(-0.4, 0.3, 1.0), DECOY.t)}))
    rs = _estimate(b, boxes, max_instances=4)
    assert len(rs) == 2
    errs = np.array([[_add(r, b, box) for box in boxes[:2]] for r in rs])
    assert sorted(errs.argmin(1).tolist()) == [0, 1] and errs.min(1).max() < 0.02 * b.diameter


def test_garbage_radii_on_a_blob_give_no_instance(tmp_path):
    boxes = [BOX, DECOY]
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: None}))
    rs = _estimate(b, boxes, max_instances=4)
    assert len(rs) == 1 and rs[0].status == OK and _add(rs[0], b, BOX) < 0.02 * b.diameter


def test_one_copy_split_in_two_blobs_by_an_occluder_is_one_instance(tmp_path):
    bar = synth.Box(np.array([0.012, 0.2, 0.01]), np.eye(3), BOX.t + np.array([0.0, 0.0, -0.12]))
    boxes = [BOX, bar]
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes))
    first = _estimate(b, boxes, max_instances=1)[0]
    assert first.n_candidates == 2  # the bar cuts the box's mask in two
    rs = _estimate(b, boxes, max_instances=4)
    assert len(rs) == 1 and _add(rs[0], b, BOX) < 0.02 * b.diameter


def test_max_instances_is_checked_at_the_command_line():
    import argparse

    from edge.app import StartupError, add_estimator_options, estimator_config

    p = argparse.ArgumentParser()
    add_estimator_options(p)
    assert estimator_config(p.parse_args(["--max-instances", "3"])).max_instances == 3
    with pytest.raises(StartupError, match="max-instances"):
        estimator_config(p.parse_args(["--max-instances", "0"]))


def test_copies_touching_at_the_same_depth_are_split_into_two_instances(tmp_path):
    from edge import candidates
    from edge.infer import output_to_frame_pixels, scale_intrinsics

    # the second copy against the first's +x face: one blob in the image and in depth
    side = synth.Box(synth.EXTENT, BOX.R, BOX.t + BOX.R @ np.array([synth.EXTENT[0] + 0.002, 0.0, 0.0]))
    boxes = [BOX, side]
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: (side.R, side.t)}))
    rgb, depth, masks = synth.render(boxes)
    d = depth.astype(np.float32) / 1000
    seg, _ = synth.baked_maps(boxes, 0, K, synth.keypoints_of(), decoys={1: None})
    rows, cols = output_to_frame_pixels((120, 160), d.shape)
    dg, Kg = d[rows][:, cols], scale_intrinsics(K, (120, 160), d.shape)
    gap = 0.25 * b.diameter
    assert len(candidates.blobs(seg > 0.5, dg, Kg, gap, 30)) == 1  # touching: no depth jump between them
    parts = candidates.blobs(seg > 0.5, dg, Kg, gap, 30, max_extent=b.diameter)
    assert len(parts) == 2
    for m in parts:  # each part lies on one copy
        on = [(m & masks[i][rows][:, cols]).sum() / m.sum() for i in range(2)]
        assert max(on) > 0.8  # k-means on the points: the cut is near, not on, the contact face
    rs = _estimate(b, boxes, max_instances=4)
    assert len(rs) == 2
    errs = np.array([[_add(r, b, box) for box in boxes] for r in rs])
    assert sorted(errs.argmin(1).tolist()) == [0, 1] and errs.min(1).max() < 0.05 * b.diameter
    off = _estimate(b, boxes, max_instances=4, split_extent=0.0)
    assert len(off) == 1  # without the split: one blob, one pose


def test_extent_is_robust_to_a_few_flying_pixels():
    from edge.candidates import extent

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.04, 0.04, (1000, 3))
    pts[:5] += 1.0  # flying pixels far behind
    assert extent(pts) < 0.15
    assert extent(np.concatenate([pts[5:], pts[5:] + [0.2, 0, 0]])) > 0.2
