"""Schema-2 bundles: several objects behind one network, one network pass per frame for all of them.

Real onnxruntime sessions on a tiny baked network (tests.support.synthetic.make_multi_bundle):
seg channel k and radius channels 3k..3k+2 are object k's.
"""
import json

import numpy as np
import pytest

from edge import metrics
from edge.bundle import MANIFEST, BundleError, load_bundle, load_objects, write_manifest
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.scoring import score_frame
from edge.sources.bop_scene import GroundTruth
from edge.startup import load_bundles
from tests.support import synthetic as synth

K = synth.K_DEFAULT
BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
OTHER = synth.Box(synth.EXTENT, synth.rotation(-0.3, 0.4, 1.1), np.array([-0.13, 0.03, 0.55]), obj_id=2)
SCENE = [BOX, OTHER]


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    return synth.make_multi_bundle(tmp_path_factory.mktemp("multi") / "two", [(BOX, "a", None), (OTHER, "b", None)],
                                   SCENE)


def test_each_object_reads_its_own_channels_and_the_network_runs_once(multi):
    objs = load_objects(multi)
    assert [(b.name, b.obj_id) for b in objs] == [("a", 1), ("b", 2)]
    assert [b.networks[0].seg_channel for b in objs] == [0, 1]
    assert all(b.manifest["schema_version"] == 2 and "objects" in b.manifest for b in objs)  # the whole manifest
    assert [b.networks[0].radius_channels for b in objs] == [(0, 1, 2), (3, 4, 5)]
    est = Estimator(objs, EstimatorConfig(threads=1))
    sessions = {id(s.session) for o in est.objects for s in o.networks.sessions}
    assert len(sessions) == 1  # one session for both objects
    session = est.objects[0].networks.sessions[0].session
    calls = []
    real_run = session.run

    class Counting:
        def __getattr__(self, name):
            return getattr(session, name)

        def run(self, *a, **k):
            calls.append(1)
            return real_run(*a, **k)

    for o in est.objects:
        o.networks.sessions[0].session = Counting()
    rgb, depth, _ = synth.render(SCENE)
    rs = est.estimate(rgb, depth.astype(np.float32) / 1000, K)
    assert len(calls) == 1  # one whole-frame pass served both objects (no zoom spec in the tiny bundle)
    assert [r.obj_id for r in rs] == [1, 2] and all(r.status == OK for r in rs)
    for r, box in zip(rs, SCENE):
        assert metrics.add(r.R, r.t, box.R, box.t, objs[0].model_points) < 0.02 * objs[0].diameter
    gts = [GroundTruth(obj_id=b.obj_id, R=b.R, t=b.t, visib_fract=1.0) for b in SCENE]
    s = score_frame(rs, gts, objs)
    assert [t.correct for t in s.targets] == [True, True] and s.false_positives == 0


def test_load_bundle_wants_one_object_and_startup_takes_every_object(multi):
    with pytest.raises(BundleError, match="holds 2 objects .a, b.; load them with load_objects"):
        load_bundle(multi)
    assert [b.obj_id for b in load_bundles([str(multi)])] == [1, 2]


def _edited(multi, tmp_path, fn):
    import shutil

    root = tmp_path / "edited"
    shutil.copytree(multi, root)
    m = json.loads((root / MANIFEST).read_text())
    fn(m)
    write_manifest(root, m)
    return root


@pytest.mark.parametrize("edit, why", [
    (lambda m: m["objects"][1].update(obj_id=1), "objects obj_ids must differ, got [1, 1]"),
    (lambda m: m["objects"][1].update(diameter=-1.0), "objects[1].diameter must be finite and > 0"),
    (lambda m: m["objects"][0].pop("keypoints"), "objects[0].keypoints is missing"),
    (lambda m: m.update(objects=[]), "objects is empty"),
    (lambda m: m.update(networks=m["networks"] * 2), "must hold exactly one network in schema_version 2"),
    (lambda m: m["objects"].append(dict(m["objects"][0], obj_id=3)), "seg output shape"),
    (lambda m: m.update(schema_version=3), "schema_version 3 not supported (this runtime reads 1, 2)"),
])
def test_bad_multi_object_manifests_are_refused_in_one_line(multi, tmp_path, edit, why):
    root = _edited(multi, tmp_path, edit)
    with pytest.raises(BundleError) as e:
        load_objects(root)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"bundle {root}: ") and why in msg, msg


def test_object_copies_share_one_network_or_get_their_own(multi):
    from edge.replay import object_copies

    b = load_objects(multi)[0]
    shared, separate = object_copies(b, 3, False), object_copies(b, 3, True)
    assert [c.obj_id for c in shared] == [1, 2, 3] and [c.name for c in shared] == ["a", "a1", "a2"]
    sessions = lambda bs: {id(s.session) for o in Estimator(bs, EstimatorConfig(threads=1)).objects
                           for s in o.networks.sessions}
    assert len(sessions(shared)) == 1 and len(sessions(separate)) == 3


def test_bench_prints_fps_against_the_object_count(capsys):
    from edge.replay import bench

    assert bench(["--objects", "1,2", "--limit", "1", "--warmup", "0"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out.strip().splitlines()[-1])
    assert [r["objects"] for r in d["rows"]] == [1, 2] and all(r["fps"] > 0 for r in d["rows"])
    assert "objects  2:" in out and "one network for all" in out
    assert bench(["--objects", "0,x"]) == 2
    assert bench(["--max-instances", "0"]) == 2 and "--max-instances must be in 1..255" in capsys.readouterr().err


def test_a_pixel_two_objects_claim_goes_to_the_surer_channel(multi):
    a, b = (o.networks.sessions[0] for o in Estimator(load_objects(multi), EstimatorConfig(threads=1)).objects)
    h, w = a.spec.resize_height, a.spec.resize_width
    seg = np.zeros((1, 2, h, w), np.float32)
    seg[0, 0] = 0.9
    seg[0, 1, :, : w // 2] = 0.95  # b is surer on the left half, a on the right
    seg[0, 1, :, w // 2:] = 0.6
    radius = np.arange(6, dtype=np.float32).reshape(1, 6, 1, 1) * np.ones((1, 6, h, w), np.float32)
    sa, sb = a.crop(seg, radius), b.crop(seg, radius)
    assert (sa.seg[:, : w // 2] == 0).all() and (sa.seg[:, w // 2:] == np.float32(0.9)).all()
    assert (sb.seg[:, : w // 2] == np.float32(0.95)).all() and (sb.seg[:, w // 2:] == 0).all()
    assert (sa.radius[:, 0, 0] == [0, 1, 2]).all() and (sb.radius[:, 0, 0] == [3, 4, 5]).all()
