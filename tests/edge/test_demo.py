"""`make demo` end to end (python -m edge.demo), and the shipped bundle's accuracy floor."""
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge.replay import DEMO_BUNDLE, DEMO_SCENES

ROOT = Path(__file__).resolve().parents[2]
DECODER = ROOT / "firmware_bridge" / "c" / "pose_decoder"
# fraction of frames correct under ADD at 10% of the diameter: issue 6's target for the
# unoccluded scene (000001). The shipped INT8 bundle measures 100% there.
ACCURACY_FLOOR = 0.9
# The occluded scene (000002): the target was 60%, now 70% (the one-command issue), which is the
# floor; the INT8 bundle (one new-object command, 90 minutes) measures 83.3% (20 of 24).
OCCLUDED_FLOOR = 0.7


def _run(args, timeout=300):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=timeout,
                          cwd=ROOT)


def test_demo_streams_poses_into_the_c_decoder():
    if not DECODER.exists():
        pytest.skip(f"{DECODER} not built (make c)")
    p = _run(["-m", "edge.demo", "--limit", "3"])
    assert p.returncode == 0, p.stderr[-2000:]
    out = p.stdout
    assert "controller (C pose_decoder on a pty) received" in out
    line = next(x for x in out.splitlines() if "received {" in x)
    kinds = ast.literal_eval(line[line.index("{"):line.index("}") + 1])
    assert kinds.get("POSE", 0) + kinds.get("STATUS", 0) == 3  # one per frame and object
    assert '"frames_bad": 0' in out
    d = json.loads(out.strip().splitlines()[-1])
    assert d["frames"] == 3 and d["errors"] == 0 and sum(d["statuses"].values()) == 3
    # what the controller got matches what the estimator said: a pose for ok /
    # low_confidence, a STATUS otherwise
    st = d["statuses"]
    assert kinds.get("POSE", 0) == st["ok"] + st["low_confidence"]
    assert kinds.get("POSE", 0) == out.count("  POSE obj ")


def _replay_shipped(scene_index: int, limit: int) -> dict:
    if not (DEMO_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"shipped bundle {DEMO_BUNDLE} not there yet (export issue builds it)")
    scenes = [s for s in sorted(DEMO_SCENES.glob("[0-9]*")) if (s / "scene_camera.json").is_file()]
    if len(scenes) <= scene_index:
        pytest.skip(f"no recorded scene {scene_index} under {DEMO_SCENES}")
    p = _run(["-m", "edge.cli", "replay", str(scenes[scene_index]), "--bundle", str(DEMO_BUNDLE), "--no-progress",
              "--limit", str(limit)])
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_shipped_bundle_finds_the_duck():
    """Segmentation works: every frame of both scenes has enough segmented pixels to vote."""
    for scene in (0, 1):
        d = _replay_shipped(scene, 8)
        assert d["frames"] == 8 and d["errors"] == 0 and d["targets"] == 8
        assert d["statuses"]["not_found"] == 0 and d["statuses"]["error"] == 0


@pytest.mark.slow
def test_shipped_bundle_accuracy_floor():
    d = _replay_shipped(0, 24)
    assert d["errors"] == 0 and d["targets"] == 24
    assert d["add_accuracy"] >= ACCURACY_FLOOR, d


@pytest.mark.slow
def test_shipped_bundle_occluded_floor():
    d = _replay_shipped(1, 24)
    assert d["errors"] == 0 and d["targets"] == 24
    assert d["add_accuracy"] >= OCCLUDED_FLOOR, d
    # confident poses are the right ones: ok means a pose the controller may act on
    assert d["statuses"]["ok"] >= 12  # measured 14 ok, 10 low_confidence (18 before the turned rival found far turns)
