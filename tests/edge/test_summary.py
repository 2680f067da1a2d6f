import json
import math

import numpy as np
import pytest

from tests.support import synthetic as synth
from edge.startup import load_extrinsic
from edge.bundle import load_bundle
from edge.estimator import ERROR, LOW_CONFIDENCE, NOT_FOUND, OK, PoseResult
from edge.loop import FrameFailure, FrameRecord
from edge.scoring import score_frame
from edge.sinks import Summary
from edge.sources.bop_scene import GroundTruth

R0 = synth.R_DEFAULT
T0 = synth.T_DEFAULT


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(synth.make_bundle(tmp_path_factory.mktemp("sum") / "b", symmetric=False))  # scored by ADD


def _ok(dt, status=OK, confidence=0.9):
    return PoseResult(1, "box", status, R=R0, t=T0 + np.asarray(dt), confidence=confidence,
                      keypoints=np.zeros((3, 3)), timings={"infer": 0.01, "vote": 0.004})


class _Feed:
    """Feeds a Summary the way edge.loop does: one FrameRecord per estimated frame."""

    def __init__(self, summary):
        self.s, self.n = summary, 0

    def add(self, results, read_s, est_s, gt=None):
        rec = FrameRecord(self.n, 1, self.n, None, results, read_s, est_s, 0.0)
        if gt is not None and not rec.bad_input:
            rec.score = score_frame(results, gt, self.s.bundles)
        self.n += 1
        self.s.frame(rec)
        return rec

    def frame_error(self, reason):
        self.s.failure(FrameFailure(self.n, 1, self.n, reason))
        self.n += 1


def test_scoring_counts_misses_and_instances(bundle, capsys):
    summary = Summary([bundle])
    s = _Feed(summary)
    gt = [GroundTruth(1, R0, T0, 1.0)]
    s.add([_ok([0.005, 0, 0])], 0.002, 0.02, gt)  # 5 mm < 10% of 112 mm: correct
    s.add([_ok([0.02, 0, 0])], 0.002, 0.02, gt)  # 20 mm: wrong
    s.add([PoseResult(1, "box", NOT_FOUND, "few pixels")], 0.002, 0.01, gt)  # miss
    # two instances, one estimate: the nearer one is matched, the other is a miss
    s.add([_ok([0.0, 0, 0])], 0.002, 0.02, gt + [GroundTruth(1, R0, T0 + [0.2, 0, 0], 0.8)])
    # an invisible instance (visib < 10%) is not a target
    s.add([_ok([0.0, 0, 0])], 0.002, 0.02, [GroundTruth(1, R0, T0, 0.05)])
    # a bad frame is a frame error, not a miss
    s.add([PoseResult(1, "box", ERROR, "bad frame: depth has no valid pixel (all zero)")], 0.0, 0.001, gt)
    s.frame_error("missing depth/000007.png")
    summary.finish()
    d = summary.as_dict()
    assert d["frames"] == 7 and d["errors"] == 2
    assert d["targets"] == 5
    assert d["add_accuracy"] == pytest.approx(2 / 5)
    errs = [0.005, 0.02, math.inf, 0.0, math.inf]
    taus = np.linspace(0, 0.1, 1001)
    acc = (np.array(errs)[None] < taus[:, None]).mean(1)
    assert d["auc"] == pytest.approx(np.trapezoid(acc, taus) / 0.1, abs=1e-4)
    assert d["statuses"] == {"ok": 4, "not_found": 1, "low_confidence": 0, "error": 1}
    assert d["ms"]["infer"] == pytest.approx(10.0 * 4 / 6, abs=0.01)  # per estimated frame
    summary.print()
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(d, sort_keys=True))


def test_symmetric_objects_are_scored_with_adds(tmp_path):
    root = synth.make_bundle(tmp_path / "sym")
    m = json.loads((root / "manifest.json").read_text())
    m["object"]["symmetric"] = True
    (root / "manifest.json").write_text(json.dumps(m))
    b = load_bundle(root)
    flip = np.diag([-1.0, -1.0, 1.0])  # the box is symmetric under 180 deg about z
    s = Summary([b])
    _Feed(s).add([PoseResult(1, "box", OK, R=R0 @ flip, t=T0, keypoints=np.zeros((3, 3)))], 0, 0.01,
                 [GroundTruth(1, R0, T0, 1.0)])
    assert s.as_dict()["add_accuracy"] == 1.0  # ADD would call it 80+ mm off


def test_extrinsic_file_is_checked(tmp_path):
    p = tmp_path / "T.json"
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    p.write_text(json.dumps({"camera_to_base": T.tolist()}))
    np.testing.assert_array_equal(load_extrinsic(str(p)), T)
    T[0, 0] = 2.0
    p.write_text(json.dumps(T.tolist()))
    with pytest.raises(ValueError, match="orthonormal"):
        load_extrinsic(str(p))
    assert load_extrinsic(None) is None


def test_wrong_but_ok_poses_have_their_own_count(bundle):
    s = Summary([bundle])
    f = _Feed(s)
    gt = [GroundTruth(1, R0, T0, 1.0)]
    f.add([_ok([0.005, 0, 0])], 0, 0.01, gt)  # ok and right
    f.add([_ok([0.03, 0, 0])], 0, 0.01, gt)  # ok but 30 mm off: a controller would pick there
    f.add([_ok([0.03, 0, 0], LOW_CONFIDENCE, 0.5)], 0, 0.01, gt)  # wrong, but not ok
    d = s.as_dict()
    assert d["ok_right"] == 1 and d["ok_wrong"] == 1 and d["add_accuracy"] == pytest.approx(1 / 3, abs=1e-4)


def test_each_instance_is_matched_once_best_confidence_first(bundle):
    gt = [GroundTruth(1, R0, T0, 1.0), GroundTruth(1, R0, T0 + [0.2, 0, 0], 1.0)]
    # two estimates near the first instance: the confident one takes it, the other goes to the
    # second instance (far: wrong); a third estimate has no instance left: a false positive
    res = [_ok([0.004, 0, 0], confidence=0.7), _ok([0.001, 0, 0], confidence=0.99), _ok([0.0, 0, 0], confidence=0.1)]
    sc = score_frame(res, gt, [bundle])
    assert [t.correct for t in sc.targets] == [True, False]
    assert sc.targets[0].confidence == 0.99 and sc.targets[0].error == pytest.approx(0.001, abs=1e-9)
    assert sc.false_positives == 1


def test_failure_reasons_are_kept_whole(bundle):
    s = Summary([bundle])
    reason = "000002/scene_gt_info.json: entry '5'[0]: visib_fract must be a number, got 'x'"
    _Feed(s).frame_error(reason)
    assert s.as_dict()["error_reasons"] == {reason: 1}
