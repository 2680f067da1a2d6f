"""`rcvpose-export render`: BOP output readable by edge, labels consistent, bit-for-bit repeatable."""
import hashlib
import json

import cv2
import numpy as np
import pytest

from edge.sources.bop_scene import Frame, read_models_info, read_scene
from export.sim import generate
from export.sim.objects import duck

from .helpers import iou, projected_silhouette

SMALL = ["--width", "160", "--height", "120", "--quiet"]


def _hashes(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_cluttered_scene_round_trip(tmp_path):
    out = tmp_path / "ds"
    assert generate.main(["--out", str(out), "--kind", "clutter", "--frames", "2", "--seed", "3",
                          "--clean-depth", *SMALL]) == 0
    info = read_models_info(out / "models" / "models_info.json")
    assert info[1].diameter == pytest.approx(0.09646, abs=1e-5)
    obj = duck()
    frames = list(read_scene(out / "000001"))
    assert len(frames) == 2 and all(isinstance(f, Frame) for f in frames)
    for f in frames:
        (g,) = f.gt
        assert 0.3 <= g.visib_fract <= 0.9
        full, vis = f.mask(0), f.mask_visib(0)
        sil = projected_silhouette(obj.vertices, obj.faces, g.R, g.t, f.K, full.shape)
        assert iou(sil, full) > 0.99
        assert g.visib_fract == pytest.approx(vis.sum() / full.sum(), abs=1e-6)
        clean = cv2.imread(str(out / "000001" / "depth_clean" / f"{f.im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        ok = (f.depth_raw > 0) & (clean > 0)
        assert ok.sum() > 0.3 * (clean > 0).sum()  # holes: border strip, shadows, edges at 160x120
        assert np.median(np.abs(f.depth_raw[ok].astype(int) - clean[ok])) <= 5  # mm
    gt_info = json.loads((out / "000001" / "scene_gt_info.json").read_text())
    assert gt_info["0"][0]["px_count_valid"] <= gt_info["0"][0]["px_count_all"]


def test_table_scene_is_bit_for_bit_repeatable(tmp_path):
    for name in ("a", "b"):
        assert generate.main(["--out", str(tmp_path / name), "--kind", "table", "--frames", "2",
                              "--seed", "5", *SMALL]) == 0
    ha, hb = _hashes(tmp_path / "a"), _hashes(tmp_path / "b")
    assert ha == hb and any(k.startswith("000001/rgb/") for k in ha)
    frames = list(read_scene(tmp_path / "a" / "000001"))
    assert all(f.gt[0].visib_fract == 1.0 for f in frames)


def test_training_kind_and_linemod_camera(tmp_path):
    assert generate.main(["--out", str(tmp_path), "--kind", "training", "--frames", "1", "--camera", "linemod",
                          "--quiet"]) == 0
    (f,) = list(read_scene(tmp_path / "000001"))
    assert f.K[0, 0] == 572.4114 and f.rgb.shape == (480, 640, 3)


def test_bad_arguments():
    with pytest.raises(SystemExit):
        generate.main(["--out", "/tmp/x", "--camera", "linemod", "--width", "320", "--height", "240"])
    with pytest.raises(SystemExit):
        generate.main(["--out", "/tmp/x", "--frames", "0"])


def _layouts_failing(monkeypatch, failing: int) -> list:
    """TableScene.frames raises NoCameraPose on the first `failing` layouts; returns the seeds tried."""
    from export.sim import scenes

    seeds, frames = [], scenes.TableScene.frames
    init = scenes.TableScene.__init__

    def record(self, obj, width, height, K, seed, *a, **kw):
        seeds.append(seed)
        init(self, obj, width, height, K, seed, *a, **kw)

    def maybe_fail(self, n, max_tries=200):
        it = frames(self, n, max_tries)
        yield next(it)  # a frame written before the layout fails, as in a real failure
        if len(seeds) <= failing:
            raise scenes.NoCameraPose("no acceptable camera pose in 200 tries (visib range (0.3, 0.9))")
        yield from it

    monkeypatch.setattr(scenes.TableScene, "__init__", record)
    monkeypatch.setattr(scenes.TableScene, "frames", maybe_fail)
    return seeds


def test_a_layout_no_camera_shows_is_drawn_again(tmp_path, monkeypatch):
    from export.sim.camera import default_K
    from export.sim.scenes import TableScene, TableSceneConfig

    cfg, K = TableSceneConfig(min_visib_px=20), default_K(160, 120)
    seeds = _layouts_failing(monkeypatch, 1)
    d = generate.write_table_scene(tmp_path, 2, duck(), 3, 7, cfg, K, 160, 120, progress=False)
    assert seeds == [7, [7, 1]]
    frames = list(read_scene(d))
    assert len(frames) == 3 and sorted(p.name for p in (d / "rgb").iterdir()) == [f"{i:06d}.png" for i in range(3)]
    # the frames are the second layout's, the first one's frame written over
    monkeypatch.undo()
    ts = TableScene(duck(), 160, 120, K, [7, 1], cfg)
    try:
        want = [f.R for f in ts.frames(3)]
    finally:
        ts.close()
    assert all(np.allclose(f.gt[0].R, R, atol=1e-6) for f, R in zip(frames, want))


def test_no_layout_shows_the_target(tmp_path, monkeypatch):
    from export.sim.camera import default_K
    from export.sim.scenes import NoCameraPose, TableSceneConfig

    _layouts_failing(monkeypatch, 99)
    with pytest.raises(NoCameraPose, match=r"000002: 4 layouts of seed 7 tried"):
        generate.write_table_scene(tmp_path, 2, duck(), 2, 7, TableSceneConfig(min_visib_px=20), default_K(160, 120),
                                   160, 120, progress=False)
    assert not (tmp_path / "000002").exists()


def test_a_table_scene_can_put_the_target_among_its_look_alikes():
    from export.sim.camera import default_K
    from export.sim.objects import distractor_catalogue, load_distractor, lookalikes
    from export.sim.scenes import TableScene, TableSceneConfig

    obj, K = duck(), default_K(160, 120)
    meshes = [load_distractor(*c) for c in distractor_catalogue(obj)]
    near = {meshes[i].name for i in lookalikes(obj, meshes, 3)}
    cfg = TableSceneConfig(n_distractors=3, lookalike_share=1.0, n_lookalikes=3, settle_steps=10)
    ts = TableScene(obj, 160, 120, K, 5, cfg)
    try:
        assert set(ts.distractor_names) == near
    finally:
        ts.close()
    plain = TableScene(obj, 160, 120, K, 5, TableSceneConfig(n_distractors=3, settle_steps=10))
    try:  # share 0 draws as before: the same seed, other meshes
        assert len(plain.distractor_names) == 3 and set(plain.distractor_names) != near
    finally:
        plain.close()
