"""export.confidence.choose_threshold: the ok threshold for the precision of ok poses."""
import numpy as np
import pytest

from export.confidence import FLOOR, MIN_OK, VALIDATION_SEEDS, at_threshold, choose_threshold
from export.trial import TEST_SEEDS


def test_the_threshold_sits_just_above_every_wrong_pose():
    c = np.array([0.99, 0.97, 0.96, 0.95, 0.93, 0.92, 0.91])
    right = np.array([1, 1, 0, 1, 1, 0, 1], bool)
    tau, reached = choose_threshold(c, right, min_ok=1)  # few poses: the count rule has its own test
    assert reached and tau == pytest.approx(0.97)  # 0.96 is wrong: nothing at or below it may be ok
    assert right[c >= tau].all()


def test_a_looser_precision_admits_wrong_poses_in_proportion():
    c = np.linspace(1.0, 0.91, 20)
    right = np.ones(20, bool)
    right[[5, 15]] = False
    tau, reached = choose_threshold(c, right, precision=0.9)
    above = c >= tau
    assert reached and right[above].mean() >= 0.9 and tau == pytest.approx(c[19])  # 18 of 20 right
    # 0.95: 14 of 15 (0.93) and 18 of 20 (0.90) fall short, so only the 5 poses above the first wrong one
    assert choose_threshold(c, right, precision=0.95, min_ok=1)[0] == pytest.approx(c[4])


def test_floor_unreachable_and_empty():
    tau, reached = choose_threshold(np.array([0.5, 0.4]), np.array([True, True]), min_ok=1)
    assert reached and tau == FLOOR  # all right, but never below the floor
    assert choose_threshold(np.array([1.0, 0.99]), np.array([False, True])) == (1.0, False)
    assert choose_threshold(np.zeros(0), np.zeros(0, bool)) == (1.0, False)
    with pytest.raises(ValueError, match="same length"):
        choose_threshold(np.ones(3), np.ones(2, bool))


def test_ties_count_together():
    # two poses at 0.98, one of them wrong: 0.98 cannot be the threshold
    tau, reached = choose_threshold(np.array([0.99, 0.98, 0.98]), np.array([True, True, False]), min_ok=1)
    assert reached and tau == pytest.approx(0.99)


def test_too_few_right_poses_above_it_reach_nothing():
    # the three-object run's mug: 3 of 48 validation poses right and sure, the rest wrong and unsure
    c = np.concatenate([[1.0, 0.999, 0.996], np.linspace(0.99, 0.5, 45)])
    right = np.arange(48) < 3
    assert choose_threshold(c, right) == (1.0, False)
    assert choose_threshold(c, right, min_ok=3) == (pytest.approx(0.996), True)
    right[:MIN_OK] = True  # ten right poses above every wrong one
    assert choose_threshold(c, right) == (pytest.approx(c[MIN_OK - 1]), True)


def test_validation_frames_are_not_the_test_frames():
    assert not set(VALIDATION_SEEDS) & set(TEST_SEEDS) and 0 not in VALIDATION_SEEDS


def test_each_threshold_is_scored_on_the_poses_it_gives():
    # frames 0-2 voted right and sure; 3-4 voted unsure (0.80, 0.85), and the registration below the
    # threshold gives them 0.995 right and 0.97 wrong
    c = np.array([0.999, 0.998, 0.99, 0.80, 0.85])
    right = np.array([True, True, True, False, False])
    below = (np.array([0.999, 0.999, 0.995, 0.995, 0.97]), np.array([True, True, True, True, False]))
    tau, reached = choose_threshold(c, right, below=below, min_ok=1)
    # the levels are the confidences seen: at 0.97 frame 4's registered pose is ok and wrong; at 0.99
    # it is not ok, frame 3's registered one is, and right
    assert reached and tau == pytest.approx(0.99)
    ct, rt = at_threshold(tau, c, right, below)
    assert ct.tolist() == [0.999, 0.998, 0.99, 0.995, 0.97] and rt[ct >= tau].all() and (ct >= tau).sum() == 4
    # had the registered wrong pose scored 0.996, no threshold below it would do; 0.999 still would
    worse = (below[0].copy(), below[1])
    worse[0][4] = 0.996
    assert choose_threshold(c, right, below=worse, min_ok=1) == (pytest.approx(0.998), True)
    with pytest.raises(ValueError, match="same length"):
        at_threshold(0.9, c, right, (c[:2], right[:2]))


def test_a_zoom_pass_is_kept_only_where_it_makes_more_poses_right(tmp_path, monkeypatch):
    import json

    from edge.bundle import load_bundle
    from export import confidence, workdir
    from tests.support import synthetic as synth

    zoom = {"object_px": 52.0, "max_zoom": 2.0}
    bundle = synth.make_decoder_bundle(tmp_path / "b", synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT),
                                       zoom=zoom)
    c = np.linspace(0.999, 0.95, 24)  # 24 validation poses, the least confident ones wrong
    right = {"auto": np.arange(24) < 12, "off": np.arange(24) < 20}  # which zoom setting makes more right
    calls = []

    def outcomes(b, scenes, register="auto", zoom="auto"):
        calls.append((register, zoom))
        return c, right[zoom]

    monkeypatch.setattr(confidence, "render_validation", lambda folder, out, frames: out.mkdir(parents=True) or [])
    monkeypatch.setattr(confidence, "pose_outcomes", outcomes)
    monkeypatch.setattr(workdir, "object_folders", lambda work: [tmp_path / "work"])
    keeps, Z = confidence.keeps_zoom, confidence.ZoomFigures  # (right, ok at its own threshold, trusted)
    assert keeps(Z(5, 0, 0), Z(4, 9, 9)) and not keeps(Z(3, 9, 9), Z(4, 0, 0))  # more right first
    assert keeps(Z(4, 3, 0), Z(4, 2, 9)) and not keeps(Z(4, 2, 9), Z(4, 3, 0))  # then more ok
    assert keeps(Z(4, 2, 3), Z(4, 2, 2)) and not keeps(Z(4, 2, 2), Z(4, 2, 3))  # then more trusted
    assert not keeps(Z(4, 0, 2), Z(4, 0, 2))  # a full tie drops it: the pass costs a network run

    # without it more poses are right: the target moves aside, the threshold is chosen on the poses without it
    [s] = confidence.calibrate(bundle, tmp_path / "work")
    assert calls == [("auto", "auto"), ("always", "auto"), ("auto", "off"), ("always", "off")]
    assert s["zoom_pass"] == {"right_with": 12, "right_without": 20, "ok_with": 12, "ok_without": 20,
                              "trusted_with": 12, "trusted_without": 20, "kept": False, "target": zoom}
    assert s["chosen_on"]["right"] == 20 and s["reached"]
    m = json.loads((bundle / "manifest.json").read_text())
    assert "zoom" not in m and m["confidence"] == s and load_bundle(bundle).zoom is None

    # calibrated again where the zoom pass helps: the target is a candidate again, and comes back
    right["auto"], right["off"] = right["off"], right["auto"]
    calls.clear()
    [s] = confidence.calibrate(bundle, tmp_path / "work")
    assert calls == [("auto", "auto"), ("always", "auto"), ("auto", "off"), ("always", "off")]
    assert s["zoom_pass"] == {"right_with": 20, "right_without": 12, "ok_with": 20, "ok_without": 12,
                              "trusted_with": 20, "trusted_without": 12, "kept": True}
    assert json.loads((bundle / "manifest.json").read_text())["zoom"] == zoom
    assert load_bundle(bundle).zoom is not None

    # as many right, but the pass's poses score lower: fewer reach its own threshold, so it goes
    c_with = np.where(np.arange(24) < 12, c, 0.5)  # its 8 other right poses too little confident
    right20 = np.arange(24) < 20
    outcomes_by_zoom = {"auto": (c_with, right20), "off": (c, right20)}
    monkeypatch.setattr(confidence, "pose_outcomes", lambda b, scenes, register="auto", zoom="auto":
                        outcomes_by_zoom[zoom])
    [s] = confidence.calibrate(bundle, tmp_path / "work")
    assert (s["zoom_pass"]["right_with"], s["zoom_pass"]["ok_with"], s["zoom_pass"]["ok_without"]) == (20, 12, 20)
    assert not s["zoom_pass"]["kept"] and s["ok_at_threshold"]["right"] == 20

    # a full tie (right, ok and trusted) drops it too: it costs a network run for nothing the frames see
    outcomes_by_zoom["auto"] = outcomes_by_zoom["off"]
    [s] = confidence.calibrate(bundle, tmp_path / "work")
    assert not s["zoom_pass"]["kept"] and load_bundle(bundle).zoom is None


def test_a_work_folder_of_other_objects_is_refused_before_the_bundle_is_touched(tmp_path, monkeypatch):
    from export import confidence, workdir
    from tests.support import synthetic as synth

    bundle = synth.make_decoder_bundle(tmp_path / "b", synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT),
                                       zoom={"object_px": 52.0, "max_zoom": 2.0})
    before = (bundle / "manifest.json").read_bytes()
    monkeypatch.setattr(workdir, "object_folders", lambda work: [tmp_path / "a", tmp_path / "c"])
    with pytest.raises(ValueError, match="has 2 objects, bundle .* 1"):
        confidence.calibrate(bundle, tmp_path / "work")
    assert (bundle / "manifest.json").read_bytes() == before and not (tmp_path / "work").exists()
