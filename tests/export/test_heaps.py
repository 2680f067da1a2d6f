"""Heap frames (WORK/bins): several objects and copies in one training frame, every instance labelled."""
from types import SimpleNamespace

import numpy as np
import pytest

from export.dataset import MAX_INSTANCES, CropSampler, concat_caches, instance_label, load_cache, write_cache
from export.targets import radius_targets
from export.train import split, split_frames
from export.workdir import BINS, canonicalize, define_objects, read_objects, work_cache
from tests.export.conftest import HALF, H, W, make_work

K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])


def _rz(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def heap_sample(instances: list[tuple[int, float, float, float]]) -> SimpleNamespace:
    """A frame of square patches (conftest's object) facing the camera: (object index, x m, z m, angle) each,
    the nearest in front; export.sim.bin_scene.BinSample's fields."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    depth = np.full((H, W), 1.0)
    owner = np.full((H, W), -1)
    poses = []
    for j, (o, x, z, a) in enumerate(instances):
        R, t = _rz(a), np.array([x, 0.0, z])
        P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, np.full(u.shape, z)], -1)
        m = (P - t) @ R
        on = (np.abs(m[..., 0]) < HALF) & (np.abs(m[..., 1]) < HALF) & (z < depth)
        depth[on], owner[on] = z, j
        poses.append((o, R, t))
    rgb = np.where((owner >= 0)[..., None], 200, 40).astype(np.uint8) * np.ones(3, np.uint8)
    return SimpleNamespace(rgb=rgb, depth=depth.astype(np.float32), depth_noisy=depth.astype(np.float32), K=K,
                           instances=[(o, R, t, owner == j) for j, (o, R, t) in enumerate(poses)])


HEAP = [(0, -0.10, 0.50, 0.3), (0, -0.03, 0.52, 1.0), (1, 0.06, 0.48, 2.0)]  # two copies of 0, one of 1


@pytest.fixture
def heaps(tmp_path):
    """A two-object work folder (conftest's squares) with two heap frames in WORK/bins/cache."""
    make_work(tmp_path / "a", n=8, seed=0, name="warm", obj_id=3)
    make_work(tmp_path / "b", n=8, seed=1, name="cold", obj_id=5, blue=20.0)
    work = tmp_path / "m"
    define_objects(work, [str(tmp_path / "a"), str(tmp_path / "b")])
    write_cache([heap_sample(HEAP), heap_sample(HEAP[::-1])], work / BINS / "cache", W, H, 2, progress=False)
    return work


def test_a_heap_frame_is_stored_with_every_instance(heaps):
    c = load_cache(heaps / BINS / "cache")
    assert c.mask.max() == 3 and c.obj.tolist() == [0, 1]
    assert c.more_obj.shape == (2, MAX_INSTANCES) and c.more_obj[0, :3].tolist() == [0, 1, -1]
    got = c.instances(0)
    assert [o for o, _, _ in got] == [0, 0, 1]
    for (o, R, t), (o2, x, z, a) in zip(got, HEAP):
        assert np.allclose(R, _rz(a)) and np.allclose(t, [x, 0, z])
    assert (c.mask[0] == 2).sum() > 0 and not c.single().any()
    # a single-object sample keeps the old format: 0/1 mask, no heap fields
    label, poses = instance_label(SimpleNamespace(mask_visib=c.mask[0] == 1, R=np.eye(3), t=np.zeros(3)))
    assert label.dtype == np.uint8 and label.max() == 1 and poses[0][0] == -1
    with pytest.raises(ValueError, match="1 to 16 instances"):
        instance_label(heap_sample([(0, 0.0, 0.5, 0.0)] * 17))


def test_concatenated_with_single_object_frames_each_frame_keeps_its_objects(heaps):
    c = work_cache(heaps)
    assert len(c) == 18 and c.single().tolist() == [True] * 16 + [False] * 2
    assert [c.object_of(i) for i in (0, 8, 16, 17)] == [0, 1, 0, 1]
    assert (c.more_obj[:16] == -1).all() and [o for o, _, _ in c.instances(17)] == [1, 0, 0]
    with pytest.raises(ValueError, match="no caches"):
        concat_caches([])


def test_crops_put_every_instance_in_its_objects_channels(heaps):
    c = work_cache(heaps)
    kps = np.stack([o["keypoints"] for o in read_objects(heaps)])
    s = CropSampler(c, kps, crop=96, augment=False, object_fraction=1.0)
    y0, x0 = s._origin(16, np.random.default_rng(0))  # the crop item draws first
    img, mask, radius, valid = s.item(16, np.random.default_rng(0))
    rows, cols = slice(max(y0, 0), min(y0 + 96, H)), slice(max(x0, 0), min(x0 + 96, W))
    crop = (slice(rows.start - y0, rows.stop - y0), slice(cols.start - x0, cols.stop - x0))
    label, depth = c.mask[16][rows, cols], c.depth_m(16)
    for o in (0, 1):
        mine = [j for j, (oj, _, _) in enumerate(c.instances(16)) if oj == o]
        want = np.isin(label, [j + 1 for j in mine])
        assert np.array_equal(mask[o][crop] > 0, want) and mask[o].sum() == want.sum() > 0
        for j in mine:  # each copy's radii are to its own keypoints
            _, R, t = c.instances(16)[j]
            r, v = radius_targets(depth, c.K[16], c.mask[16] == j + 1, R, t, kps[o])
            r, v = r[:, rows, cols], v[rows, cols]
            assert v.any() and np.allclose(radius[3 * o:3 * o + 3][:, crop[0], crop[1]][:, v], r[:, v])
            assert (valid[3 * o:3 * o + 3][:, crop[0], crop[1]][:, v] == 1).all()
    assert valid.sum() == 3 * (c.mask[16][rows, cols] > 0).sum()


def test_heap_frames_always_train_and_the_held_out_frames_are_as_before(heaps):
    c = work_cache(heaps)
    train, val = split_frames(c, 0.25, seed=0)
    assert {16, 17} <= set(train.tolist()) and not {16, 17} & set(val.tolist())
    a, b = split(16, 0.25, seed=0)
    assert np.array_equal(val, b) and np.array_equal(train[:-2], a)


def test_symmetric_instances_of_heaps_are_canonical_too(heaps):
    from edge.sources.bop_scene import model_symmetries
    from export.symmetry import canonical_poses

    c = work_cache(heaps)  # objects without symmetries: poses as rendered
    assert np.allclose(c.more_R[16, 0], _rz(1.0))
    objs = read_objects(heaps)
    half_turn = np.eye(4)
    half_turn[:3, :3] = _rz(np.pi)
    objs[0]["symmetries_discrete"] = [half_turn.ravel().tolist()]
    canonicalize(c, objs)
    d, k = model_symmetries(objs[0])
    R, _ = canonical_poses(_rz(1.0)[None], np.array([[-0.03, 0, 0.52]]), d, k)
    assert np.allclose(c.more_R[16, 0], R[0]) and np.allclose(c.more_R[16, 1], _rz(2.0))  # object 1 as it was


def test_a_single_object_work_folder_trains_on_heaps_of_its_copies(tmp_path):
    work = make_work(tmp_path / "one", n=8)
    copies = [(0, -0.10, 0.50, 0.3), (0, -0.03, 0.52, 1.0), (0, 0.06, 0.48, 2.0)]
    write_cache([heap_sample(copies)], work / BINS / "cache", W, H, 1, progress=False)
    c = work_cache(work)
    assert len(c) == 9 and c.single().tolist() == [True] * 8 + [False]
    kps = read_objects(work)[0]["keypoints"]
    img, mask, radius, valid = CropSampler(c, kps, crop=96, augment=False, object_fraction=1.0).item(
        8, np.random.default_rng(0))
    assert mask.shape == (1, 96, 96) and valid.shape == (1, 96, 96) and radius.shape == (3, 96, 96)
    assert mask.sum() == valid.sum() == (c.mask[8] > 0).sum()  # every copy in the one channel
