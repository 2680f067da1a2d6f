"""BOP scene folders: read any (ours, LM, LM-O, YCB-V test splits) and write our own.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
    <scene>/scene_camera.json   {"<im_id>": {"cam_K": [9], "depth_scale": s}}
    <scene>/scene_gt.json       {"<im_id>": [{"obj_id", "cam_R_m2c": [9] row-major, "cam_t_m2c": [3] mm}]}
    <scene>/scene_gt_info.json  {"<im_id>": [{"bbox_obj", "bbox_visib", "px_count_all",
                                 "px_count_valid", "px_count_visib", "visib_fract"}]}
    <scene>/rgb/<im_id:06d>.png|.jpg, depth/<im_id:06d>.png (uint16, raw * depth_scale = mm),
    <scene>/mask/ and mask_visib/<im_id:06d>_<gt_idx:06d>.png
Inside the code: metres; on disk: millimetres, as BOP defines.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np

RGB_DIRS = ("rgb", "gray")
RGB_EXTS = (".png", ".jpg", ".jpeg", ".tif")


class SceneError(ValueError):
    """The folder is not a readable BOP scene (no scene_camera.json, or it is corrupt)."""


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
        return (self.depth_raw.astype(np.float32) * np.float32(self.depth_scale / 1000.0)).astype(np.float32)

    def _mask(self, folder: str, gt_index: int) -> np.ndarray | None:
        if self.scene_dir is None:
            return None
        p = self.scene_dir / folder / f"{self.im_id:06d}_{gt_index:06d}.png"
        m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.exists() else None
        return None if m is None else m > 0

    def mask_visib(self, gt_index: int) -> np.ndarray | None:
        """Visible mask (H,W) bool of gt[gt_index] from mask_visib/, or None if absent."""
        return self._mask("mask_visib", gt_index)

    def mask(self, gt_index: int) -> np.ndarray | None:
        """Full-silhouette mask (H,W) bool of gt[gt_index] from mask/, or None if absent."""
        return self._mask("mask", gt_index)


@dataclass
class FrameError:
    """A frame that could not be read; iteration goes on after it."""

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


# -- reading ---------------------------------------------------------------------------

def _load_json(path: Path) -> dict:
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, dict):
        raise ValueError("top level is not an object")
    return data


def _scene_id(scene_dir: Path) -> int:
    return int(scene_dir.name) if scene_dir.name.isdigit() else 0


def _find_rgb(scene_dir: Path, im_id: int) -> Path | None:
    for d in RGB_DIRS:
        for ext in RGB_EXTS:
            p = scene_dir / d / f"{im_id:06d}{ext}"
            if p.exists():
                return p
    return None


def _parse_gt(entries, info_entries) -> list[GroundTruth]:
    out = []
    for i, e in enumerate(entries):
        R = np.asarray(e["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(e["cam_t_m2c"], dtype=np.float64).reshape(3) / 1000.0
        info = info_entries[i] if info_entries is not None and i < len(info_entries) else {}
        bv, bo = info.get("bbox_visib"), info.get("bbox_obj")
        out.append(GroundTruth(int(e["obj_id"]), R, t,
                               None if info.get("visib_fract") is None else float(info["visib_fract"]),
                               None if bv is None else tuple(int(x) for x in bv),
                               None if bo is None else tuple(int(x) for x in bo),
                               None if info.get("px_count_visib") is None else int(info["px_count_visib"])))
    return out


def read_frame(scene_dir: str | os.PathLike, im_id: int, camera: dict | None = None, gt: dict | None = None,
               gt_info: dict | None = None) -> Frame | FrameError:
    """Read one frame; any problem comes back as a FrameError with the reason."""
    scene_dir = Path(scene_dir)
    sid = _scene_id(scene_dir)
    try:
        if camera is None:
            camera = _load_json(scene_dir / "scene_camera.json")
        cam = camera.get(str(im_id))
        if cam is None:
            return FrameError(sid, im_id, "no entry in scene_camera.json")
        K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        depth_scale = float(cam.get("depth_scale", 1.0))
        rgb_path = _find_rgb(scene_dir, im_id)
        if rgb_path is None:
            return FrameError(sid, im_id, f"missing rgb/{im_id:06d}.png|.jpg")
        rgb = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if rgb is None:
            return FrameError(sid, im_id, f"unreadable image {rgb_path.name}")
        rgb = np.ascontiguousarray(rgb[:, :, ::-1])
        depth_path = scene_dir / "depth" / f"{im_id:06d}.png"
        if not depth_path.exists():
            return FrameError(sid, im_id, f"missing depth/{depth_path.name}")
        depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if depth is None:
            return FrameError(sid, im_id, f"unreadable depth {depth_path.name}")
        if depth.ndim != 2 or depth.dtype not in (np.uint16, np.uint8):
            return FrameError(sid, im_id, f"depth {depth_path.name} is not single-channel 16-bit "
                                          f"(shape {depth.shape}, {depth.dtype})")
        depth = depth.astype(np.uint16)
        if depth.shape != rgb.shape[:2]:
            return FrameError(sid, im_id, f"rgb {rgb.shape[1]}x{rgb.shape[0]} and depth "
                                          f"{depth.shape[1]}x{depth.shape[0]} differ")
        gts = []
        if gt is not None and str(im_id) in gt:
            gts = _parse_gt(gt[str(im_id)], None if gt_info is None else gt_info.get(str(im_id)))
        return Frame(sid, im_id, rgb, depth, depth_scale, K, gts, scene_dir)
    except (KeyError, ValueError, TypeError) as e:
        return FrameError(sid, im_id, f"bad annotation: {type(e).__name__}: {e}")


def read_scene(scene_dir: str | os.PathLike, im_ids: Iterable[int] | None = None) -> Iterator[Frame | FrameError]:
    """Frames of one BOP scene in im_id order (or of the given im_ids).

    scene_gt.json / scene_gt_info.json are optional (frames then have gt == []
    or visib_fract None). Raises SceneError if scene_camera.json is missing or
    corrupt; every per-frame problem is yielded as a FrameError instead.
    """
    scene_dir = Path(scene_dir)
    cam_path = scene_dir / "scene_camera.json"
    if not cam_path.exists():
        raise SceneError(f"{scene_dir}: not a BOP scene (no scene_camera.json)")
    try:
        camera = _load_json(cam_path)
    except (OSError, ValueError) as e:
        raise SceneError(f"{cam_path}: {e}") from e
    sid = _scene_id(scene_dir)
    optional = {}
    bad = {}
    for name in ("scene_gt.json", "scene_gt_info.json"):
        p = scene_dir / name
        optional[name] = None
        if p.exists():
            try:
                optional[name] = _load_json(p)
            except (OSError, ValueError) as e:
                bad[name] = f"{name} unreadable: {e}"
    try:
        ids = sorted(int(k) for k in camera) if im_ids is None else [int(i) for i in im_ids]
    except ValueError as e:
        raise SceneError(f"{cam_path}: non-integer image id ({e})") from e
    for im_id in ids:
        if "scene_gt.json" in bad:  # the GT of every frame is unknown: say so, frame by frame
            yield FrameError(sid, im_id, bad["scene_gt.json"])
            continue
        yield read_frame(scene_dir, im_id, camera, optional["scene_gt.json"], optional["scene_gt_info.json"])


def scene_dirs(root: str | os.PathLike) -> list[Path]:
    """BOP scene folders under a dataset split root (sub-folders holding scene_camera.json), sorted."""
    root = Path(root)
    if (root / "scene_camera.json").exists():
        return [root]
    return sorted((p for p in root.iterdir() if p.is_dir() and (p / "scene_camera.json").exists()),
                  key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name))


def iter_scenes(root: str | os.PathLike) -> Iterator[Frame | FrameError]:
    """Frames of every scene under root (e.g. lm/test), scene by scene; a root that is itself a scene works too."""
    dirs = scene_dirs(root)
    if not dirs:
        raise SceneError(f"{root}: no BOP scene folders (with scene_camera.json) found")
    for d in dirs:
        yield from read_scene(d)


def read_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """models_info.json (mm) -> {obj_id: ModelInfo in metres}."""
    data = _load_json(Path(path))
    out = {}
    for k, e in data.items():
        sym_d = []
        for s in e.get("symmetries_discrete", []):
            T = np.asarray(s, dtype=np.float64).reshape(4, 4)
            sym_d.append((T[:3, :3], T[:3, 3] / 1000.0))
        sym_c = [(np.asarray(s["axis"], dtype=np.float64), np.asarray(s.get("offset", [0, 0, 0]), float) / 1000.0)
                 for s in e.get("symmetries_continuous", [])]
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
