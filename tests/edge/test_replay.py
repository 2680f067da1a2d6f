"""Replay of recorded BOP scenes: the main job. Scenes are written with the
simulation's SceneWriter from ray-cast frames; the bundle is a tiny real one."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.support import synthetic as synth
from tests.support.scenes import BOX, write_box_scene
from edge.bundle import load_bundle
from edge.estimator import Estimator, EstimatorConfig
from edge.replay import replay
from edge.sinks import OverlaySink, ResultsSink
from edge.results import read_results

bop = pytest.importorskip("edge.sources.bop_scene")
ROOT = Path(__file__).resolve().parents[2]


def write_scene(root: Path, n: int = 4) -> Path:
    return write_box_scene(root, n)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return synth.make_bundle(tmp_path_factory.mktemp("rb") / "box")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("rs") / "000001")


def _cli(*args, timeout=120):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    return subprocess.run([sys.executable, "-m", "edge.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=ROOT)


def test_replay_scores_the_scene(scene, bundle_dir, tmp_path):
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1))
    s = replay([scene], est, [ResultsSink(tmp_path / "r.csv"), OverlaySink(tmp_path / "ov", est.bundles)])
    d = s.as_dict()
    assert d["frames"] == 4 and d["errors"] == 0 and d["statuses"]["ok"] == 4
    assert d["add_accuracy"] == 1.0 and d["auc"] > 0.95 and d["keypoint_error_mm"] < 3
    assert set(d["ms"]) >= {"read", "infer", "vote", "horn", "icp", "total"}
    rows = read_results(tmp_path / "r.csv")
    assert [(r["scene_id"], r["im_id"], r["obj_id"]) for r in rows] == [(1, i, 1) for i in range(4)]
    np.testing.assert_allclose(rows[0]["t"], BOX.t, atol=0.003)
    np.testing.assert_allclose(rows[0]["R"], BOX.R, atol=0.05)
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == [f"000001_{i:06d}.png" for i in range(4)]


def test_results_csv_is_bop_format(scene, bundle_dir, tmp_path):
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1))
    replay([scene], est, [ResultsSink(tmp_path / "r.csv")], limit=1)
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    f = lines[1].split(",")
    assert len(f) == 7 and len(f[4].split(" ")) == 9 and len(f[5].split(" ")) == 3
    assert abs(float(f[5].split(" ")[2]) - BOX.t[2] * 1000) < 3  # millimetres


def test_bad_frames_are_counted_and_the_loop_goes_on(tmp_path, bundle_dir):
    scene = write_scene(tmp_path / "000002", n=6)
    depth_dir = next(p for p in (scene / "depth").iterdir()).parent
    rgb_files = sorted((scene / "rgb").iterdir())
    depth_files = sorted(depth_dir.iterdir())
    rgb_files[1].write_bytes(b"\x89PNG\r\n\x1a\n not really a png")  # corrupt PNG
    depth_files[2].unlink()  # missing file
    import cv2
    cv2.imwrite(str(depth_files[3]), np.zeros((480, 640), np.uint16))  # all-zero depth
    cv2.imwrite(str(rgb_files[4]), np.zeros((100, 100, 3), np.uint8))  # wrong size
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1))
    d = replay([scene], est).as_dict()
    assert d["frames"] == 6
    assert d["errors"] == 4, d
    assert d["statuses"]["ok"] == 2
    assert d["targets"] == 2 and d["add_accuracy"] == 1.0  # frame errors are not scored as misses
    assert sum(d["error_reasons"].values()) == 4


def test_cli_replay_last_line_is_json(scene, bundle_dir, tmp_path):
    p = _cli("replay", scene, "--bundle", bundle_dir, "--results", tmp_path / "out.csv", "--threads", "1",
             "--no-progress", "--icp")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout.strip().splitlines()[-1])
    for k in ("frames", "errors", "add_accuracy", "auc", "fps", "ms"):
        assert k in d
    assert d["frames"] == 4 and d["add_accuracy"] == 1.0 and d["fps"] > 0
    assert (tmp_path / "out.csv").is_file()
    assert d["ms"]["fit"] > 0


def test_cli_replay_without_the_radial_fit(scene, bundle_dir):
    p = _cli("replay", scene, "--bundle", bundle_dir, "--threads", "1", "--no-progress", "--no-radial-fit")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout.strip().splitlines()[-1])
    assert d["frames"] == 4 and d["add_accuracy"] == 1.0 and d["ms"]["fit"] == 0


def test_cli_refuses_a_bad_bundle_before_start(scene, bundle_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["radius_scale"] = 0.01  # contradicts units.radius = dm
    (bad / "manifest.json").write_text(json.dumps(m))
    p = _cli("replay", scene, "--bundle", bad, "--no-progress")
    assert p.returncode == 2
    assert "refusing bundle" in p.stderr and "radius_scale" in p.stderr
    assert p.stdout.strip() == ""  # no frame was processed


def test_sigterm_stops_replay_cleanly_with_a_summary(tmp_path, bundle_dir):
    import signal

    scene = write_scene(tmp_path / "000003", n=3)
    # a split folder with the same scene many times: long enough to interrupt
    split = tmp_path / "split"
    split.mkdir()
    for i in range(40):
        (split / f"{i:06d}").symlink_to(scene, target_is_directory=True)
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    p = subprocess.Popen([sys.executable, "-m", "edge.cli", "replay", str(split), "--bundle", str(bundle_dir),
                          "--no-progress", "--per-frame", "--icp", "--results", str(tmp_path / "r.csv")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    first = p.stdout.readline()  # the first frame is done
    assert first.startswith("frame "), first + p.stderr.read()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 143, err  # 128 + SIGTERM: interrupted, with a summary
    assert "interrupted: SIGTERM" in out
    d = json.loads(out.strip().splitlines()[-1])
    assert 1 <= d["frames"] < 120
    assert len(read_results(tmp_path / "r.csv")) == d["statuses"]["ok"]  # every estimate was written


def test_cli_two_bundles_two_objects(tmp_path):
    boxes = [synth.Box(synth.EXTENT, synth.R_DEFAULT, np.array([-0.07, 0.0, 0.55]), obj_id=1),
             synth.Box(np.array([0.05, 0.05, 0.07]), synth.rotation(-0.3, 0.7, 1.0), np.array([0.08, 0.03, 0.6]),
                       obj_id=2)]
    rgb, depth, _ = synth.render(boxes)
    w = bop.SceneWriter(tmp_path / "000004", 4)
    for i in range(2):
        w.add(i, rgb, depth, synth.K_DEFAULT, 1.0, gt=[bop.GroundTruth(b.obj_id, b.R, b.t) for b in boxes])
    w.close()
    dirs = [synth.make_bundle(tmp_path / f"b{i}", boxes, which=i) for i in range(2)]
    p = _cli("replay", tmp_path / "000004", "--bundle", dirs[0], "--bundle", dirs[1], "--no-progress",
             "--results", tmp_path / "r.csv", "--threads", "1")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout.strip().splitlines()[-1])
    assert d["frames"] == 2 and d["statuses"]["ok"] == 4 and d["targets"] == 4 and d["add_accuracy"] == 1.0
    rows = read_results(tmp_path / "r.csv")
    assert sorted((r["im_id"], r["obj_id"]) for r in rows) == [(0, 1), (0, 2), (1, 1), (1, 2)]
    assert {r["scene_id"] for r in rows} == {4}


def test_bench_replay_reports_fps_and_stages(scene, bundle_dir):
    p = _cli("bench", "replay", scene, "--bundle", bundle_dir, "--warmup", "1", "--repeat", "2", "--threads", "1")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    d = json.loads(lines[-1])
    assert d["bench"] == "replay" and d["frames"] == 4 and d["fps"] > 0
    assert all(d["ms"][k] >= 0 for k in ("read", "preprocess", "infer", "vote", "horn", "icp", "total"))
    assert any(line.strip().startswith("vote") and "ms/frame" in line for line in lines)


def test_cli_refuses_a_folder_that_is_not_a_scene(tmp_path, bundle_dir):
    (tmp_path / "empty").mkdir()
    p = _cli("replay", tmp_path / "empty", "--bundle", bundle_dir, "--no-progress")
    assert p.returncode == 2 and "not a BOP scene" in p.stderr


def test_pipelined_replay_gives_the_same_poses(scene, bundle_dir, tmp_path):
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1))
    replay([scene], est, [ResultsSink(tmp_path / "seq.csv")])
    d = replay([scene], est, [ResultsSink(tmp_path / "pipe.csv")], pipeline=True).as_dict()
    assert d["frames"] == 4 and d["statuses"]["ok"] == 4 and d["ms"]["infer"] > 0
    # the latency runs from the frame's read, before its network pass in the reader thread
    assert d["latency_ms"]["p50"] >= d["ms"]["infer"] + d["ms"]["vote"] - 1.0, d
    seq, pipe = read_results(tmp_path / "seq.csv"), read_results(tmp_path / "pipe.csv")
    assert [(r["im_id"], r["obj_id"]) for r in pipe] == [(r["im_id"], r["obj_id"]) for r in seq]
    for a, b in zip(seq, pipe):
        np.testing.assert_array_equal(a["R"], b["R"])
        np.testing.assert_array_equal(a["t"], b["t"])


def test_pipelined_replay_reports_bad_frames_and_goes_on(tmp_path, bundle_dir):
    import cv2

    scene = write_scene(tmp_path / "000002", n=4)
    depth_files = sorted(next(p for p in (scene / "depth").iterdir()).parent.iterdir())
    (scene / "rgb" / sorted(p.name for p in (scene / "rgb").iterdir())[1]).write_bytes(b"not a png")
    cv2.imwrite(str(depth_files[2]), np.zeros((480, 640), np.uint16))  # all-zero depth: the estimator refuses it
    est = Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1))
    d = replay([scene], est, pipeline=True).as_dict()
    assert d["frames"] == 4 and d["errors"] == 2 and d["statuses"]["ok"] == 2, d
    assert any("depth has no valid pixel" in r for r in d["error_reasons"]), d["error_reasons"]
