"""The BOP reader on untrusted files: wrong image kinds, oversized and non-regular files,
malformed JSON entries. A bad frame is one FrameError with a one-line reason naming the
file and the field; the frames after it still come; SceneError only for the whole scene."""
from __future__ import annotations

import json
import os
import struct
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge import geometry
from edge.sources import bop_scene as bop
from edge.sources.bop_scene import Frame, FrameError, GroundTruth, SceneError, SceneWriter, read_frame, read_scene

H, W, N = 24, 32, 4
needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this OS")


def _scene(root: Path) -> Path:
    """Scene 000001: N frames of H x W, two objects each, with scene_gt_info.json and masks."""
    rng = np.random.default_rng(0)
    d = root / "000001"
    with SceneWriter(d, 1) as w:
        for im_id in range(N):
            gts = [GroundTruth(k + 1, np.eye(3), np.array([0.0, 0.0, 0.8])) for k in range(2)]
            m = np.zeros((H, W), bool)
            m[4:12, 5:20] = True
            w.add(im_id, rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                  rng.integers(1, 3000, (H, W)).astype(np.uint16), np.array([[50.0, 0, 16], [0, 50, 12], [0, 0, 1]]),
                  1.0, gt=gts, masks=[m, m], masks_visib=[m, m])
    return d


@pytest.fixture
def scene(tmp_path) -> Path:
    return _scene(tmp_path)


def _read(d: Path, **kw) -> list:
    """read_scene in a daemon thread: a reader that blocks fails the test instead of hanging it."""
    out: list = []
    err: list = []

    def run():
        try:
            out.extend(read_scene(d, **kw))
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            err.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout=20)
    assert not t.is_alive(), "read_scene blocked"
    if err:
        raise err[0]
    for f in out:
        if isinstance(f, FrameError):
            assert "\n" not in f.reason and f.reason.startswith("000001/"), f.reason
    return out


def _only_bad(out: list, im_id: int) -> str:
    """The reason of the one FrameError, which must be frame im_id; every other frame reads."""
    assert [f.im_id for f in out] == list(range(N))
    bad = [f for f in out if isinstance(f, FrameError)]
    assert [f.im_id for f in bad] == [im_id], [f.reason for f in bad]
    return bad[0].reason


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


# -- 1, 2: image kinds -------------------------------------------------------------

@pytest.mark.parametrize("image, got", [
    (np.zeros((H, W), np.uint8), "uint8 (24, 32)"),
    (np.zeros((H, W, 3), np.uint8), "uint8 (24, 32, 3)"),
    (np.zeros((H, W, 3), np.uint16), "uint16 (24, 32, 3)"),
])
def test_depth_must_be_16_bit_single_channel(scene, image, got):
    cv2.imwrite(str(scene / "depth" / "000002.png"), image)
    assert _only_bad(_read(scene), 2) == f"000001/depth/000002.png: depth must be 16-bit single-channel, got {got}"


@pytest.mark.parametrize("image, ext, got", [
    (np.zeros((H, W, 3), np.uint16), ".png", "uint16 (24, 32, 3)"),
    (np.zeros((H, W), np.uint8), ".png", "uint8 (24, 32)"),
    (np.zeros((H, W, 4), np.uint8), ".png", "uint8 (24, 32, 4)"),  # RGBA: refused, the alpha's meaning is unknown
    (np.zeros((H, W), np.uint8), ".jpg", "uint8 (24, 32)"),
])
def test_rgb_must_be_8_bit_3_channel(scene, image, ext, got):
    (scene / "rgb" / "000001.png").unlink()
    cv2.imwrite(str(scene / "rgb" / f"000001{ext}"), image)
    assert _only_bad(_read(scene), 1) == f"000001/rgb/000001{ext}: rgb must be 8-bit 3-channel, got {got}"


@pytest.mark.parametrize("ext", [".jpg", ".jpeg"])
def test_8_bit_colour_jpeg_reads_as_rgb(scene, ext):
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200  # red
    (scene / "rgb" / "000000.png").unlink()
    cv2.imwrite(str(scene / "rgb" / f"000000{ext}"), rgb[:, :, ::-1])
    f = _read(scene)[0]
    assert isinstance(f, Frame) and f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
    assert abs(int(f.rgb[..., 0].mean()) - 200) < 4 and f.rgb[..., 2].mean() < 4


def test_a_file_that_is_neither_png_nor_jpeg_is_refused(scene):
    ok, bmp = cv2.imencode(".bmp", np.zeros((H, W), np.uint16).astype(np.uint8))
    (scene / "depth" / "000003.png").write_bytes(bmp.tobytes())
    assert _only_bad(_read(scene), 3) == "000001/depth/000003.png: unreadable depth image: not a PNG or JPEG file"


# -- 3: size cap, from the header --------------------------------------------------

def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png_bomb(w: int, h: int) -> bytes:
    """A valid-looking 8-bit RGB PNG header claiming w x h px, with a few bytes of data."""
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _png_chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + _png_chunk(b"IEND", b""))


def _jpeg_claiming(w: int, h: int) -> bytes:
    """A real JPEG whose frame header (SOF0) is patched to claim w x h px."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def test_frames_over_max_side_are_refused(scene):
    out = _read(scene, max_side=16)
    assert all(isinstance(f, FrameError) for f in out)
    assert out[0].reason == ("000001/rgb/000000.png: rgb image is 32x24 px, outside the 1..16 px cap per side "
                             "(max_side)")
    assert all(isinstance(f, Frame) for f in _read(scene, max_side=32))
    assert isinstance(read_frame(scene, 0, max_side=31), FrameError)
    with pytest.raises(ValueError, match="max_side"):
        _read(scene, max_side=0)


@pytest.mark.parametrize("folder, data, size", [
    ("rgb", _png_bomb(100_000, 100_000), "100000x100000"),
    ("depth", _png_bomb(5000, 10), "5000x10"),
    ("rgb", _jpeg_claiming(60_000, 60_000), "60000x60000"),
])
def test_decompression_bombs_are_refused_from_the_header(scene, monkeypatch, folder, data, size):
    (scene / folder / "000002.png").write_bytes(data)
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(bop.cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(buf, flags))
    out = _read(scene, im_ids=[2])
    assert isinstance(out[0], FrameError) and f"image is {size} px, outside the 1..4096 px cap" in out[0].reason
    assert out[0].reason.startswith(f"000001/{folder}/000002.png: ")
    assert len(decoded) == (1 if folder == "depth" else 0)  # only the (good) rgb of that frame was decoded


# -- 4: non-regular files never opened ---------------------------------------------

@needs_fifo
@pytest.mark.parametrize("folder", ["rgb", "depth"])
def test_a_fifo_image_is_refused_without_blocking(scene, folder):
    p = scene / folder / "000001.png"
    p.unlink()
    os.mkfifo(p)
    assert _only_bad(_read(scene), 1) == f"000001/{folder}/000001.png: is a FIFO, not a regular file"


@needs_fifo
def test_fifo_json_files(scene):
    (scene / "scene_gt_info.json").unlink()
    os.mkfifo(scene / "scene_gt_info.json")
    out = _read(scene)
    assert len(out) == N
    assert {f.reason for f in out} == {"000001/scene_gt_info.json: is a FIFO, not a regular file"}
    (scene / "scene_camera.json").unlink()
    os.mkfifo(scene / "scene_camera.json")
    with pytest.raises(SceneError, match=r"^000001/scene_camera.json: is a FIFO, not a regular file$"):
        _read(scene)


@needs_fifo
def test_a_fifo_mask_is_refused_without_blocking(scene):
    p = scene / "mask_visib" / "000000_000001.png"
    p.unlink()
    os.mkfifo(p)
    f = _read(scene)[0]
    assert f.mask_visib(0).any()
    with pytest.raises(ValueError, match="is a FIFO"):
        f.mask_visib(1)
    assert f.mask_visib(7) is None


def test_a_directory_in_place_of_depth_is_refused(scene):
    (scene / "depth" / "000003.png").unlink()
    (scene / "depth" / "000003.png").mkdir()
    assert _only_bad(_read(scene), 3) == "000001/depth/000003.png: is a directory, not a regular file"


# -- 5: JSON entries and files -----------------------------------------------------

def _set(i: int, name: str, value):
    return lambda e: e[i].__setitem__(name, value)


CAMERA_CASES = [
    ("cam_K", lambda e: e.__setitem__("cam_K", [1.0] * 8), "cam_K must be 9 finite numbers, got [1.0, 1.0,"),
    ("cam_K", lambda e: e["cam_K"].__setitem__(4, "50"),
     "cam_K must be 9 finite numbers, got [50.0, 0.0, 16.0, 0.0, '50', 12.0"),
    ("cam_K", lambda e: e["cam_K"].__setitem__(0, float("nan")), "cam_K must be 9 finite numbers, got [nan,"),
    ("cam_K", lambda e: e["cam_K"].__setitem__(0, -50.0), "cam_K must be a pinhole matrix"),
    ("cam_K", lambda e: e["cam_K"].__setitem__(8, 2.0), "cam_K must be a pinhole matrix"),
    ("cam_K", lambda e: e.pop("cam_K"), "cam_K is missing"),
    ("depth_scale", lambda e: e.__setitem__("depth_scale", 0),
     "depth_scale must be a finite number > 0 (mm per unit), got 0"),
    ("depth_scale", lambda e: e.__setitem__("depth_scale", -0.1), "got -0.1"),
    ("depth_scale", lambda e: e.__setitem__("depth_scale", "1"), "got '1'"),
    ("depth_scale", lambda e: e.__setitem__("depth_scale", True), "got True"),
    ("depth_scale", lambda e: e.__setitem__("depth_scale", float("inf")), "got inf"),
]


@pytest.mark.parametrize("name, change, expect", CAMERA_CASES)
def test_a_bad_camera_entry_fails_only_its_frame(scene, name, change, expect):
    _edit(scene / "scene_camera.json", lambda d: change(d["2"]))
    reason = _only_bad(_read(scene), 2)
    assert reason.startswith(f"000001/scene_camera.json: entry '2' {name} ") and expect in reason, reason


def test_a_camera_entry_that_is_not_an_object(scene):
    _edit(scene / "scene_camera.json", lambda d: d.__setitem__("1", [1, 2]))
    assert _only_bad(_read(scene), 1) == "000001/scene_camera.json: entry '1' must be an object, got [1, 2]"
    out = _read(scene, im_ids=[0, 99])
    assert isinstance(out[0], Frame) and out[1].reason == "000001/scene_camera.json: no entry '99'"


GT_CASES = [
    ("obj_id", _set(1, "obj_id", 0), "obj_id must be an integer in 1..65535, got 0"),
    ("obj_id", _set(1, "obj_id", 65536), "got 65536"),
    ("obj_id", _set(1, "obj_id", 1.5), "got 1.5"),
    ("obj_id", _set(1, "obj_id", True), "got True"),
    ("obj_id", _set(1, "obj_id", "2"), "got '2'"),
    ("obj_id", lambda e: e[1].pop("obj_id"), "obj_id is missing"),
    ("cam_R_m2c", _set(1, "cam_R_m2c", [1.0] * 8), "cam_R_m2c must be 9 finite numbers"),
    ("cam_R_m2c", _set(1, "cam_R_m2c", [2.0, 0, 0, 0, 2, 0, 0, 0, 2]), "cam_R_m2c must be a rotation"),
    ("cam_R_m2c", _set(1, "cam_R_m2c", [1.0, 0, 0, 0, 1, 0, 0, 0, -1]), "cam_R_m2c must be a rotation"),
    ("cam_R_m2c", _set(1, "cam_R_m2c", [float("inf")] + [0.0] * 8), "cam_R_m2c must be 9 finite numbers"),
    ("cam_t_m2c", _set(1, "cam_t_m2c", [1.0, 2.0]), "cam_t_m2c must be 3 finite numbers, got [1.0, 2.0]"),
    ("cam_t_m2c", _set(1, "cam_t_m2c", [1.0, 2.0, None]), "cam_t_m2c must be 3 finite numbers, got [1.0, 2.0, None]"),
]


@pytest.mark.parametrize("name, change, expect", GT_CASES)
def test_a_bad_gt_entry_fails_only_its_frame(scene, name, change, expect):
    _edit(scene / "scene_gt.json", lambda d: change(d["3"]))
    reason = _only_bad(_read(scene), 3)
    assert reason.startswith(f"000001/scene_gt.json: entry '3'[1] {name} ") and expect in reason, reason


INFO_CASES = [
    ("visib_fract", _set(0, "visib_fract", "x"), "visib_fract must be a number in [0, 1], got 'x'"),
    ("visib_fract", _set(0, "visib_fract", 1.5), "got 1.5"),
    ("visib_fract", _set(0, "visib_fract", -0.1), "got -0.1"),
    ("bbox_visib", _set(0, "bbox_visib", [1, 2, 3]), "bbox_visib must be 4 integers (x, y, w, h), got [1, 2, 3]"),
    ("bbox_obj", _set(0, "bbox_obj", [1, 2, 3, "4"]), "got [1, 2, 3, '4']"),
    ("px_count_visib", _set(0, "px_count_visib", -1), "px_count_visib must be an integer >= 0, got -1"),
]


@pytest.mark.parametrize("name, change, expect", INFO_CASES)
def test_a_bad_gt_info_entry_fails_only_its_frame(scene, name, change, expect):
    _edit(scene / "scene_gt_info.json", lambda d: change(d["1"]))
    reason = _only_bad(_read(scene), 1)
    assert reason.startswith(f"000001/scene_gt_info.json: entry '1'[0] {name} ") and expect in reason, reason


def test_gt_info_entry_must_match_gt_entry(scene):
    _edit(scene / "scene_gt_info.json", lambda d: d["0"].pop())
    assert _only_bad(_read(scene), 0) == "000001/scene_gt_info.json: entry '0' has 1 objects, scene_gt.json has 2"
    _edit(scene / "scene_gt.json", lambda d: d.__setitem__("2", {"obj_id": 1}))
    out = _read(scene)
    assert out[2].reason == "000001/scene_gt.json: entry '2' must be a list, got {'obj_id': 1}"


def test_the_probe_gt_info_with_one_malformed_entry(scene):
    """Measured before: one bad visib_fract silently dropped the rest of the scene's info."""
    _edit(scene / "scene_gt_info.json", lambda d: d["2"][0].__setitem__("visib_fract", "x"))
    out = _read(scene)
    assert _only_bad(out, 2) == ("000001/scene_gt_info.json: entry '2'[0] visib_fract must be a number in [0, 1], "
                                 "got 'x'")
    assert all(g.visib_fract == 1.0 for f in out if isinstance(f, Frame) for g in f.gt)


@pytest.mark.parametrize("text, expect", [
    ('{"0": {"cam_K": [1, 2,}', "not valid JSON: Expecting value at line 1 column 23"),
    ('{\n"0": 1\n"1": 2}', "not valid JSON: Expecting ',' delimiter at line 3 column 1"),
    ("[" * 100_000, "not valid JSON: nested too deeply"),
    ('{"0": {}, "0": {}}', "not valid JSON: duplicate key '0'"),
    ("[1, 2]", "top level must be an object, got list"),
    ('{"007": {}}', "key '007' is not an image id (a non-negative integer like '12')"),
    ('{"a\\nb": {}}', "key 'a\\nb' is not an image id (a non-negative integer like '12')"),  # still one line
    (b'{"0": "\xff"}', "not valid JSON: undecodable byte at offset 7"),
])
def test_an_unusable_scene_camera_is_a_scene_error(scene, text, expect):
    p = scene / "scene_camera.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(SceneError) as e:
        _read(scene)
    assert str(e.value) == f"000001/scene_camera.json: {expect}"


@pytest.mark.parametrize("name", ["scene_gt.json", "scene_gt_info.json"])
@pytest.mark.parametrize("text, expect", [
    ('{"0": [', "not valid JSON: Expecting value at line 1 column 8"),
    ('{"0": ' * 100_000, "not valid JSON: nested too deeply"),
    ('{"x": []}', "key 'x' is not an image id (a non-negative integer like '12')"),
])
def test_an_unusable_gt_file_fails_every_frame(scene, name, text, expect):
    (scene / name).write_text(text)
    out = _read(scene)
    assert len(out) == N and all(isinstance(f, FrameError) for f in out)
    assert {f.reason for f in out} == {f"000001/{name}: {expect}"}


# -- 6: one guarded depth conversion -----------------------------------------------

def test_depth_to_metres_checks_dtype_and_scale():
    raw = np.array([[0, 1000], [2500, 65535]], np.uint16)
    np.testing.assert_allclose(geometry.depth_to_metres(raw, 0.1), [[0, 0.1], [0.25, 6.5535]], rtol=1e-6)
    m = np.array([[0.0, 1.5]], np.float64)
    out = geometry.depth_to_metres(m, None)  # the caller says: already metres
    assert out.dtype == np.float32 and np.allclose(out, m)
    with pytest.raises(ValueError, match="uint16"):
        geometry.depth_to_metres(raw.astype(np.uint8), 1.0)
    with pytest.raises(ValueError, match="depth_scale=None"):
        geometry.depth_to_metres(raw.astype(np.float32), 1.0)
    with pytest.raises(ValueError, match="float array"):
        geometry.depth_to_metres(raw, None)
    for scale in (0, -1.0, float("nan"), float("inf"), True, "1", 1j):
        with pytest.raises(ValueError, match="depth_scale"):
            geometry.depth_to_metres(raw, scale)
    with pytest.raises(ValueError, match=r"\(H,W\)"):
        geometry.depth_to_metres(raw[None], 1.0)


def test_frame_depth_m_goes_through_depth_to_metres(scene, monkeypatch):
    f = _read(scene)[0]
    calls = []
    spy = lambda d, s: calls.append((d.dtype, s)) or geometry.depth_to_metres(d, s)  # noqa: E731
    monkeypatch.setattr(bop, "depth_to_metres", spy)
    np.testing.assert_allclose(f.depth_m(), f.depth_raw * 1e-3, rtol=1e-6)
    assert calls == [(np.uint16, 1.0)]
    monkeypatch.undo()
    f.depth_raw = f.depth_raw.astype(np.uint8)
    with pytest.raises(ValueError, match="uint16"):
        f.depth_m()
