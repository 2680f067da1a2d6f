"""Replay of the recorded sim_inputs/duck scenes through a bundle baked from
their own ground truth: the BOP conventions (K, depth scale, GT in mm,
model-to-camera) hold end to end on real recorded files, stereo depth
noise and clutter included."""
import json
from pathlib import Path

import numpy as np
import pytest

from edge import metrics
from tests.support import synthetic as synth
from edge.bundle import load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.replay import DEMO_SCENES, replay

bop = pytest.importorskip("edge.sources.bop_scene")
MODEL = DEMO_SCENES / "models" / "obj_000001.ply"
pytestmark = pytest.mark.skipif(not MODEL.is_file() or not (DEMO_SCENES / "000002").is_dir(),
                                reason="sim_inputs/duck not there")


def ply_vertices(path: Path) -> np.ndarray:
    """x, y, z of a binary little-endian PLY whose vertex properties are all float (BOP models)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert "format binary_little_endian 1.0" in header
    n, props, in_vertex = 0, [], False
    for line in header:
        f = line.split()
        if f[:2] == ["element", "vertex"]:
            n, in_vertex = int(f[2]), True
        elif f[:1] == ["element"]:
            in_vertex = False
        elif f[:1] == ["property"] and in_vertex:
            assert f[1] == "float", line
            props.append(f[2])
    v = np.frombuffer(data, np.float32, n * len(props), end).reshape(n, len(props))
    return v[:, [props.index("x"), props.index("y"), props.index("z")]].copy()


@pytest.fixture(scope="module")
def duck_points():
    pts = ply_vertices(MODEL)
    info = json.loads((DEMO_SCENES / "models" / "models_info.json").read_text())["1"]
    return np.asarray(pts, np.float32) / 1000.0, info["diameter"] / 1000.0


@pytest.mark.parametrize("scene, im_id", [("000001", 0), ("000002", 3), ("000002", 10)])
def test_baked_bundle_recovers_the_recorded_pose(tmp_path, duck_points, scene, im_id):
    pts, diameter = duck_points
    frame = next(iter(bop.read_scene(DEMO_SCENES / scene, im_ids=[im_id])))
    assert isinstance(frame, bop.Frame), frame
    gi = next(i for i, g in enumerate(frame.gt) if g.obj_id == 1)
    b = load_bundle(synth.bake_bundle_from_frame(tmp_path / "b", frame, gi, pts, diameter, 1, "duck", resize=(320, 240)))
    est = Estimator([b], EstimatorConfig(threads=1, icp=True))
    (r,) = est.estimate(frame.rgb, frame.depth_m(), frame.K)
    assert r.status == OK, r.reason
    g = frame.gt[gi]
    assert metrics.add(r.R, r.t, g.R, g.t, pts) < 0.1 * diameter


def test_replay_counts_every_recorded_frame(tmp_path, duck_points):
    pts, diameter = duck_points
    frame = next(iter(bop.read_scene(DEMO_SCENES / "000001", im_ids=[0])))
    b = load_bundle(synth.bake_bundle_from_frame(tmp_path / "b", frame, 0, pts, diameter, 1, "duck"))
    d = replay([DEMO_SCENES / "000001"], Estimator([b], EstimatorConfig(threads=1)), progress=False,
               limit=6).as_dict()
    assert d["frames"] == 6 and d["errors"] == 0 and d["targets"] == 6
    # the maps fit frame 0 only; the other views are scored honestly (mostly wrong)
    assert d["add_accuracy"] >= 1 / 6
