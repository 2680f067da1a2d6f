"""Candidate blobs (edge.candidates): a mask that also covers false blobs, posed blob by blob.

Real onnxruntime sessions on tiny baked bundles (tests.support.synthetic): the baked
seg map is 1 on the object and on decoy boxes, whose radii point elsewhere.
"""
import numpy as np
import pytest

from edge import candidates, metrics, voting
from edge.bundle import load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.icp import model_surface
from edge.infer import output_to_frame_pixels, scale_intrinsics
from tests.support import synthetic as synth

K = synth.K_DEFAULT
BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
DIAMETER = float(np.linalg.norm(synth.EXTENT))
GRID = (120, 160)  # the baked bundles' output grid (h, w)
# a smaller thing nearer the camera, off to the side; its radii are those of another pose
SIDE = synth.Box(np.array([0.05, 0.04, 0.04]), synth.rotation(0.2, 0.4, -0.3), np.array([-0.10, 0.06, 0.40]))
# the same, in front of the box and overlapping it in the image (touching blobs, 14 cm apart in depth)
FRONT = synth.Box(SIDE.extent, SIDE.R, np.array([-0.02, 0.0, 0.36]))
OTHER_R = synth.rotation(-0.4, 0.3, 1.0)


def _depth(depth_mm):
    return depth_mm.astype(np.float32) / 1000


def _estimate(bundle, rgb, depth, **cfg):
    cfg.setdefault("register", "off")  # the blobs alone (registration: tests/edge/test_register.py)
    (r,) = Estimator([bundle], EstimatorConfig(threads=1, **cfg)).estimate(rgb, depth, K)
    return r


def _add(r, bundle, box=BOX):
    return metrics.add(r.R, r.t, box.R, box.t, bundle.model_points)


def _grid(depth):
    rows, cols = output_to_frame_pixels(GRID, depth.shape)
    return depth[rows][:, cols], scale_intrinsics(K, GRID, depth.shape)


def _same(a, b):
    assert a.status == b.status and a.n_points == b.n_points and a.zoom == b.zoom
    for f in ("R", "t", "keypoints", "vote_scores"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.confidence == b.confidence and a.candidate == b.candidate == -1
    assert (a.coverage, a.visible) == (b.coverage, b.visible)


def test_a_false_blob_with_other_radii_misleads_all_pixels_but_not_the_candidates(tmp_path):
    boxes = [BOX, SIDE]
    rgb, depth, _ = synth.render(boxes)
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: (OTHER_R, SIDE.t)}))
    d = _depth(depth)
    old = _estimate(b, rgb, d, candidates=0)
    assert _add(old, b) > 0.5 * b.diameter  # measured 112 mm: the votes of both blobs mixed
    new = _estimate(b, rgb, d)
    assert new.status == OK and _add(new, b) < 0.02 * b.diameter  # measured 0.7 mm
    assert new.n_candidates == 2 and new.candidate == 0 and new.coverage > 0.9
    assert new.n_points < old.n_points  # the box's pixels only


def _occluded_decoy_scene():
    """The box with depth noise (sigma 6 mm: 99% agreement) and a second box of the same size
    that an unsegmented board hides but for one corner (58 px on the grid), with exact depth
    and the radii of its own pose: the model fits it perfectly."""
    decoy = synth.Box(synth.EXTENT, synth.rotation(0.1, 0.5, -0.2), np.array([-0.13, 0.07, 0.55]))
    board = synth.Box(np.array([0.1, 0.1, 0.02]), np.eye(3), np.array([-0.10, 0.09, 0.45]))
    boxes = [BOX, decoy, board]
    rgb, depth, masks = synth.render(boxes)
    d = _depth(depth)
    d[masks[0]] += np.random.default_rng(3).normal(0, 0.006, int(masks[0].sum())).astype(np.float32)
    return boxes, rgb, d


def test_a_tiny_blob_that_fits_perfectly_loses_to_the_big_right_blob(tmp_path, monkeypatch):
    boxes, rgb, d = _occluded_decoy_scene()
    decoy = boxes[1]
    alone = load_bundle(synth.make_bundle(tmp_path / "decoy", boxes, which=1))
    box_only = load_bundle(synth.make_bundle(tmp_path / "box", boxes))
    both = load_bundle(synth.make_bundle(tmp_path / "both", boxes, decoys={1: (decoy.R, decoy.t)}))
    # each blob alone: the decoy corner is posed well and agrees better than the box does
    ra, rb = _estimate(alone, rgb, d, candidates=0), _estimate(box_only, rgb, d, candidates=0)
    assert 35 <= ra.n_points <= 65 and ra.confidence == 1.0 and _add(ra, alone, decoy) < 0.05 * alone.diameter
    assert 0.98 < rb.confidence < ra.confidence
    r = _estimate(both, rgb, d)
    assert r.status == OK and r.candidate == 0 and r.n_candidates == 2
    assert _add(r, both) < 0.02 * both.diameter  # measured 1.4 mm
    assert r.coverage > 0.9
    # the visible fraction is what decides: both poses explain all the surface the scene does not
    # hide, and by agreement alone the corner would win (measured 178 mm off)
    assert r.visible > 0.9
    monkeypatch.setattr(candidates, "blob_rank", lambda agreement, covered, visible: agreement)
    wrong = _estimate(both, rgb, d)
    assert wrong.candidate == 1 and wrong.visible < 0.5 and _add(wrong, both) > 0.5 * both.diameter


def test_candidates_under_min_points_are_skipped(tmp_path):
    boxes, rgb, d = _occluded_decoy_scene()
    both = load_bundle(synth.make_bundle(tmp_path / "both", boxes, decoys={1: (boxes[1].R, boxes[1].t)}))
    # the decoy corner (58 px) under min_points: one candidate, so exactly the old estimate
    off, on = (_estimate(both, rgb, d, candidates=c, min_points=70) for c in (0, 4))
    assert on.n_candidates == 1 and off.n_candidates == 0
    _same(off, on)


def test_touching_blobs_are_split_where_the_depth_jumps(tmp_path):
    boxes = [BOX, FRONT]
    rgb, depth, masks = synth.render(boxes)
    d = _depth(depth)
    seg, _ = synth.baked_maps(boxes, 0, K, synth.keypoints_of(), decoys={1: None})
    dg, Kg = _grid(d)
    mask = seg > 0.5
    # one blob in the image: only the depth separates them
    (one,) = candidates.blobs(mask, dg, Kg, gap=1.0, min_points=30)
    assert np.array_equal(one, mask & (dg > 0))
    split = candidates.blobs(mask, dg, Kg, gap=0.25 * DIAMETER, min_points=30)
    assert len(split) == 2
    rows, cols = output_to_frame_pixels(GRID, d.shape)
    for m, name in zip(split, ("front", "box")):
        i = 1 if name == "front" else 0
        truth = masks[i][rows][:, cols]
        assert (m & truth).sum() == m.sum() and m.sum() >= truth.sum() - 10, name  # largest first: the front box
    # end to end: garbage radii on the front box pull all pixels off; the box's blob alone is right
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: None}))
    old, new = _estimate(b, rgb, d, candidates=0), _estimate(b, rgb, d)
    assert _add(old, b) > 0.2 * b.diameter  # measured 38 mm
    assert new.status == OK and new.candidate == 1 and _add(new, b) < 0.02 * b.diameter  # measured 0.5 mm
    # the front box hides part of it: not expected, so not missing from the coverage
    assert new.coverage > 0.95 and 0.5 < new.visible < 0.95


def test_one_blob_gives_exactly_the_old_estimate(tmp_path):
    rgb, depth, _ = synth.render([BOX])
    d = _depth(depth)
    for shared in (True, False):
        b = load_bundle(synth.make_bundle(tmp_path / f"b{shared}", shared=shared))
        off = _estimate(b, rgb, d, candidates=0)
        for c in (1, 4):
            on = _estimate(b, rgb, d, candidates=c)
            _same(off, on)
        # the 1-px edge blobs (a seg pixel whose nearest depth is the background) are under min_points
        assert on.n_candidates == 1 and on.status == OK


def test_one_blob_with_the_zoom_pass_is_unchanged(tmp_path):
    box = synth.Box(synth.EXTENT * 0.6, synth.R_DEFAULT, np.array([0.03, -0.02, 0.85]))
    rgb, depth = synth.radius_coded_frame([box], 0, K, synth.keypoints_of(box.extent))
    b = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    off, on = (_estimate(b, rgb, _depth(depth), candidates=c) for c in (0, 4))
    assert on.zoom > 1.5
    _same(off, on)


def test_the_zoom_window_centres_on_the_chosen_blob(tmp_path):
    # a far box (~20 px) and a false blob elsewhere whose colour decodes to one constant radius
    box = synth.Box(synth.EXTENT * 0.6, synth.R_DEFAULT, np.array([0.03, -0.02, 0.85]))
    decoy = synth.Box(np.array([0.03, 0.03, 0.03]), synth.rotation(0.3, 0.2, 0.1), np.array([-0.12, 0.08, 0.7]))
    rgb, depth = synth.radius_coded_frame([box, decoy], 0, K, synth.keypoints_of(box.extent))
    _, _, masks = synth.render([box, decoy])
    rgb[masks[1]] = (150, 90, 200)
    b = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    d = _depth(depth)
    old = _estimate(b, rgb, d, candidates=0)
    # both blobs' box is too big to zoom on, and their pose is wrong (measured 70 mm)
    assert old.zoom == 1.0 and _add(old, b, box) > 0.5 * b.diameter
    new = _estimate(b, rgb, d, zoom="always")
    assert new.status == OK and new.zoom == 2.0 and _add(new, b, box) < 0.005 * b.diameter  # measured 0.03 mm
    # zoom auto: the chosen blob's first-pass pose, refined, is ok already (measured 1.5% d), so no zoom
    auto = _estimate(b, rgb, d)
    assert auto.status == OK and auto.zoom == 1.0 and _add(auto, b, box) < 0.05 * b.diameter
    # and the same with ICP after it
    icp = _estimate(b, rgb, d, zoom="always", icp=True)
    assert icp.status == OK and _add(icp, b, box) < 0.02 * b.diameter


def test_the_number_of_blobs_posed_is_capped(tmp_path, monkeypatch):
    boxes = [BOX, SIDE, synth.Box(SIDE.extent, SIDE.R, np.array([0.12, 0.07, 0.45]))]
    rgb, depth, _ = synth.render(boxes)
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: (OTHER_R, SIDE.t), 2: None}))
    calls = []
    vote = voting.vote_keypoints
    monkeypatch.setattr(voting, "vote_keypoints", lambda *a, **k: calls.append(1) or vote(*a, **k))
    for cap, posed in ((4, 4), (2, 3), (1, 1)):  # all pixels together + the `cap` largest blobs
        calls.clear()
        r = _estimate(b, rgb, _depth(depth), candidates=cap)
        assert len(calls) == posed, cap
        assert r.n_candidates == (3 if cap > 1 else 0)
    assert r.candidate == -1


def test_coverage_of_the_posed_model():
    rgb, depth, _ = synth.render([BOX])
    dg, Kg = _grid(_depth(depth))
    seg, _ = synth.baked_maps([BOX], 0, K, synth.keypoints_of())
    from edge.geometry import backproject

    pts, pix = backproject(dg, Kg, seg > 0.5)
    surface = model_surface(synth.box_points())
    full, seen = candidates.coverage(pts, surface, BOX.R, BOX.t, Kg, dg, 0.01)
    assert full > 0.95 and seen > 0.95
    left = pts[pix[:, 0] < np.median(pix[:, 0])]
    half, seen = candidates.coverage(left, surface, BOX.R, BOX.t, Kg, dg, 0.01)
    assert 0.3 < half < 0.7 and seen > 0.95
    # the model 10 cm behind what the camera sees: all of it hidden, nothing expected
    assert candidates.coverage(pts, surface, BOX.R, BOX.t + np.array([0, 0, 0.1]), Kg, dg, 0.01) == (0.0, 0.0)
    # 10 cm in front: nothing hides it, and none of it is where the scene is
    ahead, seen = candidates.coverage(pts, surface, BOX.R, BOX.t - np.array([0, 0, 0.1]), Kg, dg, 0.01)
    assert ahead == 0.0 and seen > 0.95
    assert candidates.coverage(pts[:0], surface, BOX.R, BOX.t, Kg, dg, 0.01) == (0.0, 0.0)
    # nothing of the model in the grid: nothing expected, nothing covered
    assert candidates.coverage(pts, surface, BOX.R, np.array([5.0, 0, 0.5]), Kg, dg, 0.01) == (0.0, 0.0)
    # the batch gives each pose's figures
    Rs, ts = np.stack([BOX.R] * 2), np.stack([BOX.t, BOX.t - np.array([0, 0, 0.1])])
    c, v = candidates.coverage_many(pts, surface, Rs, ts, Kg, dg, 0.01)
    assert c[0] == full and c[1] == 0.0 and v[1] > 0.95
    assert candidates.support(0.9, 0.5) == pytest.approx(0.45)
    assert candidates.blob_rank(0.9, 0.5, 0.5) == pytest.approx(0.45)  # seen well enough: its support
    assert candidates.blob_rank(0.9, 0.5, 0.1) == pytest.approx(0.45 * 0.1 / candidates.VISIBLE_ENOUGH)


def test_a_target_half_hidden_outranks_a_look_alike_seen_whole_that_fits_it_less():
    # the peach's occluded test scene (figures of the estimator there): the peach behind a ball, posed
    # right (a 1.0, c 0.99, v 0.55), a ball of its size seen whole (a 1.0, c 0.95, v 0.97)
    assert candidates.blob_rank(1.0, 0.99, 0.55) > candidates.blob_rank(1.0, 0.95, 0.97)
    # a pose that hides most of itself behind the scene still loses to one seen whole
    assert candidates.blob_rank(1.0, 1.0, 0.2) < candidates.blob_rank(1.0, 0.95, 0.97)


def test_blobs_edge_cases():
    d = np.full((10, 12), 0.5, np.float32)
    Kg = np.array([[100.0, 0, 6], [0, 100.0, 5], [0, 0, 1]])
    m = np.zeros((10, 12), bool)
    assert candidates.blobs(m, d, Kg, 0.02, 1) == []
    m[2:5, 1:4] = True  # 9 px
    m[6:9, 8:12] = True  # 12 px
    m[0, 11] = True  # 1 px on its own
    assert [int(g.sum()) for g in candidates.blobs(m, d, Kg, 0.02, 2)] == [12, 9]
    m[5, 4] = True  # a diagonal neighbour of the 9 px block (8-connectivity) joins it
    assert [int(g.sum()) for g in candidates.blobs(m, d, Kg, 0.02, 2)] == [12, 10]
    d0 = d.copy()
    d0[6:9, 8:12] = 0  # no depth: no candidate there
    assert [int(g.sum()) for g in candidates.blobs(m, d0, Kg, 0.02, 2)] == [10]
    d0[2:4, 1:4] = 0.6  # 10 cm behind its neighbours: split off
    assert [int(g.sum()) for g in candidates.blobs(m, d0, Kg, 0.02, 2)] == [6, 4]


def test_when_no_vote_is_good_every_blob_is_registered_and_the_rank_of_those_decides(tmp_path, monkeypatch):
    from edge import register

    boxes = [BOX, SIDE]
    rgb, depth, _ = synth.render(boxes)
    # radii of a network that votes nowhere near: the box's keypoints 20 cm off, the side thing's garbage
    far = (BOX.R, BOX.t + np.array([0.2, 0.0, 0.0]))
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, kp_pose=far, decoys={1: None}))
    d = _depth(depth)
    _adi = lambda r, b: metrics.add_or_adi(r.R, r.t, BOX.R, BOX.t, b.model_points, b.symmetric)  # noqa: E731
    calls = []
    real = register.register
    monkeypatch.setattr(register, "register", lambda points, *a, **k: calls.append(len(points)) or real(points, *a, **k))
    r = _estimate(b, rgb, d, register="auto")
    assert r.n_candidates == 2 and r.registered and _adi(r, b) < 0.1 * b.diameter
    assert r.status == OK and r.candidate == 0  # the box's blob alone
    assert len(calls) >= 3  # every pose found (all pixels, each blob) registered
    calls.clear()
    off = _estimate(b, rgb, d, register="auto", min_voted_support=0.0)
    assert len(calls) == 1  # only the pose the votes ranked first: all pixels, the side thing's with the box's
    assert off.candidate == -1 and off.status != OK
