"""Training set: rendered samples cached on disk, cut into augmented crops.

Cache (no pickle): ``DIR/shard_PPPPPP_XXXX.npz`` with, for N frames already resized
to the network's resize size (e.g. 320x240, as the edge resizes frames):
    rgb   (N,h,w,3) uint8 RGB (bilinear resize of the render)
    depth (N,h,w) uint16, noise-free depth in 0.1 mm (nearest resize): the radius targets
    depth_sensor (N,h,w) uint16, the sensor model's depth, same unit and sampling: what the
          edge sees, so the normals input comes from it (caches written before it: none)
    mask  (N,h,w) uint8, visible mask of the object (nearest resize): 1 on it, 0 elsewhere
    R (N,3,3), t (N,3) metres, K (N,3,3) of the resized frame
and, in a cache of heaps (WORK/bins/cache: export.sim.bin_scene, several objects and copies a frame),
mask j+1 on instance j, obj (N,) the object index of instance 0 (R, t), more_obj (N,J) those of
instances 1..J (-1: none), more_R (N,J,3,3), more_t (N,J,3)
plus ``DIR/cache_PPPPPP.json`` per writer (count, sizes, seed, render speed).

Crops: the network is fully convolutional, so it trains on crops (e.g.
128x128) and runs on whole frames. A fraction of crops is centred near the
object (jittered), the rest anywhere, partly outside the frame; outside
pixels are 0 after normalisation, as the edge's bottom/right padding.

Inputs "rgb" (3 channels), "rgbn" (6: RGB, then the camera-frame surface
normals of the cached sensor depth) or "rgbns" (7: also each pixel's metric scale),
edge.geometry.depth_channels with the frame's K: the cached frame is the network
grid the edge computes them on. The depth channels are cut from the whole frame's,
never colour-augmented and not normalised; 0 outside the frame, as the edge pads.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from edge.bundle import INPUT_CHANNELS, radius_slice
from edge.geometry import check_input_kind, depth_channels
from export.targets import radius_targets, resize_sample, sample_like_edge

DEPTH_UNIT = 1e-4  # metres per cached depth unit (0.1 mm)
MAX_INSTANCES = 15  # instances of a heap frame beyond its first (the more_* arrays' J as written)
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


@dataclass
class Cache:
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    depth_sensor: np.ndarray | None = None  # (N,h,w) uint16; None in caches written before it
    # (N,) int: which object of a multi-object network each frame shows (concat_caches); None: object 0
    obj: np.ndarray | None = None
    # heap frames (export.sim.bin_scene): mask value j+2 is instance j of these (N,J) objects (-1: none),
    # (N,J,3,3) rotations and (N,J,3) translations; mask value 1 is obj / R / t's instance. None: one a frame
    more_obj: np.ndarray | None = None
    more_R: np.ndarray | None = None
    more_t: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rgb)

    def object_of(self, i: int) -> int:
        """Index of the object frame i shows (0 in a single-object cache; its first instance's in a heap)."""
        return 0 if self.obj is None else int(self.obj[i])

    def instances(self, i: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(object index, R (3,3), t (3,)) of frame i's instances; instance j's pixels are mask == j + 1."""
        out = [(self.object_of(i), self.R[i], self.t[i])]
        if self.more_obj is not None:
            out += [(int(o), self.more_R[i, j], self.more_t[i, j]) for j, o in enumerate(self.more_obj[i]) if o >= 0]
        return out

    def instance_counts(self) -> np.ndarray:
        """(N,) int: instances of each frame (1 but in heaps)."""
        if self.more_obj is None:
            return np.ones(len(self), np.int64)
        return 1 + (self.more_obj >= 0).sum(axis=1)

    def single(self) -> np.ndarray:
        """(N,) bool: frames of one instance (the held-out figures are taken on these alone)."""
        return self.instance_counts() == 1

    def depth_m(self, i: int) -> np.ndarray:
        return self.depth[i].astype(np.float32) * np.float32(DEPTH_UNIT)

    def depth_channels(self, i: int, channels: str, rows: slice = slice(None),
                       cols: slice = slice(None)) -> np.ndarray:
        """The depth channels (h,w,G) float32 of input kind `channels` from frame i's sensor depth
        (the noise-free depth in caches without one; edge.geometry.depth_channels with its K), or
        of the part [rows, cols] (steps of 1): the same values as the whole frame's there,
        computed on the part and a 1-pixel margin (each depends on its 4 neighbours only)."""
        depth = self.depth if self.depth_sensor is None else self.depth_sensor
        h, w = depth.shape[1:]
        y0, y1, _ = rows.indices(h)
        x0, x1, _ = cols.indices(w)
        if y1 <= y0 or x1 <= x0:
            return np.zeros((max(y1 - y0, 0), max(x1 - x0, 0), INPUT_CHANNELS[channels] - 3), np.float32)
        gy0, gx0, gy1, gx1 = max(y0 - 1, 0), max(x0 - 1, 0), min(y1 + 1, h), min(x1 + 1, w)
        K = np.array(self.K[i], np.float64)
        K[0, 2] -= gx0
        K[1, 2] -= gy0
        d = depth[i, gy0:gy1, gx0:gx1].astype(np.float32) * np.float32(DEPTH_UNIT)
        return depth_channels(d, K, channels)[y0 - gy0:y1 - gy0, x0 - gx0:x1 - gx0]


def write_cache(samples: Iterable, out_dir: str | Path, width: int, height: int, n: int,
                shard_size: int = 250, meta: dict | None = None, progress: bool = True, part: int = 0) -> dict:
    """Resize and store rendered samples (attributes rgb, depth, depth_noisy, mask_visib, R, t, K).

    part: several writers may fill one cache (shard_PPPPPP_XXXX.npz, cache_PPPPPP.json).
    Returns the part's info (with the render speed measured).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    buf: dict[str, list] = {k: [] for k in ("rgb", "depth", "depth_sensor", "mask", "R", "t", "K")}
    heap: dict[str, list] = {k: [] for k in ("obj", "more_obj", "more_R", "more_t")}
    shard, count, t0 = 0, 0, time.time()

    def flush():
        nonlocal shard
        if buf["rgb"]:
            arrays = {k: np.stack(v) for k, v in buf.items()}
            arrays.update({k: np.stack(v) for k, v in heap.items() if v})
            np.savez(out / f"shard_{part:06d}_{shard:04d}.npz", **arrays)
            shard += 1
            for v in (*buf.values(), *heap.values()):
                v.clear()

    for s in tqdm(samples, total=n, desc="render", unit="frame", disable=not progress):
        label, poses = instance_label(s)
        rgb, depth, mask, K = resize_sample(np.asarray(s.rgb), np.asarray(s.depth, np.float32), label,
                                            np.asarray(s.K), width, height)
        buf["rgb"].append(rgb.astype(np.uint8))
        buf["depth"].append(_depth_units(depth))
        noisy = np.asarray(s.depth_noisy, np.float32)
        buf["depth_sensor"].append(_depth_units(sample_like_edge(noisy, (height, width))))
        buf["mask"].append(mask)
        buf["R"].append(poses[0][1])
        buf["t"].append(poses[0][2])
        buf["K"].append(K)
        if hasattr(s, "instances"):
            more = poses[1:] + [(-1, np.zeros((3, 3)), np.zeros(3))] * (MAX_INSTANCES + 1 - len(poses))
            heap["obj"].append(poses[0][0])
            heap["more_obj"].append(np.array([o for o, _, _ in more], np.int64))
            heap["more_R"].append(np.stack([R for _, R, _ in more]))
            heap["more_t"].append(np.stack([t for _, _, t in more]))
        count += 1
        if len(buf["rgb"]) >= shard_size:
            flush()
        if count >= n:
            break
    flush()
    info = {"part": part, "count": count, "width": width, "height": height, "shards": shard,
            "seconds": round(time.time() - t0, 1), "ms_per_frame": round(1000 * (time.time() - t0) / max(count, 1), 1)}
    info.update(meta or {})
    (out / f"cache_{part:06d}.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def instance_label(s) -> tuple[np.ndarray, list[tuple[int, np.ndarray, np.ndarray]]]:
    """A rendered sample's instances: label (H,W) uint8 (0: none, j+1: instance j's visible pixels) and
    their (object index, R (3,3), t (3,)) -- one (index -1: set by concat_caches) for a single-object
    sample (mask_visib, R, t), several for a heap (export.sim.bin_scene.BinSample.instances)."""
    if not hasattr(s, "instances"):
        return (np.asarray(s.mask_visib).astype(np.uint8),
                [(-1, np.asarray(s.R, np.float64), np.asarray(s.t, np.float64).reshape(3))])
    if not 0 < len(s.instances) <= MAX_INSTANCES + 1:
        raise ValueError(f"a heap frame holds 1 to {MAX_INSTANCES + 1} instances, got {len(s.instances)}")
    label = np.zeros(np.asarray(s.rgb).shape[:2], np.uint8)
    for j, (_, _, _, m) in enumerate(s.instances):
        label[np.asarray(m, bool)] = j + 1
    return label, [(int(o), np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3))
                   for o, R, t, _ in s.instances]


def _depth_units(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.round(depth_m / DEPTH_UNIT), 0, 65535).astype(np.uint16)


def cache_info(cache_dir: str | Path) -> dict:
    """Summary of a cache's parts: frames, render ms per frame (mean over parts)."""
    parts = [json.loads(p.read_text()) for p in sorted(Path(cache_dir).glob("cache_*.json"))]
    if not parts:
        return {}
    out = {k: v for k, v in parts[0].items() if k not in ("part", "count", "seconds", "ms_per_frame", "shards")}
    out["count"] = sum(p["count"] for p in parts)
    out["ms_per_frame"] = round(float(np.mean([p["ms_per_frame"] for p in parts])), 1)
    out["parts"] = len(parts)
    return out


def load_cache(cache_dir: str | Path) -> Cache:
    d = Path(cache_dir)
    files = sorted(d.glob("shard_*.npz"))
    if not files:
        raise FileNotFoundError(f"no training cache in {d} (render it first)")
    parts = [np.load(f, allow_pickle=False) for f in files]
    cache = Cache(*(np.concatenate([p[k] for p in parts]) for k in ("rgb", "depth", "mask", "R", "t", "K")))
    for k in ("depth_sensor", "obj", "more_obj", "more_R", "more_t"):
        if all(k in p.files for p in parts):
            setattr(cache, k, np.concatenate([p[k] for p in parts]))
    return cache


def per_object(keypoints: np.ndarray) -> np.ndarray:
    """Keypoints (k,3) of one object or (O,k,3) of O objects -> (O,k,3) float64."""
    kps = np.asarray(keypoints, np.float64)
    return kps if kps.ndim == 3 else kps.reshape(1, -1, 3)


def concat_caches(caches: list[Cache]) -> Cache:
    """One cache of the frames of K single-object caches, frame by frame marked with its object
    (Cache.obj = k for the frames of caches[k]; a heap cache keeps its own): the training set of one
    network for K objects. A single-object frame shows one object, the network learns the others'
    channels there as background; a heap frame labels every instance it shows."""
    if not caches:
        raise ValueError("no caches to concatenate")
    sizes = {c.rgb.shape[1:3] for c in caches}
    if len(sizes) != 1:
        raise ValueError(f"caches of different frame sizes {sorted(sizes)}")
    fields = ("rgb", "depth", "mask", "R", "t", "K")
    out = Cache(*(np.concatenate([getattr(c, f) for c in caches]) for f in fields))
    if all(c.depth_sensor is not None for c in caches):
        out.depth_sensor = np.concatenate([c.depth_sensor for c in caches])
    out.obj = np.concatenate([np.full(len(c), k, np.int64) if c.obj is None else c.obj for k, c in enumerate(caches)])
    if any(c.more_obj is not None for c in caches):
        J = max(c.more_obj.shape[1] for c in caches if c.more_obj is not None)

        def pad(c: Cache, field: str, fill, tail: tuple) -> np.ndarray:
            a = getattr(c, field)
            full = np.full((len(c), J) + tail, fill, np.int64 if field == "more_obj" else np.float64)
            if a is not None:
                full[:, :a.shape[1]] = a
            return full
        out.more_obj = np.concatenate([pad(c, "more_obj", -1, ()) for c in caches])
        out.more_R = np.concatenate([pad(c, "more_R", 0.0, (3, 3)) for c in caches])
        out.more_t = np.concatenate([pad(c, "more_t", 0.0, (3,)) for c in caches])
    return out


def object_sides(mask: np.ndarray, max_frames: int = 500) -> np.ndarray:
    """Longest bounding-box side (px) of the object in (up to max_frames evenly spread of) (N,h,w) masks,
    over the frames that show it."""
    from edge.zoom import object_side

    sides = [object_side(m) for m in mask[:: max(1, len(mask) // max_frames)]]
    return np.asarray([s for s in sides if s > 0], np.float64)


def cached_object_sides(cache_dir: str | Path, max_frames: int = 500) -> np.ndarray:
    """object_sides of a cache's masks, reading only the masks of the shards."""
    files = sorted(Path(cache_dir).glob("shard_*.npz"))
    if not files:
        return np.zeros(0)
    masks = [np.load(f, allow_pickle=False)["mask"] for f in files[:: max(1, len(files) // 4)]]
    return object_sides(np.concatenate(masks), max_frames)


def normalize(rgb: np.ndarray) -> np.ndarray:
    """(h,w,3) uint8 or float [0,255] -> (3,h,w) float32, (x/255 - mean)/std."""
    x = rgb.astype(np.float32) / 255.0
    return ((x - np.float32(MEAN)) / np.float32(STD)).transpose(2, 0, 1)


def check_input(channels: str) -> int:
    """Channels of the network input of kind `channels` (rgb: 3, rgbn: 6, rgbns: 7); ValueError for others."""
    return INPUT_CHANNELS[check_input_kind(channels)]


def network_input_kind(summary: dict) -> str:
    """The input ("rgb", "rgbn" or "rgbns") of a trained network from its summary (older summaries: rgb)."""
    return summary.get("net_config", {}).get("input", "rgb")


def frame_input(cache: Cache, i: int, channels: str = "rgb") -> np.ndarray:
    """The network input of whole cached frame i, unpadded: (C,h,w) float32, normalised colour
    then its depth channels (rgbn, rgbns), what the edge's preprocess gives on that frame before
    padding."""
    check_input(channels)
    x = normalize(cache.rgb[i])
    if channels != "rgb":
        x = np.concatenate([x, cache.depth_channels(i, channels).transpose(2, 0, 1)])
    return x


def augment_colour(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, per-channel gain, Gaussian noise, sometimes blur. float32 [0,255]."""
    import cv2

    x = rgb.astype(np.float32)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.4, 1.0)))
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.7, 1.3)
    x = x * rng.uniform(0.9, 1.1, size=3).astype(np.float32)
    x = x + rng.normal(0, rng.uniform(0, 6), size=x.shape).astype(np.float32)
    return np.clip(x, 0, 255)


class CropSampler:
    """Random training crops of a cache, with targets.

    Each item: image (C,c,c) float32 normalised (C = 3, or 6 / 7 for channels "rgbn" / "rgbns":
    the depth channels of the cached frame, cut as the colour), mask (1,c,c) float32 {0,1},
    radius (k,c,c) float32 radius units (0 off the object), valid (1,c,c)
    float32 (object pixel with depth: where the radius loss applies).
    keypoints (k,3), or (O,k,3) for a network of O objects (a concat_caches cache): then
    mask is (O,c,c), radius (O*k,c,c) and valid (O*k,c,c), the frame's object in its own
    channels (seg o, radius o*k..o*k+k-1) and zeros elsewhere; a heap frame's instances each in
    their object's channels, the copies of one object side by side in the same ones.
    """

    def __init__(self, cache: Cache, keypoints: np.ndarray, crop: int = 128, radius_scale: float = 0.1,
                 object_fraction: float = 0.8, augment: bool = True, channels: str = "rgb"):
        self.channels, self.in_channels = channels, check_input(channels)
        self.cache, self.kps = cache, per_object(keypoints)
        self.objects = len(self.kps)
        self.crop, self.radius_scale = int(crop), float(radius_scale)
        self.object_fraction, self.augment = object_fraction, augment
        self.counts = cache.instance_counts()  # (N,): a heap frame's crops centre on one of its instances

    def _origin(self, i: int, rng: np.random.Generator) -> tuple[int, int]:
        h, w = self.cache.mask.shape[1:]
        c = self.crop
        label = self.cache.mask[i]
        if self.counts[i] > 1:  # around one of its instances
            label = label == rng.integers(1, self.counts[i] + 1)
        ys, xs = np.nonzero(label)
        if len(xs) and rng.random() < self.object_fraction:
            cx = (xs.min() + xs.max()) / 2 + rng.uniform(-c / 3, c / 3)
            cy = (ys.min() + ys.max()) / 2 + rng.uniform(-c / 3, c / 3)
        else:  # anywhere, up to a quarter crop outside the frame (padding)
            cx, cy = rng.uniform(-c / 4, w + c / 4), rng.uniform(-c / 4, h + c / 4)
        return int(round(cy - c / 2)), int(round(cx - c / 2))

    def item(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        cache, c = self.cache, self.crop
        h, w = cache.mask.shape[1:]
        y0, x0 = self._origin(i, rng)
        # intersection of the crop with the frame
        fy0, fx0, fy1, fx1 = max(y0, 0), max(x0, 0), min(y0 + c, h), min(x0 + c, w)
        k, n = self.kps.shape[1], self.objects
        img = np.zeros((self.in_channels, c, c), np.float32)
        mask = np.zeros((n, c, c), np.float32)
        radius = np.zeros((n * k, c, c), np.float32)
        valid = np.zeros((1 if n == 1 else n * k, c, c), np.float32)
        if fy1 > fy0 and fx1 > fx0:
            sl = (slice(fy0 - y0, fy1 - y0), slice(fx0 - x0, fx1 - x0))
            rgb = cache.rgb[i, fy0:fy1, fx0:fx1]
            img[:3, sl[0], sl[1]] = normalize(augment_colour(rgb, rng) if self.augment else rgb)
            if self.channels != "rgb":  # geometry: not augmented, not normalised
                img[3:, sl[0], sl[1]] = cache.depth_channels(i, self.channels, slice(fy0, fy1),
                                                             slice(fx0, fx1)).transpose(2, 0, 1)
            label = cache.mask[i, fy0:fy1, fx0:fx1]
            K = cache.K[i].copy()
            K[0, 2] -= fx0
            K[1, 2] -= fy0
            depth = cache.depth_m(i)[fy0:fy1, fx0:fx1]
            for j, (o, R, t) in enumerate(cache.instances(i)):
                m = label == j + 1
                if not m.any():
                    continue
                o = o if n > 1 else 0
                r, v = radius_targets(depth, K, m, R, t, self.kps[o], self.radius_scale)
                # instances are disjoint: each writes its own pixels of its object's channels
                mask[o, sl[0], sl[1]][m] = 1.0
                radius[radius_slice(o, k), sl[0], sl[1]][:, m] = r[:, m]
                valid[0 if n == 1 else radius_slice(o, k), sl[0], sl[1]][..., v] = 1.0
        return img, mask, radius, valid

    def batch(self, indices: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        items = [self.item(int(i), rng) for i in indices]
        return tuple(np.stack(x) for x in zip(*items))
