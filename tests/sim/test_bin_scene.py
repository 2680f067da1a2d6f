"""Multi-object scenes (export.sim.bin_scene): every instance annotated, copies touching, seeded."""
import json

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="pybullet (the renderer) is not installed")

from export.sim.bin_scene import write_bin_scene  # noqa: E402
from export.sim.camera import default_K  # noqa: E402
from export.sim.objects import duck, load_mesh_object  # noqa: E402


def _objects():
    import trimesh

    return [(duck(1), 2), (load_mesh_object(_mesh(trimesh.creation.cylinder(0.035, 0.09)), 1.0, "can", 2), 1)]


def _mesh(m):
    import tempfile
    from pathlib import Path

    p = Path(tempfile.mkdtemp()) / "m.ply"
    m.export(str(p))
    return p


@pytest.mark.slow
def test_every_instance_is_annotated_and_the_copies_touch(tmp_path):
    d = write_bin_scene(tmp_path, 1, _objects(), 2, seed=3, K=default_K(320, 240), width=320, height=240,
                        progress=False)
    gt = json.loads((d / "scene_gt.json").read_text())
    info = json.loads((d / "scene_gt_info.json").read_text())
    assert set(gt) == {"0", "1"}
    for k in gt:
        assert [g["obj_id"] for g in gt[k]] == [1, 1, 2]
        assert len(info[k]) == 3 and all(e["px_count_visib"] >= 150 for e in info[k])
        for i in range(3):
            assert (d / "mask_visib" / f"{int(k):06d}_{i:06d}.png").is_file()
    # the two copies against each other: centres closer than the duck's diameter
    t = [np.array(g["cam_t_m2c"]) for g in gt["0"][:2]]
    assert np.linalg.norm(t[0] - t[1]) < duck().diameter * 1000
    # the same seed gives the same bytes
    again = write_bin_scene(tmp_path / "again", 1, _objects(), 2, seed=3, K=default_K(320, 240), width=320,
                            height=240, progress=False)
    assert (d / "rgb" / "000001.png").read_bytes() == (again / "rgb" / "000001.png").read_bytes()
    assert (d / "scene_gt.json").read_bytes() == (again / "scene_gt.json").read_bytes()


def test_heap_composition_has_every_type_and_the_copies_first():
    from export.sim.bin_scene import heap_composition

    for s in range(20):
        comp = heap_composition(3, np.random.default_rng(s))
        assert sorted(k for k, _ in comp) == [0, 1, 2]
        assert 1 <= comp[0][1] <= 3 and all(1 <= c <= 2 for _, c in comp[1:])
    assert len(heap_composition(10, np.random.default_rng(0))) == 7  # at most 6 other types


def test_training_heaps_label_every_instance_and_depend_only_on_the_index():
    from export.sim.bin_scene import bin_training_frames

    objs = [o for o, _ in _objects()]
    K = default_K(320, 240)
    frames = list(bin_training_frames(objs, 4, 0, 4, 320, 240, K, frames_per_scene=3))
    later = list(bin_training_frames(objs, 4, 2, 2, 320, 240, K, frames_per_scene=3))
    assert len(frames) == 4 and len(later) == 2
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(frames[2:], later))
    assert not np.array_equal(frames[2].rgb, frames[3].rgb)  # frame 3 is the next heap's
    for f in frames:
        chans = [c for c, _, _, _ in f.instances]
        assert set(chans) == {0, 1} and 3 <= len(chans) <= 5
        masks = np.stack([m for _, _, _, m in f.instances])
        assert (masks.sum(0) <= 1).all() and (masks.sum((1, 2)) >= 60).all()  # disjoint, each in view
        for _, R, t, _ in f.instances:
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and 0.2 < t[2] < 1.3
    assert getattr(objs[1], "render_mesh", None) is None  # a heap textures a copy, not the caller's object


def test_render_bins_fills_the_work_folders_heap_cache(tmp_path):
    from export.dataset import load_cache
    from export.samples import render_bins
    from export.workdir import BINS, define_object, define_objects

    for o, _ in _objects():
        o.source, o.scale = str(_mesh_file(o, tmp_path)), 1.0  # the file holds metres
        define_object(tmp_path / o.name, o, symmetry="none")
    define_objects(tmp_path / "w", [str(tmp_path / "duck"), str(tmp_path / "can")])
    stale = tmp_path / "w" / BINS / "cache" / "shard_000000_0007.npz"  # an interrupted try's, no cache json
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"half a shard")
    assert render_bins(tmp_path / "w", 3, seed=1, workers=1) == 3
    assert not stale.exists()
    c = load_cache(tmp_path / "w" / BINS / "cache")
    assert len(c) == 3 and c.mask.shape == (3, 240, 320) and not c.single().any()
    assert {o for i in range(3) for o, _, _ in c.instances(i)} == {0, 1}
    assert render_bins(tmp_path / "w", 3, seed=1, workers=1) == 0  # all there: nothing rendered again


def test_a_heap_no_camera_can_show_whole_is_an_error_not_a_hang():
    from export.sim.bin_scene import MAX_HEAP_TRIES, bin_training_frames

    tiny = duck(1)
    tiny.vertices = tiny.vertices * 0.02  # 2 mm: never 60 px in view
    # a refused input (the objects' size), so the export CLI says it in one line
    with pytest.raises(ValueError, match=f"no camera showed {MAX_HEAP_TRIES} heaps of duck"):
        next(bin_training_frames([tiny], 0, 0, 1, 160, 120, default_K(160, 120), frames_per_scene=1))


def _mesh_file(obj, d):
    import trimesh

    p = d / f"{obj.name}.ply"
    trimesh.Trimesh(obj.vertices, obj.faces).export(str(p))
    return p
