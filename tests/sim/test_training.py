"""Training-sample stream: deterministic, sharded, cached, and its labels agree with the pose."""
import numpy as np
import pytest

from export.sim.camera import project
from export.sim.training import SceneConfig, Sample, iter_training_samples

from .helpers import iou, projected_silhouette

W, H = 160, 120


@pytest.fixture(scope="module")
def samples(duck_obj):
    return list(iter_training_samples(duck_obj, 6, seed=7, width=W, height=H, progress=False))


def test_sample_fields(samples, small_K):
    for s in samples:
        assert s.rgb.shape == (H, W, 3) and s.rgb.dtype == np.uint8
        for a in (s.depth, s.depth_noisy):
            assert a.shape == (H, W) and a.dtype == np.float32
        assert s.mask.dtype == bool and s.mask_visib.dtype == bool
        assert s.R.shape == (3, 3) and s.t.shape == (3,)
        np.testing.assert_allclose(s.R @ s.R.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(s.K, small_K)


def test_labels_agree_with_pose(samples, duck_obj):
    for s in samples:
        sil = projected_silhouette(duck_obj.vertices, duck_obj.faces, s.R, s.t, s.K, (H, W))
        assert iou(sil, s.mask) > 0.98  # silhouettes of ~100 px: 1-2 px of edge ties
        assert not (s.mask_visib & ~s.mask).any()
        assert s.visib_fract >= 0.25
        pc = duck_obj.vertices @ s.R.T + s.t
        uv = project(pc, s.K)
        assert (uv >= 0).all() and (uv[:, 0] <= W - 1).all() and (uv[:, 1] <= H - 1).all()
        zc = (duck_obj.bbox_center @ s.R.T + s.t)[2]
        assert 0.35 <= zc <= 1.2
        z = s.depth[s.mask_visib]
        assert z.min() >= pc[:, 2].min() - 1e-3 and z.max() <= pc[:, 2].max() + 1e-3
        ok = s.mask_visib & (s.depth_noisy > 0)
        if ok.sum() >= 20:  # tiny silhouettes are all edge band / shadow at 160x120
            err = np.abs(s.depth_noisy[ok] - s.depth[ok])
            assert np.median(err) < 0.01


def test_clutter_occludes_sometimes(duck_obj):
    vis = [s.visib_fract for s in iter_training_samples(duck_obj, 12, seed=1, width=W, height=H, progress=False)]
    assert min(vis) < 0.95 and max(vis) == 1.0


def test_deterministic_and_sharded(samples, duck_obj):
    again = list(iter_training_samples(duck_obj, 2, seed=7, width=W, height=H, start=3, progress=False))
    for a, b in zip(samples[3:5], again):
        assert a.index == b.index
        for k in Sample._ARRAYS:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert not np.array_equal(samples[0].rgb, samples[1].rgb)


def test_cache_round_trip(duck_obj, tmp_path):
    first = list(iter_training_samples(duck_obj, 2, seed=3, width=W, height=H, clutter=False,
                                       cache_dir=tmp_path, progress=False))
    files = sorted(tmp_path.rglob("*.npz"))
    assert [f.name for f in files] == ["000000.npz", "000001.npz"]
    with np.load(files[0], allow_pickle=False) as z:  # no pickled objects inside
        assert set(z.files) >= set(Sample._ARRAYS)
    second = list(iter_training_samples(duck_obj, 2, seed=3, width=W, height=H, clutter=False,
                                        cache_dir=tmp_path, progress=False))
    for a, b in zip(first, second):
        for k in Sample._ARRAYS:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    other = list(iter_training_samples(duck_obj, 1, seed=4, width=W, height=H, clutter=False,
                                       cache_dir=tmp_path, progress=False))
    assert len(list(tmp_path.iterdir())) == 2 and not np.array_equal(other[0].rgb, first[0].rgb)
    assert all(s.visib_fract == 1.0 for s in first)  # no clutter: nothing occludes


def test_custom_K_and_config(duck_obj):
    K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
    cfg = SceneConfig(distance=(0.5, 0.6), clutter=False, backdrop_prob=0.0)
    s = next(iter(iter_training_samples(duck_obj, 1, seed=0, width=W, height=H, K=K, config=cfg, progress=False)))
    np.testing.assert_array_equal(s.K, K)
    assert 0.5 <= (duck_obj.bbox_center @ s.R.T + s.t)[2] <= 0.6
    assert (s.depth[~s.mask] == 0).all()  # no backdrop: depth only on the object


def test_untextured_target_takes_random_looks_and_nothing_else_changes(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from export.sim.objects import load_mesh_object

    trimesh.creation.box(extents=(0.08, 0.06, 0.05)).export(str(tmp_path / "box.ply"))
    box = load_mesh_object(tmp_path / "box.ply", scale=1.0, name="box", obj_id=1)

    def stream(looks: float):
        cfg = SceneConfig(clutter=False, untextured_looks=looks)
        return list(iter_training_samples(box, 12, seed=3, width=W, height=H, config=cfg, progress=False))

    def chroma(s):  # max - min of the object's mean colour: ~0 for its flat grey
        c = s.rgb[s.mask_visib].astype(float).mean(0)
        return c.max() - c.min()

    grey, looks = stream(0.0), stream(SceneConfig().untextured_looks)
    assert max(map(chroma, grey)) < 15  # white-balance error and noise only
    assert sum(chroma(s) > 25 for s in looks) >= 6
    for a, b in zip(grey, looks):  # poses, masks and depth do not depend on the looks
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.mask_visib, b.mask_visib)
        np.testing.assert_array_equal(a.depth, b.depth)


def test_a_stream_draws_its_distractors_from_the_whole_catalogue(duck_obj, small_K):
    from export.sim.objects import distractor_catalogue
    from export.sim.training import TrainingScene

    every = TrainingScene(duck_obj, W, H, small_K, seed=3)
    some = TrainingScene(duck_obj, W, H, small_K, seed=3, config=SceneConfig(n_distractor_meshes=16))
    try:
        names = sorted(d.name for d in every.distractors)
        assert len(names) == len(distractor_catalogue(duck_obj)) > 16 and len(some.distractors) == 16
        assert {d.name for d in some.distractors} <= set(names)
    finally:
        every.close()
        some.close()


def test_look_alikes_get_their_share_of_the_distractor_draws():
    import trimesh

    from export.sim.objects import MeshObject
    from export.sim.training import distractor_weights

    def mesh(tm, name):
        return MeshObject(name, 0, np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32))

    target = mesh(trimesh.creation.icosphere(3, radius=0.035), "peach")
    others = [mesh(trimesh.creation.box((0.05 + 0.02 * i, 0.1, 0.2)), f"box{i}") for i in range(6)]
    others += [mesh(trimesh.creation.icosphere(3, radius=0.03 + 0.005 * i), f"ball{i}") for i in range(3)]
    p = distractor_weights(target, others, 0.6, 3)
    np.testing.assert_allclose(p[6:], 0.2)  # the three balls share 60%
    np.testing.assert_allclose(p[:6], 0.4 / 6)
    assert distractor_weights(target, others, 0.0, 3) is None
    assert distractor_weights(target, others, 0.5, 9) is None  # all of them: even draws
    with pytest.raises(ValueError, match="lookalike_share"):
        distractor_weights(target, others, 1.5, 3)


def test_a_training_stream_draws_look_alikes_more_often(duck_obj, small_K):
    from export.sim.objects import lookalikes
    from export.sim.training import TrainingScene

    scene = TrainingScene(duck_obj, W, H, small_K, seed=3)
    try:
        near = lookalikes(duck_obj, scene.distractors, SceneConfig().n_lookalikes)
        assert scene.draw_p[near].sum() == pytest.approx(SceneConfig().lookalike_share)
        assert scene.draw_p.sum() == pytest.approx(1.0)
    finally:
        scene.close()


def test_a_known_colour_is_the_look_of_most_frames(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from export.sim.objects import load_mesh_object, parse_colour, with_colour

    trimesh.creation.box(extents=(0.08, 0.06, 0.05)).export(str(tmp_path / "box.ply"))
    red = with_colour(load_mesh_object(tmp_path / "box.ply", scale=1.0, name="box", obj_id=1), parse_colour("200,30,30"))
    cfg = SceneConfig(clutter=False)
    own = 0
    for s in iter_training_samples(red, 16, seed=3, width=W, height=H, config=cfg, progress=False):
        c = s.rgb[s.mask_visib].astype(float).mean(0)
        own += bool(c[0] > 1.8 * c[1] and c[0] > 1.8 * c[2])  # red, whatever the light and white balance
    assert own >= 9  # 3 in 4 expected (known_colour_looks 0.25); the grey mesh's own look is in 1 in 4


def _resting_scene(obj, K, seed, up_cam, cfg):
    """A TrainingScene whose target rests on a support of upward normal up_cam (camera frame), flat on
    its model z (a pose new-object --poses resting could draw), and a record of the bodies added."""
    from export.sim.training import TrainingScene

    class Resting(TrainingScene):
        def _object_pose(self, rng):
            _, _, c, _ = super()._object_pose(rng)
            z = np.asarray(up_cam, float) / np.linalg.norm(up_cam)
            x = np.cross([0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z], axis=1)  # model z along up
            return R, c - R @ self.obj.bbox_center, c, z

    scene = Resting(obj, W, H, K, seed, cfg)
    added = {}
    add = scene.scene.add

    def recording_add(mesh, *a, **k):
        body = add(mesh, *a, **k)
        added[body] = mesh
        return body

    scene.scene.add = recording_add
    return scene, added


def _lowest(mesh, R, t, up):
    return float(((mesh.vertices.astype(np.float64) @ R.T + t) @ up).min())


def test_on_a_table_the_target_and_the_distractors_rest_on_one_support(duck_obj, small_K):
    up = np.array([0.0, -0.8, -0.6])  # seen from 37 degrees above the table
    up /= np.linalg.norm(up)
    scene, added = _resting_scene(duck_obj, small_K, 4, up, SceneConfig(table_share=1.0))
    try:
        resting = 0
        for i in range(6):
            s = scene.sample(i)
            Rb, tb = scene.scene.get_pose(scene.backdrop)
            np.testing.assert_allclose(Rb[:, 2], up, atol=1e-6)  # the backdrop is the support
            plane = float(tb @ up)
            assert _lowest(duck_obj, s.R, s.t, up) == pytest.approx(plane, abs=1e-6)  # the target lies on it
            for b in scene._live:
                R, t = scene.scene.get_pose(b)
                assert _lowest(added[b], R, t, up) == pytest.approx(plane, abs=1e-5)  # and so does every other
                resting += 1
        assert resting > 0
    finally:
        scene.close()


def test_samples_without_a_support_are_the_same_whatever_the_table_share(duck_obj):
    # uniform poses float: the table share draws from its own stream and changes none of them
    a = iter_training_samples(duck_obj, 3, seed=2, width=W, height=H, config=SceneConfig(table_share=0.0), progress=False)
    b = iter_training_samples(duck_obj, 3, seed=2, width=W, height=H, config=SceneConfig(table_share=1.0), progress=False)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        np.testing.assert_array_equal(x.depth, y.depth)


def test_an_occluder_on_the_table_stands_between_the_camera_and_the_target(duck_obj, small_K):
    from export.sim.training import random_rotation

    up = np.array([0.0, -0.6, -0.8])
    up /= np.linalg.norm(up)
    scene, _ = _resting_scene(duck_obj, small_K, 4, up, SceneConfig(table_share=1.0))
    try:
        rng = np.random.default_rng(0)
        c = np.array([0.0, 0.0, 0.6])
        foot = c - 0.03 * up
        towards = -c - up * float(-c @ up)  # the camera's direction along the table
        for _ in range(20):
            R = random_rotation(rng)
            pc = scene._resting_place(rng, duck_obj, R, c, (foot, up), in_front=True)
            along = pc - foot - up * float((pc - foot) @ up)
            cos = float(along @ towards) / np.linalg.norm(along) / np.linalg.norm(towards)
            assert cos >= np.cos(np.pi / 4) - 1e-9
            gap = np.linalg.norm(along) / (2 * duck_obj.radius)
            lo, hi = SceneConfig().table_gap
            assert lo - 1e-9 <= gap <= 1.0 + 1e-9
    finally:
        scene.close()
