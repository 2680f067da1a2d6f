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
# fraction of sim_inputs/duck frames correct under ADD at 10% of the diameter;
# the floor sits below what the shipped INT8 bundle measured, to catch regressions
ACCURACY_FLOOR = 0.5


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
    assert "POSE obj " in out and '"frames_bad": 0' in out
    d = json.loads(out.strip().splitlines()[-1])
    assert d["frames"] == 3 and d["errors"] == 0 and d["statuses"]["ok"] >= 1


def test_shipped_bundle_accuracy_floor():
    if not (DEMO_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"shipped bundle {DEMO_BUNDLE} not there yet (export issue builds it)")
    scenes = [s for s in sorted(DEMO_SCENES.glob("[0-9]*")) if (s / "scene_camera.json").is_file()]
    if not scenes:
        pytest.skip(f"no recorded scenes under {DEMO_SCENES}")
    p = _run(["-m", "edge.cli", "replay", str(scenes[0]), "--bundle", str(DEMO_BUNDLE), "--no-progress",
              "--limit", "20"])
    assert p.returncode == 0, p.stderr[-2000:]
    d = json.loads(p.stdout.strip().splitlines()[-1])
    assert d["errors"] == 0 and d["targets"] > 0
    assert d["add_accuracy"] >= ACCURACY_FLOOR, d
