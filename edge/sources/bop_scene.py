"""BOP scene folders: read any (ours, LM, LM-O, YCB-V test splits) and write our own.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
    <scene>/scene_camera.json   {"<im_id>": {"cam_K": [9], "depth_scale": s}}
    <scene>/scene_gt.json       {"<im_id>": [{"obj_id", "cam_R_m2c": [9] row-major, "cam_t_m2c": [3] mm}]}
    <scene>/scene_gt_info.json  {"<im_id>": [{"bbox_obj", "bbox_visib", "px_count_all",
                                 "px_count_valid", "px_count_visib", "visib_fract"}]}
    <scene>/rgb/<im_id:06d>.png|.jpg, depth/<im_id:06d>.png (uint16, raw * depth_scale = mm),
    <scene>/mask/ and mask_visib/<im_id:06d>_<gt_idx:06d>.png
Inside the code: metres; on disk: millimetres, as BOP defines.

Files are untrusted input: only regular files are opened (a FIFO would block
forever), images are size-checked from their header before decoding, rgb must be
8-bit 3-channel and depth 16-bit single-channel as stored (no silent conversion),
and every annotation field used is validated. A problem becomes a FrameError (or a
SceneError when scene_camera.json is unusable) whose one-line reason names the
file, the entry and the field.
"""
from __future__ import annotations

import json
import math
import os
import reprlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import cv2
import numpy as np

from edge import files
from edge.geometry import depth_to_metres, is_pinhole

RGB_EXTS = (".png", ".jpg", ".jpeg")
MAX_SIDE = 4096  # default cap on an image's width and on its height (px)
MAX_JSON_BYTES = 256 << 20
MAX_OBJ_ID = 65535
ROTATION_TOL = 1e-2  # loose on purpose: BOP rounds R to ~1e-9; this only catches what is no rotation at all


class SceneError(ValueError):
    """The folder is not a readable BOP scene (no scene_camera.json, or it is corrupt)."""


class _Refused(ValueError):
    """An input failed a check; str() is the one-line reason, naming the file and the field."""


@dataclass
class GroundTruth:
    """One annotated object instance: x_cam = R @ x_model + t (t in metres)."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float | None = None
    bbox_visib: tuple[int, int, int, int] | None = None  # x, y, w, h (px); (-1,)*4 if invisible
    bbox_obj: tuple[int, int, int, int] | None = None
    px_count_visib: int | None = None


@dataclass
class Frame:
    """One RGB-D frame. rgb (H,W,3) uint8 RGB; depth_raw (H,W) uint16, raw * depth_scale = mm."""

    scene_id: int
    im_id: int
    rgb: np.ndarray
    depth_raw: np.ndarray
    depth_scale: float
    K: np.ndarray
    gt: list[GroundTruth] = field(default_factory=list)
    scene_dir: Path | None = None

    def depth_m(self) -> np.ndarray:
        """Depth in metres (H,W) float32; 0 = no depth."""
        return depth_to_metres(self.depth_raw, self.depth_scale)

    def _mask(self, folder: str, gt_index: int) -> np.ndarray | None:
        if self.scene_dir is None:
            return None
        name = f"{self.im_id:06d}_{gt_index:06d}.png"
        path = self.scene_dir / folder / name
        if not os.path.lexists(path):
            return None
        where = _where(self.scene_dir, folder, name)
        h, w = self.depth_raw.shape
        m = read_image(path, where, max(h, w), "mask")
        if m.shape != (h, w):
            raise _Refused(f"{where}: mask must be single-channel {w}x{h} like its frame, got {m.dtype} {m.shape}")
        return m > 0

    def mask_visib(self, gt_index: int) -> np.ndarray | None:
        """Visible mask (H,W) bool of gt[gt_index] from mask_visib/; None if absent, ValueError if unreadable."""
        return self._mask("mask_visib", gt_index)

    def mask(self, gt_index: int) -> np.ndarray | None:
        """Full-silhouette mask (H,W) bool of gt[gt_index] from mask/; None if absent, ValueError if unreadable."""
        return self._mask("mask", gt_index)


@dataclass
class FrameError:
    """A frame that could not be read; iteration goes on after it. reason: one line, naming file and field."""

    scene_id: int
    im_id: int
    reason: str


@dataclass
class ModelInfo:
    """models_info.json entry in metres; symmetries as (R (3,3), t (3,) m) / (axis (3,), offset (3,) m)."""

    obj_id: int
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    symmetries_discrete: list[tuple[np.ndarray, np.ndarray]]
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]]
    raw: dict

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


# -- reasons ---------------------------------------------------------------------------

_REPR = reprlib.Repr()  # depth-limited: safe on the deepest JSON the parser lets through
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 9, 4, 40, 40


def _short(value: Any) -> str:
    """A JSON value as a short one-line repr, for reasons."""
    return _REPR.repr(value)


def _one_line(text: str) -> str:
    return text.replace("\r", "\\r").replace("\n", "\\n")


def _scene_name(scene_dir: Path) -> str:
    return scene_dir.name or scene_dir.resolve().name


def _where(scene_dir: Path, *parts: str) -> str:
    """'000001/depth/000003.png': the scene folder's name and the path inside it."""
    return "/".join((_scene_name(scene_dir),) + parts)


def _check_max_side(max_side: int) -> None:
    if isinstance(max_side, bool) or not isinstance(max_side, int) or max_side < 1:
        raise ValueError(f"max_side must be a positive int (px), got {max_side!r}")


# -- files -----------------------------------------------------------------------------

def _read_regular(path: Path, where: str, max_bytes: int) -> bytes:
    try:
        return files.read_regular(path, where, max_bytes)
    except files.FileRefused as e:
        raise _Refused(str(e)) from None


# -- images ----------------------------------------------------------------------------

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers; C4/C8/CC are not


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the first JPEG frame header (SOFn: length, P, Y, X), walking the segments."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError("corrupt JPEG header")
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD7:  # standalone markers: no length
            i += 2
            continue
        if m in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        n = int.from_bytes(data[i + 2:i + 4], "big")
        if m in _JPEG_SOF:
            if n < 8 or i + 9 > len(data):
                break
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        if n < 2:
            raise ValueError("corrupt JPEG header")
        i += 2 + n
    raise ValueError("no JPEG frame header")


def _image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of a PNG (IHDR) or JPEG (SOFn) from its header alone; ValueError otherwise."""
    if data.startswith(_PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("truncated PNG header")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data.startswith(b"\xff\xd8"):
        return _jpeg_size(data)
    raise ValueError("not a PNG or JPEG file")


def read_image(path: Path, where: str, max_side: int, what: str) -> np.ndarray:
    """A PNG/JPEG decoded as stored: (H,W) or (H,W,C), uint8 or uint16, BGR order.

    The size is checked from the header first, so a small file claiming a huge
    image (a decompression bomb) is refused before any pixel is allocated.
    IMREAD_UNCHANGED: no silent conversion of bit depth or channels, and no EXIF
    rotation (K describes the stored pixels).
    """
    data = _read_regular(path, where, max_side * max_side * 8 + (1 << 20))  # 16-bit RGBA, raw
    try:
        w, h = _image_size(data)
    except ValueError as e:
        raise _Refused(f"{where}: unreadable {what} image: {e}") from None
    if not (0 < w <= max_side and 0 < h <= max_side):
        raise _Refused(f"{where}: {what} image is {w}x{h} px, outside the 1..{max_side} px cap per side (max_side)")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        img = None
    if img is None or img.shape[:2] != (h, w):
        raise _Refused(f"{where}: unreadable {what} image: it does not decode")
    return img


def _read_rgb(scene_dir: Path, im_id: int, max_side: int) -> np.ndarray:
    """rgb/<im_id:06d>.png|.jpg|.jpeg -> (H,W,3) uint8 RGB."""
    for ext in RGB_EXTS:
        name = f"{im_id:06d}{ext}"
        if os.path.lexists(scene_dir / "rgb" / name):
            break
    else:
        raise _Refused(f"{_where(scene_dir, 'rgb', f'{im_id:06d}.png')}: missing rgb image (nor .jpg, .jpeg)")
    where = _where(scene_dir, "rgb", name)
    img = read_image(scene_dir / "rgb" / name, where, max_side, "rgb")
    # 4 channels are refused too: what is behind the alpha, and whether colour is premultiplied, is unknown
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise _Refused(f"{where}: rgb must be 8-bit 3-channel, got {img.dtype} {img.shape}")
    return np.ascontiguousarray(img[:, :, ::-1])


def _read_depth(scene_dir: Path, im_id: int, max_side: int) -> np.ndarray:
    """depth/<im_id:06d>.png -> (H,W) uint16 raw (raw * depth_scale = mm)."""
    name = f"{im_id:06d}.png"
    where = _where(scene_dir, "depth", name)
    depth = read_image(scene_dir / "depth" / name, where, max_side, "depth")
    if depth.dtype != np.uint16 or depth.ndim != 2:  # 8-bit "depth" is a visualisation, not millimetres
        raise _Refused(f"{where}: depth must be 16-bit single-channel, got {depth.dtype} {depth.shape}")
    return depth


# -- JSON ------------------------------------------------------------------------------

def _load_json(path: Path, where: str) -> dict:
    """A JSON file whose top level is an object; any problem is a one-line _Refused naming `where`."""
    try:
        obj = files.read_json(path, where, MAX_JSON_BYTES)
    except files.FileRefused as e:
        raise _Refused(str(e)) from None
    if not isinstance(obj, dict):
        raise _Refused(f"{where}: top level must be an object, got {type(obj).__name__}")
    return obj


def _image_id(key: str) -> int | None:
    """int of a canonical image-id key ('0', '17'; not '007', '-1', ' 1'), else None."""
    if key.isascii() and key.isdigit() and (key == "0" or key[0] != "0"):
        return int(key)
    return None


def _check_keys(data: dict, where: str) -> None:
    bad = next((k for k in data if _image_id(k) is None), None)
    if bad is not None:
        raise _Refused(f"{where}: key {_short(bad)} is not an image id (a non-negative integer like '12')")


def _real(v: Any) -> float | None:
    """v as a finite float if it is a JSON number (not a bool), else None."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def _integer(v: Any) -> int | None:
    """v as an int if it is a JSON integer (5 or 5.0, not a bool), else None."""
    if isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    return int(v) if isinstance(v, float) and v.is_integer() else None


def _field(entry: dict, name: str, at: str) -> Any:
    if name not in entry:
        raise _Refused(f"{at} {name} is missing")
    return entry[name]


def _reals(entry: dict, name: str, n: int, at: str) -> np.ndarray:
    """entry[name] as (n,) float64 if it is a list of n finite numbers."""
    v = _field(entry, name, at)
    vals = [_real(x) for x in v] if isinstance(v, list) and len(v) == n else [None]
    if None in vals:
        raise _Refused(f"{at} {name} must be {n} finite numbers, got {_short(v)}")
    return np.array(vals, dtype=np.float64)


def _object(v: Any, at: str) -> dict:
    if not isinstance(v, dict):
        raise _Refused(f"{at} must be an object, got {_short(v)}")
    return v


def _list(v: Any, at: str) -> list:
    if not isinstance(v, list):
        raise _Refused(f"{at} must be a list, got {_short(v)}")
    return v


# -- annotations -----------------------------------------------------------------------

def _parse_camera(entry: Any, at: str) -> tuple[np.ndarray, float]:
    """scene_camera.json entry -> K (3,3) float64, depth_scale (mm per unit)."""
    _object(entry, at)
    K = _reals(entry, "cam_K", 9, at).reshape(3, 3)
    if not is_pinhole(K):
        raise _Refused(f"{at} cam_K must be a pinhole matrix [fx, s, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0, "
                       f"got {_short(entry['cam_K'])}")
    scale = entry.get("depth_scale", 1.0)  # BOP test scenes give it; absent means mm
    s = _real(scale)
    if s is None or s <= 0:
        raise _Refused(f"{at} depth_scale must be a finite number > 0 (mm per unit), got {_short(scale)}")
    return K, s


def _parse_pose(entry: Any, at: str) -> GroundTruth:
    """scene_gt.json object -> GroundTruth (t in metres)."""
    _object(entry, at)
    obj_id = _integer(_field(entry, "obj_id", at))
    if obj_id is None or not 1 <= obj_id <= MAX_OBJ_ID:
        raise _Refused(f"{at} obj_id must be an integer in 1..{MAX_OBJ_ID}, got {_short(entry['obj_id'])}")
    R = _reals(entry, "cam_R_m2c", 9, at).reshape(3, 3)
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise _Refused(f"{at} cam_R_m2c must be a rotation (row-major, orthonormal, det +1), "
                       f"got {_short(entry['cam_R_m2c'])}")
    t = _reals(entry, "cam_t_m2c", 3, at) / 1000.0
    return GroundTruth(obj_id, R, t)


def _bbox(info: dict, name: str, at: str) -> tuple[int, int, int, int] | None:
    v = info.get(name)
    if v is None:
        return None
    vals = [_integer(x) for x in v] if isinstance(v, list) and len(v) == 4 else [None]
    if None in vals:
        raise _Refused(f"{at} {name} must be 4 integers (x, y, w, h), got {_short(v)}")
    return tuple(vals)


def _add_info(g: GroundTruth, info: Any, at: str) -> None:
    """Fill g's visibility fields from its scene_gt_info.json object (absent or null fields stay None)."""
    _object(info, at)
    v = info.get("visib_fract")
    if v is not None:
        g.visib_fract = _real(v)
        if g.visib_fract is None or not 0.0 <= g.visib_fract <= 1.0:
            raise _Refused(f"{at} visib_fract must be a number in [0, 1], got {_short(v)}")
    g.bbox_visib, g.bbox_obj = _bbox(info, "bbox_visib", at), _bbox(info, "bbox_obj", at)
    n = info.get("px_count_visib")
    if n is not None:
        g.px_count_visib = _integer(n)
        if g.px_count_visib is None or g.px_count_visib < 0:
            raise _Refused(f"{at} px_count_visib must be an integer >= 0, got {_short(n)}")


def _parse_gt(entries: Any, infos: Any, at_gt: str, at_info: str) -> list[GroundTruth]:
    """One frame's scene_gt.json entry and scene_gt_info.json entry (or None) -> GroundTruth list."""
    _list(entries, at_gt)
    if infos is not None and len(_list(infos, at_info)) != len(entries):
        raise _Refused(f"{at_info} has {len(infos)} objects, scene_gt.json has {len(entries)}")
    out = []
    for i, e in enumerate(entries):
        g = _parse_pose(e, f"{at_gt}[{i}]")
        if infos is not None:
            _add_info(g, infos[i], f"{at_info}[{i}]")
        out.append(g)
    return out


# -- reading ---------------------------------------------------------------------------

def _scene_id(scene_dir: Path) -> int:
    return int(scene_dir.name) if scene_dir.name.isascii() and scene_dir.name.isdigit() else 0


def read_frame(scene_dir: str | os.PathLike, im_id: int, camera: dict | None = None, gt: dict | None = None,
               gt_info: dict | None = None, max_side: int = MAX_SIDE) -> Frame | FrameError:
    """Read one frame; any problem with it comes back as a FrameError whose reason names the file and field.

    camera, gt, gt_info: parsed scene_camera.json / scene_gt.json / scene_gt_info.json
    (camera is read from the scene when None; gt / gt_info None: not annotated).
    max_side: an image wider or taller than this (px) is refused from its header, undecoded.
    """
    _check_max_side(max_side)
    scene_dir, im_id = Path(scene_dir), int(im_id)
    sid, key = _scene_id(scene_dir), str(im_id)
    cam_where = _where(scene_dir, "scene_camera.json")
    try:
        if camera is None:
            camera = _load_json(scene_dir / "scene_camera.json", cam_where)
        if key not in camera:
            raise _Refused(f"{cam_where}: no entry '{key}'")
        K, depth_scale = _parse_camera(camera[key], f"{cam_where}: entry '{key}'")
        gts = []  # annotations first: they are cheaper to refuse than images are to decode
        if gt is not None and key in gt:
            gts = _parse_gt(gt[key], None if gt_info is None else gt_info.get(key),
                            f"{_where(scene_dir, 'scene_gt.json')}: entry '{key}'",
                            f"{_where(scene_dir, 'scene_gt_info.json')}: entry '{key}'")
        rgb = _read_rgb(scene_dir, im_id, max_side)
        depth = _read_depth(scene_dir, im_id, max_side)
        if depth.shape != rgb.shape[:2]:
            raise _Refused(f"{_where(scene_dir, 'depth', f'{im_id:06d}.png')}: depth is "
                           f"{depth.shape[1]}x{depth.shape[0]} px, its rgb image {rgb.shape[1]}x{rgb.shape[0]}")
    except _Refused as e:
        return FrameError(sid, im_id, _one_line(str(e)))
    except MemoryError:
        return FrameError(sid, im_id, f"{_where(scene_dir)}: out of memory reading frame {im_id} (lower max_side?)")
    return Frame(sid, im_id, rgb, depth, depth_scale, K, gts, scene_dir)


def _load_annotations(scene_dir: Path, name: str) -> tuple[dict | None, str | None]:
    """An optional scene_gt*.json: (data, None); (None, None) if absent; (None, reason) if unusable."""
    path = scene_dir / name
    if not os.path.lexists(path):
        return None, None
    where = _where(scene_dir, name)
    try:
        data = _load_json(path, where)
        _check_keys(data, where)
    except _Refused as e:
        return None, _one_line(str(e))
    return data, None


def read_scene(scene_dir: str | os.PathLike, im_ids: Iterable[int] | None = None,
               max_side: int = MAX_SIDE) -> Iterator[Frame | FrameError]:
    """Frames of one BOP scene in im_id order (or of the given im_ids).

    scene_gt.json / scene_gt_info.json are optional (frames then have gt == []
    or visib_fract None). Raises SceneError if scene_camera.json is missing,
    not a regular file, not JSON or has a key that is no image id; a bad entry
    only fails its own frame. A scene_gt*.json that cannot be used as a whole
    fails every frame (their GT is unknown). Every per-frame problem is yielded
    as a FrameError. max_side: see read_frame.
    """
    _check_max_side(max_side)
    scene_dir = Path(scene_dir)
    cam_path = scene_dir / "scene_camera.json"
    if not os.path.lexists(cam_path):
        raise SceneError(_one_line(f"{scene_dir}: not a BOP scene (no scene_camera.json)"))
    cam_where = _where(scene_dir, "scene_camera.json")
    try:
        camera = _load_json(cam_path, cam_where)
        _check_keys(camera, cam_where)
    except _Refused as e:
        raise SceneError(_one_line(str(e))) from None
    gt, gt_bad = _load_annotations(scene_dir, "scene_gt.json")
    gt_info, info_bad = _load_annotations(scene_dir, "scene_gt_info.json")
    sid = _scene_id(scene_dir)
    ids = sorted(int(k) for k in camera) if im_ids is None else [int(i) for i in im_ids]
    for im_id in ids:
        if gt_bad or info_bad:  # the GT of every frame is unknown: say so, frame by frame
            yield FrameError(sid, im_id, gt_bad or info_bad)
            continue
        yield read_frame(scene_dir, im_id, camera, gt, gt_info, max_side)


def scene_dirs(root: str | os.PathLike) -> list[Path]:
    """BOP scene folders under a dataset split root (sub-folders holding scene_camera.json), sorted."""
    root = Path(root)
    if (root / "scene_camera.json").exists():
        return [root]
    return sorted((p for p in root.iterdir() if p.is_dir() and (p / "scene_camera.json").exists()),
                  key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name))


def iter_scenes(root: str | os.PathLike, max_side: int = MAX_SIDE) -> Iterator[Frame | FrameError]:
    """Frames of every scene under root (e.g. lm/test), scene by scene; a root that is itself a scene works too."""
    dirs = scene_dirs(root)
    if not dirs:
        raise SceneError(f"{root}: no BOP scene folders (with scene_camera.json) found")
    for d in dirs:
        yield from read_scene(d, max_side=max_side)


def model_symmetries(entry: dict) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[tuple[np.ndarray, np.ndarray]]]:
    """A models_info entry's symmetries (mm) in metres: discrete [(R (3,3), t (3,))], continuous
    [(axis (3,), offset (3,))]; empty lists when it declares none."""
    sym_d = []
    for s in entry.get("symmetries_discrete", []):
        T = np.asarray(s, dtype=np.float64).reshape(4, 4)
        sym_d.append((T[:3, :3], T[:3, 3] / 1000.0))
    sym_c = [(np.asarray(s["axis"], dtype=np.float64), np.asarray(s.get("offset", [0, 0, 0]), float) / 1000.0)
             for s in entry.get("symmetries_continuous", [])]
    return sym_d, sym_c


def read_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """models_info.json (mm) -> {obj_id: ModelInfo in metres}."""
    data = _load_json(Path(path), str(path))
    out = {}
    for k, e in data.items():
        sym_d, sym_c = model_symmetries(e)
        out[int(k)] = ModelInfo(int(k), float(e["diameter"]) / 1000.0,
                                np.array([e.get("min_x", 0.0), e.get("min_y", 0.0), e.get("min_z", 0.0)]) / 1000.0,
                                np.array([e.get("size_x", 0.0), e.get("size_y", 0.0), e.get("size_z", 0.0)]) / 1000.0,
                                sym_d, sym_c, e)
    return out


# -- writing ---------------------------------------------------------------------------

def bbox_of(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the True pixels; [-1, -1, -1, -1] when there are none (BOP)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def gt_info_entry(mask: np.ndarray, mask_visib: np.ndarray, depth_raw: np.ndarray) -> dict:
    """BOP scene_gt_info entry from the full and visible masks (H,W) bool and the depth image."""
    n_all = int(mask.sum())
    n_vis = int(mask_visib.sum())
    return {"bbox_obj": bbox_of(mask), "bbox_visib": bbox_of(mask_visib), "px_count_all": n_all,
            "px_count_valid": int((mask & (depth_raw > 0)).sum()), "px_count_visib": n_vis,
            "visib_fract": round(n_vis / n_all, 9) if n_all else 0.0}


def _dump_bop_json(data: dict, path: Path) -> None:
    """One line per image id, keys in numeric order (as bop_toolkit writes them); atomic."""
    keys = sorted(data, key=int)
    body = ",\n".join(f'  "{k}": {json.dumps(data[k], sort_keys=True)}' for k in keys)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write("{\n" + body + ("\n" if keys else "") + "}\n")
    os.replace(tmp, path)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {path}")


class SceneWriter:
    """Write one BOP scene folder frame by frame; `close()` (or `flush()`) writes the JSON files.

    rgb_ext: ".png" (lossless, default) or ".jpg" (quality jpg_quality) for long recordings.
    """

    def __init__(self, scene_dir: str | os.PathLike, scene_id: int = 0, rgb_ext: str = ".png",
                 jpg_quality: int = 95):
        if rgb_ext not in (".png", ".jpg"):
            raise ValueError(f"rgb_ext must be .png or .jpg, not {rgb_ext!r}")
        self.dir = Path(scene_dir)
        self.scene_id = int(scene_id)
        self.rgb_ext, self.jpg_quality = rgb_ext, int(jpg_quality)
        self.camera: dict[str, dict] = {}
        self.gt: dict[str, list] = {}
        self.gt_info: dict[str, list] = {}
        for d in ("rgb", "depth"):
            (self.dir / d).mkdir(parents=True, exist_ok=True)
        self.closed = False

    def add(self, im_id: int, rgb: np.ndarray, depth_raw: np.ndarray, K: np.ndarray, depth_scale: float = 1.0,
            gt: Sequence[GroundTruth] = (), masks: Sequence[np.ndarray] | None = None,
            masks_visib: Sequence[np.ndarray] | None = None) -> None:
        """Add frame im_id. rgb (H,W,3) uint8 RGB; depth_raw (H,W) uint16; masks[i] / masks_visib[i]
        (H,W) bool belong to gt[i] and, when given, yield scene_gt_info.json and mask/, mask_visib/."""
        if self.closed:
            raise ValueError("SceneWriter is closed")
        im_id = int(im_id)
        rgb = np.asarray(rgb)
        depth_raw = np.asarray(depth_raw)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H,W,3) uint8, got {rgb.shape} {rgb.dtype}")
        if depth_raw.shape != rgb.shape[:2] or depth_raw.dtype != np.uint16:
            raise ValueError(f"depth_raw must be (H,W)={rgb.shape[:2]} uint16, got {depth_raw.shape} {depth_raw.dtype}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3,3), got {K.shape}")
        if (masks is None) != (masks_visib is None):
            raise ValueError("give both masks and masks_visib, or neither")
        if masks is not None and not (len(masks) == len(masks_visib) == len(gt)):
            raise ValueError("masks, masks_visib and gt must have one entry per object")
        if str(im_id) in self.camera:
            raise ValueError(f"im_id {im_id} already written")
        if self.rgb_ext == ".png":
            _write_png(self.dir / "rgb" / f"{im_id:06d}.png", rgb[:, :, ::-1])
        elif not cv2.imwrite(str(self.dir / "rgb" / f"{im_id:06d}.jpg"), rgb[:, :, ::-1],
                             [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality]):
            raise OSError(f"cannot write rgb {im_id}")
        _write_png(self.dir / "depth" / f"{im_id:06d}.png", depth_raw)
        self.camera[str(im_id)] = {"cam_K": [float(x) for x in K.ravel()], "depth_scale": float(depth_scale)}
        entries = []
        for g in gt:
            R = np.asarray(g.R, dtype=np.float64).reshape(3, 3)
            t = np.asarray(g.t, dtype=np.float64).reshape(3) * 1000.0
            entries.append({"cam_R_m2c": [round(float(x), 12) for x in R.ravel()],
                            "cam_t_m2c": [round(float(x), 9) for x in t], "obj_id": int(g.obj_id)})
        self.gt[str(im_id)] = entries
        if masks is not None:
            for d in ("mask", "mask_visib"):
                (self.dir / d).mkdir(exist_ok=True)
            info = []
            for i, (m, mv) in enumerate(zip(masks, masks_visib)):
                m, mv = np.asarray(m, bool), np.asarray(mv, bool)
                if m.shape != depth_raw.shape or mv.shape != depth_raw.shape:
                    raise ValueError(f"mask {i} shape {m.shape} / {mv.shape} != image {depth_raw.shape}")
                _write_png(self.dir / "mask" / f"{im_id:06d}_{i:06d}.png", m.astype(np.uint8) * 255)
                _write_png(self.dir / "mask_visib" / f"{im_id:06d}_{i:06d}.png", mv.astype(np.uint8) * 255)
                info.append(gt_info_entry(m, mv, depth_raw))
            self.gt_info[str(im_id)] = info

    def flush(self) -> None:
        """Write the JSON files for the frames added so far."""
        _dump_bop_json(self.camera, self.dir / "scene_camera.json")
        _dump_bop_json(self.gt, self.dir / "scene_gt.json")
        if self.gt_info:
            _dump_bop_json(self.gt_info, self.dir / "scene_gt_info.json")

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self.closed = True

    def __enter__(self) -> "SceneWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
