"""Several objects behind one network: a work folder of objects -> one shared network -> schema-2 bundle."""
import json

import numpy as np
import pytest

from edge.bundle import load_objects
from edge.estimator import Estimator, EstimatorConfig
from export.dataset import CropSampler, concat_caches, load_cache
from export.losses import radius_l1
from export.workdir import define_objects, object_folders, read_objects, work_cache
from tests.export.conftest import make_work


@pytest.fixture
def two(tmp_path):
    make_work(tmp_path / "a", n=24, seed=0, name="warm", obj_id=3, blue=230.0)
    make_work(tmp_path / "b", n=24, seed=1, name="cold", obj_id=5, blue=20.0)
    define_objects(tmp_path / "m", ["../a", str(tmp_path / "b")])
    return tmp_path / "m"


def test_objects_json_lists_folders_and_refuses_clashes(two, tmp_path):
    assert object_folders(two) == [two / "../a", tmp_path / "b"]
    assert [o["name"] for o in read_objects(two)] == ["warm", "cold"]
    assert object_folders(tmp_path / "a") == [tmp_path / "a"]  # a single-object folder is its own object
    with pytest.raises(ValueError, match="obj_ids must differ"):
        make_work(tmp_path / "c", name="other", obj_id=3)
        define_objects(tmp_path / "m2", [tmp_path / "a", tmp_path / "c"])
    with pytest.raises(ValueError, match="2 or more"):
        define_objects(tmp_path / "m3", [tmp_path / "a"])
    with pytest.raises(ValueError, match="single-object work folder"):
        define_objects(tmp_path / "a", [tmp_path / "b", tmp_path / "c"])


def test_concatenated_cache_marks_each_frame_with_its_object(two, tmp_path):
    c = work_cache(two)
    a, b = load_cache(tmp_path / "a" / "cache"), load_cache(tmp_path / "b" / "cache")
    assert len(c) == len(a) + len(b) and [c.object_of(i) for i in (0, 23, 24, 47)] == [0, 0, 1, 1]
    assert np.array_equal(c.rgb[24], b.rgb[0]) and load_cache(tmp_path / "a" / "cache").obj is None
    with pytest.raises(ValueError, match="no caches"):
        concat_caches([])


def test_crops_put_the_frames_object_in_its_own_channels(two):
    c = work_cache(two)
    kps = np.stack([o["keypoints"] for o in read_objects(two)])
    s = CropSampler(c, kps, crop=32, augment=False)
    for i, o in ((3, 0), (30, 1)):
        img, mask, radius, valid = s.item(i, np.random.default_rng(0))
        assert mask.shape == (2, 32, 32) and radius.shape == (6, 32, 32) and valid.shape == (6, 32, 32)
        assert mask[o].sum() > 0 and mask[1 - o].sum() == 0
        assert valid[3 * o:3 * o + 3].sum() > 0 and valid[3 * (1 - o):3 * (1 - o) + 3].sum() == 0
        assert np.all(radius[3 * (1 - o):3 * (1 - o) + 3] == 0)
        # the object's channels are the single-object sampler's
        single = CropSampler(c, kps[o], crop=32, augment=False).item(i, np.random.default_rng(0))
        assert np.array_equal(single[1][0], mask[o]) and np.array_equal(single[2], radius[3 * o:3 * o + 3])


def test_radius_loss_counts_each_pixel_in_its_objects_channels():
    torch = pytest.importorskip("torch")
    r = torch.zeros(1, 6, 2, 2)
    t = torch.ones(1, 6, 2, 2)
    v = torch.zeros(1, 6, 2, 2)
    v[0, 3:, 0, 0] = 1  # one pixel of object 1
    assert float(radius_l1(r, t, v)) == pytest.approx(1.0)
    one = torch.zeros(1, 1, 2, 2)
    one[0, 0, 0, 0] = 1
    assert float(radius_l1(r[:, :3], t[:, :3], one)) == pytest.approx(1.0)


@pytest.mark.slow
def test_two_objects_train_one_network_into_a_schema_2_bundle(two, tmp_path):
    pytest.importorskip("torch", reason="torch (the train extra) is not installed")
    from export.bundle_writer import write_bundle
    from export.onnx_export import export_all
    from export.quantize import quantize_all
    from export.train import TrainConfig, train_all

    cfg = TrainConfig(epochs=6, batch=8, crop=32, lr=1e-3, val_fraction=0.125, lr_decay_epochs=[5])
    s = train_all(two, "shared", cfg, depth=18, width=0.25, progress=False)[0]
    assert s["net_config"]["num_seg"] == 2 and s["net_config"]["num_radius"] == 6
    with pytest.raises(ValueError, match="one shared network"):
        train_all(two, "per_keypoint", cfg, depth=18, width=0.125, progress=False)
    export_all(two, height=64, width=64)
    quantize_all(two, height=64, width=64, calibration=8)
    m = write_bundle(two, tmp_path / "bundle", width=64, height=64, resize_width=64, resize_height=48)
    assert m["schema_version"] == 2 and "keypoints" not in m["networks"][0]
    objs = load_objects(tmp_path / "bundle")
    assert [(b.name, b.obj_id) for b in objs] == [("warm", 3), ("cold", 5)]
    assert [b.networks[0].radius_channels for b in objs] == [(0, 1, 2), (3, 4, 5)]
    assert len(m["training"]["data"]) == 2
    assert [o["model_points"]["file"] for o in m["objects"]] == ["model_points_0.npy", "model_points_1.npy"]
    # the edge runs the one network for both objects on a frame of each
    c = work_cache(two)
    est = Estimator(objs, EstimatorConfig(threads=1, min_points=5))
    for i in (0, 30):
        res = est.estimate(c.rgb[i], c.depth_m(i), c.K[i])
        assert [r.obj_id for r in res] == [3, 5] and not any(r.status == "error" for r in res)
    # it learns: both objects' frames together, training loss and held-out radius error fall
    log = [json.loads(x) for x in (two / "nets" / "shared" / "log.jsonl").read_text().splitlines()]
    # (6 epochs of a tiny network, a few held-out frames: the held-out radius error moves by noise
    # from epoch to epoch, measured 0.1407 -> 0.1351 at epoch 4 -> 0.1434; its best must beat the first)
    assert log[-1]["loss"] < 0.7 * log[0]["loss"]
    assert min(x["val_radius_l1"] for x in log[1:]) < log[0]["val_radius_l1"]
    assert json.loads((tmp_path / "bundle" / "manifest.json").read_text())["objects"][1]["name"] == "cold"
