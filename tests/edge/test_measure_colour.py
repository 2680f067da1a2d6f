"""`rcvpose-edge colour` (edge.measure_colour): the part's colour read off recorded frames."""
import json
from pathlib import Path

import numpy as np
import pytest

from edge import colour, measure_colour
from edge.bundle import load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.replay import DEMO_BUNDLE, DEMO_SCENES, scene_items
from tests.support import synthetic as synth

SCENE = DEMO_SCENES / "000001"
FRAMES = 6


def _statuses(bundle_dir, frames=FRAMES):
    """(status, reason) of the demo duck on the first frames of the unoccluded scene."""
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig())
    out = []
    for i, f in enumerate(scene_items([SCENE])):
        if i == frames:
            break
        r = est.estimate(f.rgb, f.depth_m(), f.K)[0]
        out.append((r.status, r.reason))
    return out


def test_colour_of_has_the_chromaticity_asked_for():
    for c in ([0.6, 0.3], [1 / 3, 1 / 3], [0.1, 0.2], [0.0, 1.0]):
        rgb = colour.colour_of(np.array(c))
        assert max(rgb) == 255 and min(rgb) >= 0
        assert np.linalg.norm(colour.chromaticity(np.array(rgb)) - c) < 0.004
    with pytest.raises(ValueError):
        colour.colour_of(np.array([0.8, 0.5]))  # b = 1 - r - g < 0: no colour has it


def test_with_colours_sets_the_named_objects_only():
    one = {"object": {"obj_id": 1, "name": "duck"}}
    assert measure_colour.with_colours(one, {1: (1, 2, 3)})["object"]["colour"] == [1, 2, 3]
    assert "colour" not in one["object"]  # the input manifest is left as it was
    two = {"objects": [{"obj_id": 1}, {"obj_id": 2, "colour": [9, 9, 9]}]}
    m = measure_colour.with_colours(two, {2: (4, 5, 6)})
    assert "colour" not in m["objects"][0] and m["objects"][1]["colour"] == [4, 5, 6]


def test_summarise_gives_the_median_and_the_spread_about_it():
    r = measure_colour.Reading(chroma=[np.array([0.5, 0.3]), np.array([0.52, 0.3]), np.array([0.5, 0.28])],
                               frames=[(1, 0), (1, 1), (2, 5)])
    s = measure_colour.summarise("duck", 1, r, (255, 0, 0))
    np.testing.assert_allclose(s.median, [0.5, 0.3])
    assert s.n == 3 and s.spread[0] == pytest.approx(0.02) and s.spread[1] <= 0.02 + 1e-12
    assert s.known_distance == pytest.approx(np.hypot(0.5, 0.3))  # red is (1, 0)
    assert s.farthest[:2] == (1, 1) and s.farthest[2] == pytest.approx(0.02)  # the first of the two 0.02 off
    assert measure_colour.summarise("duck", 1, measure_colour.Reading(), None).rgb is None


def test_the_measured_colour_keeps_the_ok_poses_ok_and_a_wrong_one_does_not(tmp_path, capsys):
    out = tmp_path / "duck_cell"
    code = measure_colour.main([str(SCENE), "--bundle", str(DEMO_BUNDLE), "--limit", str(FRAMES),
                                "--out", str(out), "--json"])
    assert code == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row["name"] == "duck" and row["ok_poses"] >= measure_colour.MIN_POSES
    assert row["bundle_colour"] is None  # the demo bundle knows no colour
    assert row["spread_p95"] < 0.05  # one part under one light: its pixels agree
    b = load_bundle(out)
    assert list(b.colour) == row["measured_colour"]
    assert np.linalg.norm(colour.chromaticity(np.array(b.colour)) - row["chromaticity"]) < 0.004
    before = _statuses(DEMO_BUNDLE)
    assert sum(s == OK for s, _ in before) == row["ok_poses"]
    assert _statuses(out) == before  # the colour check on, with the measured colour: the same ok poses

    # the same bundle told a wrong colour (a blue part): the check turns those poses down
    synth.edit_manifest(out, lambda m: m["object"].update(colour=[30, 60, 220]))
    wrong = _statuses(out)
    assert all(s != OK for s, _ in wrong)
    assert any("colour" in reason for s, reason in wrong if s != OK)


def test_refused_before_start(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("")
    cases = [
        (["--bundle", str(DEMO_BUNDLE), "--out", str(busy)], "--out"),
        (["--bundle", str(DEMO_BUNDLE), "--bundle", str(DEMO_BUNDLE), "--out", str(tmp_path / "new")], "--out"),
        (["--bundle", str(DEMO_BUNDLE), "--min-confidence", "2"], "--min-confidence"),
        (["--bundle", str(tmp_path)], "bundle"),
        ([], "--bundle"),
    ]
    for extra, word in cases:
        assert measure_colour.main([str(SCENE), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err, err
    assert not (tmp_path / "new").exists()
    assert measure_colour.main([str(tmp_path / "none"), "--bundle", str(DEMO_BUNDLE)]) == 2


def test_nothing_measured_without_enough_ok_poses(tmp_path, capsys):
    # two frames cannot give the ten ok poses asked for: nothing is written
    out = tmp_path / "b"
    assert measure_colour.main([str(SCENE), "--bundle", str(DEMO_BUNDLE), "--limit", "2",
                                "--min-poses", "10", "--out", str(out)]) == 3
    assert "nothing measured" in capsys.readouterr().err
    assert not any(Path(out).iterdir())


def test_the_command_is_rcvpose_edge_colour():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "edge.cli", "colour", "-h"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[2], timeout=120)
    assert p.returncode == 0 and "--out" in p.stdout and "--min-poses" in p.stdout


def test_a_stop_ends_it_with_nothing_written(tmp_path, monkeypatch, capsys):
    from edge import stop as stop_module

    class Stopped(stop_module.StopFlag):
        def install(self):
            self.set("SIGTERM")  # as if SIGTERM came before the first frame
            return self

    monkeypatch.setattr(measure_colour, "StopFlag", Stopped)
    out = tmp_path / "b"
    assert measure_colour.main([str(SCENE), "--bundle", str(DEMO_BUNDLE), "--out", str(out)]) == 143
    assert "interrupted" in capsys.readouterr().err
    assert not any(out.iterdir())
