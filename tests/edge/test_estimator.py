import numpy as np
import pytest

from tests.support import synthetic as synth
from edge import metrics
from edge.bundle import load_bundle
from edge.estimator import ERROR, LOW_CONFIDENCE, NOT_FOUND, OK, STAGES, Estimator, EstimatorConfig

BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)


@pytest.fixture(scope="module")
def scene():
    rgb, depth, masks = synth.render([BOX])
    return rgb, depth.astype(np.float32) / 1000.0


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    return load_bundle(synth.make_bundle(tmp_path_factory.mktemp("s") / "box"))


@pytest.fixture(scope="module")
def estimator(shared):
    return Estimator([shared], EstimatorConfig(threads=1))


def _add(r, bundle, box=BOX):
    return metrics.add(r.R, r.t, box.R, box.t, bundle.model_points)


def test_recovers_the_known_pose(estimator, shared, scene):
    (r,) = estimator.estimate(*scene, synth.K_DEFAULT)
    assert r.status == OK, r.reason
    assert r.obj_id == 1
    assert _add(r, shared) < 0.02 * shared.diameter
    kp_gt = shared.keypoints @ BOX.R.T + BOX.t
    assert metrics.keypoint_error(r.keypoints, kp_gt).max() < 0.003
    assert 0.9 < r.confidence <= 1.0 and np.all(r.vote_scores > 0.5)
    assert set(STAGES) <= set(r.timings) and all(v >= 0 for v in r.timings.values())
    assert r.timings["icp"] == 0.0


def test_per_keypoint_networks_and_icp(tmp_path, scene):
    b = load_bundle(synth.make_bundle(tmp_path / "pk", shared=False))
    # without the radial fit, so that ICP has something left to improve on these exact maps
    est = Estimator([b], EstimatorConfig(threads=1, icp=True, radial_fit=False, refine=False))
    (r,) = est.estimate(*scene, synth.K_DEFAULT)
    assert r.status == OK and r.icp_applied
    assert _add(r, b) < 0.01 * b.diameter
    assert r.timings["icp"] > 0 and r.timings["fit"] == 0.0


def test_radial_fit_tightens_the_pose_of_per_keypoint_networks(tmp_path, scene):
    b = load_bundle(synth.make_bundle(tmp_path / "pk", shared=False))
    horn_only, fitted = (Estimator([b], EstimatorConfig(threads=1, radial_fit=f)).estimate(*scene, synth.K_DEFAULT)[0]
                         for f in (False, True))
    assert horn_only.status == fitted.status == OK
    assert _add(fitted, b) <= _add(horn_only, b) and fitted.timings["fit"] > 0


def test_two_objects_in_one_frame(tmp_path):
    boxes = [synth.Box(synth.EXTENT, synth.R_DEFAULT, np.array([-0.07, 0.0, 0.55]), obj_id=1),
             synth.Box(np.array([0.05, 0.05, 0.07]), synth.rotation(-0.3, 0.7, 1.0), np.array([0.08, 0.03, 0.6]),
                       obj_id=2)]
    rgb, depth, _ = synth.render(boxes)
    bundles = [load_bundle(synth.make_bundle(tmp_path / f"b{i}", boxes, which=i, name=f"box{i}")) for i in range(2)]
    est = Estimator(bundles, EstimatorConfig(threads=1, object_threads=1))
    rs = est.estimate(rgb, depth.astype(np.float32) / 1000, synth.K_DEFAULT)
    assert [r.obj_id for r in rs] == [1, 2]
    for r, b, box in zip(rs, bundles, boxes):
        assert r.status == OK, r.reason
        assert _add(r, b, box) < 0.02 * b.diameter
    # posed at once in two threads: the same results, in bundle order
    par = Estimator(bundles, EstimatorConfig(threads=1, object_threads=2))
    for _ in range(2):
        ps = par.estimate(rgb, depth.astype(np.float32) / 1000, synth.K_DEFAULT)
        assert [r.obj_id for r in ps] == [1, 2] and [r.status for r in ps] == [r.status for r in rs]
        for a, b in zip(rs, ps):
            np.testing.assert_array_equal(a.R, b.R)
            np.testing.assert_array_equal(a.t, b.t)
    assert par._posers is not None  # the threads ran
    with pytest.raises(ValueError, match="object_threads"):
        Estimator(bundles, EstimatorConfig(object_threads=0))


@pytest.mark.parametrize("case, why", [
    ("gray", "colour must be"), ("float_rgb", "uint8"), ("depth_shape", "differ in size"),
    ("depth_uint16", "float metres"), ("nan", "NaN"), ("zero", "all zero"), ("bad_K", "K")])
def test_bad_frames_get_an_error_status(estimator, scene, case, why):
    rgb, depth = scene
    K = synth.K_DEFAULT
    if case == "gray":
        rgb = rgb[..., 0]
    elif case == "float_rgb":
        rgb = rgb.astype(np.float32)
    elif case == "depth_shape":
        depth = depth[:240]
    elif case == "depth_uint16":
        depth = (depth * 1000).astype(np.uint16)
    elif case == "nan":
        depth = depth.copy()
        depth[100, 100] = np.nan
    elif case == "zero":
        depth = np.zeros_like(depth)
    elif case == "bad_K":
        K = np.full((3, 3), np.nan)
    (r,) = estimator.estimate(rgb, depth, K)
    assert r.status == ERROR and why in r.reason and r.R is None
    # the next good frame works again
    (ok,) = estimator.estimate(*scene, synth.K_DEFAULT)
    assert ok.status == OK


def test_no_depth_on_the_object_is_not_found(estimator, scene):
    rgb, depth = scene
    _, _, masks = synth.render([BOX])
    d = depth.copy()
    d[masks[0]] = 0  # e.g. a specular object stereo cannot see
    (r,) = estimator.estimate(rgb, d, synth.K_DEFAULT)
    assert r.status == NOT_FOUND and "segmented pixels" in r.reason


def test_depth_that_disagrees_with_the_nets_is_low_confidence(shared, scene):
    rgb, _ = scene
    moved = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT + np.array([0.0, 0.0, 0.15]))
    _, depth, _ = synth.render([moved])
    d = depth.astype(np.float32) / 1000
    (r,) = Estimator([shared], EstimatorConfig(threads=1, register="off", refine=False)).estimate(rgb, d, synth.K_DEFAULT)
    assert r.status == LOW_CONFIDENCE, (r.status, r.reason)
    (rr,) = Estimator([shared], EstimatorConfig(threads=1, register="off")).estimate(rgb, d, synth.K_DEFAULT)
    # refined on the blob's own points (the default), the pose moves onto the box the depth shows
    assert rr.status == OK and metrics.adi(rr.R, rr.t, moved.R, moved.t, shared.model_points) < 0.02 * shared.diameter
    # the mask now covers the moved box and the background behind its old place: two blobs
    # (edge.candidates); the box's own blob agrees best, measured 0.75, all pixels together < 0.3
    assert r.confidence < 0.9 and r.has_pose and r.candidate == 0
    (whole,) = Estimator([shared], EstimatorConfig(threads=1, candidates=0, register="off", refine=False)).estimate(
        rgb, d, synth.K_DEFAULT)
    assert whole.status == LOW_CONFIDENCE and whole.confidence < 0.3 and whole.has_pose
    # without the refinement, the model is registered on that blob's depth: the box where the depth shows it
    (reg,) = Estimator([shared], EstimatorConfig(threads=1, refine=False)).estimate(rgb, d, synth.K_DEFAULT)
    assert reg.registered and reg.candidate == 0 and reg.confidence > r.confidence
    assert metrics.adi(reg.R, reg.t, moved.R, moved.t, shared.model_points) < 0.02 * shared.diameter


def test_icp_corrects_a_biased_network(tmp_path, scene):
    # radius maps made for a pose 6 mm and ~2 degrees off: the voted pose inherits the bias
    R_b = synth.rotation(0.03, -0.02, 0.02) @ BOX.R
    t_b = BOX.t + np.array([0.004, -0.003, 0.003])
    b = load_bundle(synth.make_bundle(tmp_path / "biased", kp_pose=(R_b, t_b)))
    (plain,) = Estimator([b], EstimatorConfig(threads=1, refine=False)).estimate(*scene, synth.K_DEFAULT)
    (refined,) = Estimator([b], EstimatorConfig(threads=1, icp=True, refine=False)).estimate(*scene, synth.K_DEFAULT)
    assert plain.status == OK and refined.status == OK and refined.icp_applied
    e_plain, e_ref = _add(plain, b), _add(refined, b)
    assert e_plain > 0.004
    assert e_ref < 0.3 * e_plain and e_ref < 0.002, (e_plain, e_ref)
    # the default refinement on the segmented points alone does it too, before the ok rule
    (default,) = Estimator([b], EstimatorConfig(threads=1)).estimate(*scene, synth.K_DEFAULT)
    assert default.status == OK and not default.icp_applied and default.timings["refine"] > 0
    assert _add(default, b) < 0.3 * e_plain and _add(default, b) < 0.002


def test_an_rgbn_bundle_is_fed_the_depth_normals(tmp_path, scene, shared):
    nb = load_bundle(synth.make_normals_bundle(tmp_path / "n"))
    est = Estimator([shared, nb], EstimatorConfig(threads=1))
    est.warm_up()  # a 6-channel blank for the rgbn session
    rs = est.estimate(*scene, synth.K_DEFAULT)
    for r, b in zip(rs, (shared, nb)):  # the rgb bundle next to it is unchanged
        assert r.status == OK, r.reason
        assert _add(r, b) < 0.02 * b.diameter
    # its network segments only where the normals face the camera: the box's faces, not its outline
    assert 0.6 * rs[0].n_points < rs[1].n_points < rs[0].n_points
    # the zoom pass (always: the first pass is ok here) is fed its window's normals too
    import json

    from edge.bundle import write_manifest

    m = json.loads((tmp_path / "n" / "manifest.json").read_text())
    m["zoom"] = {"object_px": 40.0, "max_zoom": 2.0}
    write_manifest(tmp_path / "n", m)
    zb = load_bundle(tmp_path / "n")
    cfg = EstimatorConfig(threads=1, zoom="always", zoom_keep_best=False)
    (r,) = Estimator([zb], cfg).estimate(*scene, synth.K_DEFAULT)
    assert r.status != ERROR and r.zoom > 1.1, (r.status, r.reason)


def test_a_bundle_whose_threshold_was_not_reached_gives_no_ok_pose(tmp_path, scene):
    import json

    from edge.bundle import MANIFEST, write_manifest

    root = synth.make_bundle(tmp_path / "b")
    m = json.loads((root / MANIFEST).read_text())
    m["confidence"] = {"min_confidence": 1.0, "reached": False}
    write_manifest(root, m)
    (r,) = Estimator([load_bundle(root)], EstimatorConfig(threads=1)).estimate(*scene, synth.K_DEFAULT)
    assert r.status == LOW_CONFIDENCE and r.has_pose and "not reached on held-out frames" in r.reason
    assert _add(r, load_bundle(root)) < 0.02 * load_bundle(root).diameter  # the pose itself is right


def test_prepare_then_finish_is_estimate_also_across_threads(estimator, scene):
    from concurrent.futures import ThreadPoolExecutor

    (want,) = estimator.estimate(*scene, synth.K_DEFAULT)
    with ThreadPoolExecutor(1) as pool:  # the network pass in another thread, as edge.loop.ahead runs it
        p = pool.submit(estimator.prepare, *scene, synth.K_DEFAULT).result()
    assert len(p.passes) == 1 and p.timings[0]["infer"] > 0
    (got,) = estimator.finish(p)
    assert got.status == want.status == OK
    np.testing.assert_array_equal(got.R, want.R)
    np.testing.assert_array_equal(got.t, want.t)
    assert got.confidence == want.confidence and got.timings["infer"] == p.timings[0]["infer"]


def test_a_refused_frame_is_reported_by_finish(estimator, scene):
    rgb, depth = scene
    p = estimator.prepare(rgb, np.zeros_like(depth), synth.K_DEFAULT)
    assert p.error.startswith("bad frame") and not p.passes
    (r,) = estimator.finish(p)
    assert r.status == ERROR and "all zero" in r.reason
