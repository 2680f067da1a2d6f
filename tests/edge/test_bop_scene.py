"""BOP scene reader/writer: round trip, LM-style fixtures, corrupt and missing files."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.sources.bop_scene import (Frame, FrameError, GroundTruth, SceneError, SceneWriter, bbox_of,
                                    iter_scenes, read_models_info, read_scene, scene_dirs)


def _rot(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _frame_data(rng, h=24, w=32, n_obj=2):
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.integers(0, 3000, (h, w)).astype(np.uint16)
    K = np.array([[50.0, 0, w / 2 - 0.3], [0, 51.0, h / 2 + 0.2], [0, 0, 1]])
    gts, masks, vis = [], [], []
    for i in range(n_obj):
        gts.append(GroundTruth(i + 1, _rot(rng), rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8]))
        m = np.zeros((h, w), bool)
        m[2 + i:12 + i, 3:20] = True
        v = m.copy()
        v[2 + i:6 + i] = False
        masks.append(m)
        vis.append(v)
    return rgb, depth, K, gts, masks, vis


def test_round_trip_arrays_poses_and_info(tmp_path):
    rng = np.random.default_rng(0)
    written = {}
    with SceneWriter(tmp_path / "000003", scene_id=3) as w:
        for im_id in (0, 1, 7):
            d = _frame_data(rng)
            w.add(im_id, d[0], d[1], d[2], depth_scale=0.1, gt=d[3], masks=d[4], masks_visib=d[5])
            written[im_id] = d
    frames = list(read_scene(tmp_path / "000003"))
    assert [f.im_id for f in frames] == [0, 1, 7]
    for f in frames:
        rgb, depth, K, gts, masks, vis = written[f.im_id]
        assert isinstance(f, Frame) and f.scene_id == 3
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(f.depth_raw, depth)
        np.testing.assert_allclose(f.depth_m(), depth.astype(np.float32) * 1e-4, rtol=1e-6)
        assert f.depth_m().dtype == np.float32
        np.testing.assert_allclose(f.K, K)
        assert f.depth_scale == 0.1
        assert len(f.gt) == 2
        for i, (g, g0) in enumerate(zip(f.gt, gts)):
            assert g.obj_id == g0.obj_id
            np.testing.assert_allclose(g.R, g0.R, atol=1e-11)
            np.testing.assert_allclose(g.t, g0.t, atol=1e-11)
            assert g.visib_fract == pytest.approx(vis[i].sum() / masks[i].sum())
            assert g.bbox_visib == tuple(bbox_of(vis[i]))
            np.testing.assert_array_equal(f.mask_visib(i), vis[i])
            np.testing.assert_array_equal(f.mask(i), masks[i])
    info = json.loads((tmp_path / "000003" / "scene_gt_info.json").read_text())
    e = info["7"][1]
    _, depth, _, _, masks, vis = written[7]
    assert e["px_count_all"] == masks[1].sum() and e["px_count_visib"] == vis[1].sum()
    assert e["px_count_valid"] == (masks[1] & (depth > 0)).sum()
    assert e["bbox_obj"] == bbox_of(masks[1])
    assert sorted(e) == ["bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"]
    # BOP layout on disk
    assert (tmp_path / "000003" / "mask_visib" / "000007_000001.png").exists()
    gtj = json.loads((tmp_path / "000003" / "scene_gt.json").read_text())
    np.testing.assert_allclose(gtj["0"][0]["cam_t_m2c"], written[0][3][0].t * 1000.0)


def test_bbox_of_empty_and_box():
    m = np.zeros((5, 6), bool)
    assert bbox_of(m) == [-1, -1, -1, -1]
    m[1:3, 2:5] = True
    assert bbox_of(m) == [2, 1, 3, 2]


def _lm_fixture(root: Path, rng) -> dict:
    """An LM/LM-O-style test split: six-digit scene folders, jpg or png rgb, depth_scale 1.0 and 0.1,
    several objects per frame, one scene without scene_gt.json; written by hand, not by SceneWriter."""
    expect = {}
    for sid, ext, scale, n_obj, with_gt in ((2, ".png", 1.0, 3, True), (48, ".jpg", 0.1, 1, True),
                                             (50, ".png", 1.0, 0, False)):
        d = root / f"{sid:06d}"
        (d / "rgb").mkdir(parents=True)
        (d / "depth").mkdir()
        cam, gt = {}, {}
        for im_id in (0, 3, 12):
            rgb = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
            if ext == ".jpg":  # smooth, channel-distinct image so that JPEG loss stays small
                yy, xx = np.mgrid[0:20, 0:30]
                rgb = np.stack([xx * 8, yy * 12, np.full_like(xx, 30 + im_id)], -1).astype(np.uint8)
            depth = rng.integers(1, 9000, (20, 30)).astype(np.uint16)
            cv2.imwrite(str(d / "rgb" / f"{im_id:06d}{ext}"), rgb[:, :, ::-1])
            cv2.imwrite(str(d / "depth" / f"{im_id:06d}.png"), depth)
            cam[str(im_id)] = {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0],
                               "depth_scale": scale}
            objs = []
            for k in range(n_obj):
                R = _rot(rng)
                t = rng.uniform(-100, 100, 3) + [0, 0, 900]
                objs.append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": [1, 5, 6][k]})
            gt[str(im_id)] = objs
            expect[(sid, im_id)] = (rgb, depth, scale, objs)
        (d / "scene_camera.json").write_text(json.dumps(cam))
        if with_gt:
            (d / "scene_gt.json").write_text(json.dumps(gt))
    (root / "models").mkdir()  # not a scene: skipped
    return expect


def test_reader_on_lm_style_split(tmp_path):
    rng = np.random.default_rng(1)
    expect = _lm_fixture(tmp_path, rng)
    assert [p.name for p in scene_dirs(tmp_path)] == ["000002", "000048", "000050"]
    frames = list(iter_scenes(tmp_path))
    assert len(frames) == 9 and all(isinstance(f, Frame) for f in frames)
    for f in frames:
        rgb, depth, scale, objs = expect[(f.scene_id, f.im_id)]
        if f.scene_id == 48:  # jpg: lossy
            assert np.abs(f.rgb.astype(int) - rgb).mean() < 6  # also catches BGR/RGB swaps
        else:
            np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_array_equal(f.depth_raw, depth)
        np.testing.assert_allclose(f.depth_m(), depth * scale / 1000.0, rtol=1e-6)
        assert f.K[0, 0] == 572.4114 and f.K[1, 2] == 242.04899
        if f.scene_id == 50:
            assert f.gt == []
            continue
        assert [g.obj_id for g in f.gt] == [o["obj_id"] for o in objs]
        for g, o in zip(f.gt, objs):
            np.testing.assert_allclose(g.t, np.asarray(o["cam_t_m2c"]) / 1000.0)
            np.testing.assert_allclose(g.R.ravel(), o["cam_R_m2c"])
            assert g.visib_fract is None  # no scene_gt_info.json


def test_missing_and_corrupt_files_give_frame_errors(tmp_path):
    rng = np.random.default_rng(2)
    d = tmp_path / "000001"
    with SceneWriter(d, 1) as w:
        for im_id in range(5):
            rgb, depth, K, gts, _, _ = _frame_data(rng)
            w.add(im_id, rgb, depth, K, 1.0, gt=gts)
    (d / "rgb" / "000001.png").unlink()
    (d / "depth" / "000002.png").write_bytes(b"\x89PNG garbage")
    cv2.imwrite(str(d / "depth" / "000003.png"), np.zeros((24, 32, 3), np.uint8))  # 8-bit colour depth
    out = list(read_scene(d))
    assert [type(f).__name__ for f in out] == ["Frame", "FrameError", "FrameError", "FrameError", "Frame"]
    assert out[1].reason == "000001/rgb/000001.png: missing rgb image (nor .jpg, .jpeg)"
    assert out[2].reason == "000001/depth/000002.png: unreadable depth image: not a PNG or JPEG file"
    assert out[3].reason == "000001/depth/000003.png: depth must be 16-bit single-channel, got uint8 (24, 32, 3)"
    assert all(e.scene_id == 1 for e in out)
    assert [e.im_id for e in out] == [0, 1, 2, 3, 4]
    # corrupt scene_gt.json: every frame says so, none silently loses its GT
    (d / "scene_gt.json").write_text("{not json")
    out = list(read_scene(d))
    assert len(out) == 5 and all(isinstance(f, FrameError) for f in out)
    assert {f.reason for f in out} == {"000001/scene_gt.json: not valid JSON: Expecting property name enclosed in "
                                       "double quotes at line 1 column 2"}


def test_not_a_scene_raises(tmp_path):
    with pytest.raises(SceneError, match="scene_camera.json"):
        list(read_scene(tmp_path))
    (tmp_path / "scene_camera.json").write_text("[1, 2")
    with pytest.raises(SceneError, match=r"scene_camera.json: not valid JSON: .* at line 1 column 6$"):
        list(read_scene(tmp_path))
    empty = tmp_path / "empty_root"
    empty.mkdir()
    with pytest.raises(SceneError, match="no BOP scene"):
        list(iter_scenes(empty))


def test_writer_rejects_bad_input(tmp_path):
    w = SceneWriter(tmp_path / "s", 0)
    rgb = np.zeros((4, 5, 3), np.uint8)
    K = np.eye(3)
    with pytest.raises(ValueError, match="uint16"):
        w.add(0, rgb, np.zeros((4, 5), np.float32), K)
    with pytest.raises(ValueError, match="rgb"):
        w.add(0, rgb[..., 0], np.zeros((4, 5), np.uint16), K)
    with pytest.raises(ValueError, match="both"):
        w.add(0, rgb, np.zeros((4, 5), np.uint16), K, masks=[np.zeros((4, 5), bool)])
    w.add(0, rgb, np.zeros((4, 5), np.uint16), K)
    with pytest.raises(ValueError, match="already"):
        w.add(0, rgb, np.zeros((4, 5), np.uint16), K)
    w.close()
    assert json.loads((tmp_path / "s" / "scene_gt.json").read_text()) == {"0": []}


def test_models_info(tmp_path):
    p = tmp_path / "models_info.json"
    sym = np.eye(4)
    sym[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    sym[:3, 3] = [0, 0, 10.0]
    p.write_text(json.dumps({"1": {"diameter": 102.1, "min_x": -37.9, "min_y": -38.7, "min_z": -45.9,
                                   "size_x": 75.9, "size_y": 77.6, "size_z": 91.8},
                             "10": {"diameter": 200.0, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1,
                                    "size_y": 1, "size_z": 1, "symmetries_discrete": [sym.ravel().tolist()],
                                    "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}))
    info = read_models_info(p)
    assert info[1].diameter == pytest.approx(0.1021) and not info[1].symmetric
    np.testing.assert_allclose(info[1].bbox_min, [-0.0379, -0.0387, -0.0459])
    assert info[10].symmetric
    R, t = info[10].symmetries_discrete[0]
    np.testing.assert_allclose(R, sym[:3, :3])
    np.testing.assert_allclose(t, [0, 0, 0.01])
    np.testing.assert_allclose(info[10].symmetries_continuous[0][0], [0, 0, 1])
