"""Training-data mode: an endless, seeded stream of rendered samples of one object.

    from export.sim.objects import duck
    from export.sim.training import iter_training_samples
    for s in iter_training_samples(duck(), n=1000, seed=0, width=320, height=240):
        s.rgb, s.depth_noisy, s.mask_visib, s.R, s.t, s.K ...

Each sample: the object in a uniformly random orientation (the whole view
sphere and in-plane rotation; an untextured mesh in random colours/textures in
most frames, since it says nothing of the real object's looks), its bbox centre at depth 0.35-1.2 m anywhere
in the image with the object inside the frame; a textured backdrop plane at a
random tilt behind it (or a procedural image background with no depth);
YCB / pybullet_data distractors in random colours/textures, some of them
between the camera and the object so that it is partly occluded (visible
fraction >= min_visib); random light; the sensor's depth model
(export.sim.depth_noise) and the camera's image formation (appearance.camera_effects). Sample i
depends only on (seed, i) and the arguments, never on n or start, so shards
(start, n) and caches agree.

Speed, measured on this project's 2-vCPU EPYC host while other jobs kept it at
load 2-4 (single-threaded; one full TinyRenderer pass + one window pass around
the object for its full silhouette per sample), `python -m export.sim.training --bench`:
  640x480: 4-5 samples/s with clutter, 8-10 without;  320x240: 14-21 samples/s with clutter.
Roughly half of a 640x480 sample is getCameraImage, the rest depth noise and photometrics.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .appearance import camera_effects, random_light, texture_pool
from .camera import default_K
from .depth_noise import SensorNoise, StereoNoise, apply_sensor_noise
from .objects import MeshObject, distractor_catalogue, is_untextured, load_distractor, lookalikes, render_mesh
from .render import Renderer

CACHE_VERSION = 3
_PARK = np.array([0.0, 0.0, -100.0])  # behind the camera: never rendered


@dataclass
class Sample:
    """One rendered training sample; camera frame = OpenCV, pose model-to-camera.

    rgb (H,W,3) uint8 RGB; depth (H,W) float32 m noise-free (0 = nothing);
    depth_noisy (H,W) float32 m through the sensor's depth model (0 = invalid);
    mask_visib / mask (H,W) bool visible / full silhouette; R (3,3), t (3,) m; K (3,3).
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    depth_noisy: np.ndarray
    mask_visib: np.ndarray
    mask: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    obj_id: int = 1

    @property
    def visib_fract(self) -> float:
        n = int(self.mask.sum())
        return float(self.mask_visib.sum()) / n if n else 0.0

    _ARRAYS = ("rgb", "depth", "depth_noisy", "mask_visib", "mask", "R", "t", "K")

    def save_npz(self, path: str | os.PathLike) -> None:
        tmp = str(path) + ".tmp.npz"
        np.savez_compressed(tmp, index=self.index, obj_id=self.obj_id,
                            **{k: getattr(self, k) for k in self._ARRAYS})
        os.replace(tmp, path)

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> "Sample":
        with np.load(path, allow_pickle=False) as z:
            return cls(index=int(z["index"]), obj_id=int(z["obj_id"]), **{k: z[k] for k in cls._ARRAYS})


@dataclass(frozen=True)
class SceneConfig:
    """Randomisation ranges of the training scenes."""

    distance: tuple[float, float] = (0.35, 1.2)   # depth of the object's bbox centre (m)
    clutter: bool = True
    max_distractors: int = 6
    max_occluders: int = 2
    min_visib: float = 0.25                       # distractors are removed until visible >= this
    backdrop_prob: float = 0.85                   # else an image background with no depth
    backdrop_gap: tuple[float, float] = (0.0, 0.6)
    backdrop_max_tilt_deg: float = 70.0
    photometric_strength: float = 1.0
    n_textures: int = 24
    # distractor meshes one stream draws from, 0: the whole catalogue (what a test scene or a real
    # cell may put beside the target; with 16 of the 93, the round fruits the peach's test scenes hold
    # were never shown to its network as background)
    n_distractor_meshes: int = 0
    # look-alikes as background: this share of the distractor draws comes from the n_lookalikes meshes
    # nearest the target in size and proportions (objects.lookalikes). An untextured target is told
    # from a ball or box of nearly its size by its shape alone; drawn evenly, each of them is in
    # about 1 frame in 30
    lookalike_share: float = 0.5
    n_lookalikes: int = 8
    margin_px: int = 2
    # an untextured mesh says nothing of the real object's colour: random looks in this share of frames
    untextured_looks: float = 0.75
    # ... and when the real colour is given (new-object --colour): its own look in most frames, random
    # looks in the rest, so the network still learns the shape
    known_colour_looks: float = 0.25
    # a pick cell's parts rest on a table among others: in this share of the samples whose pose rests on
    # a support (new-object --poses resting), the backdrop is that support, under the target, and the
    # distractors rest on it around the target, the occluders in front (TrainingScene._on_table).
    # Floating, a box's base edge never met a surface and a flat part never lay beside another
    table_share: float = 0.5
    table_gap: tuple[float, float] = (0.6, 2.5)  # distractor centre from the target's, x the sum of their radii


def distractor_weights(target: MeshObject, distractors: list[MeshObject], share: float,
                       n_lookalikes: int) -> np.ndarray | None:
    """Draw probabilities (D,) of the distractors: `share` spread evenly over the n_lookalikes
    nearest the target in shape (objects.lookalikes), the rest over the others; None: all alike."""
    n = min(n_lookalikes, len(distractors))
    share = float(share)
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"lookalike_share must be in [0, 1], got {share}")
    if n == 0 or share == 0.0 or n == len(distractors):
        return None
    p = np.full(len(distractors), (1.0 - share) / (len(distractors) - n))
    p[lookalikes(target, distractors, n)] = share / n
    return p / p.sum()


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform rotation (3,3): normalised Gaussian quaternion."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rotation_to(n: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is the unit vector n."""
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(a, n)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n], axis=1)


def _planar_uv(v: np.ndarray) -> np.ndarray:
    """UVs in [0,1] by projecting onto two oblique axes (for meshes that have none)."""
    p = np.stack([v[:, 0] + 0.5 * v[:, 2], v[:, 1] + 0.5 * v[:, 2]], 1)
    p = (p - p.min(0)) / max(float(np.ptp(p, axis=0).max()), 1e-9)
    return p.astype(np.float32)


def _quad(size: float) -> MeshObject:
    h = size / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return MeshObject("backdrop", 0, v, f, uv)


class TrainingScene:
    """Renderer state shared by the samples of one stream (textures, distractor meshes, bodies)."""

    def __init__(self, obj: MeshObject, width: int, height: int, K: np.ndarray, seed: int,
                 config: SceneConfig = SceneConfig(), noise: SensorNoise = StereoNoise()):
        self.obj, self.W, self.H = obj, int(width), int(height)
        self.K = np.asarray(K, dtype=np.float64)
        self.seed, self.cfg, self.noise = int(seed), config, noise
        rng = np.random.default_rng([self.seed, 0x5EED])
        self.textures = texture_pool(rng, config.n_textures)
        self.white = np.full((4, 4, 3), 255, np.uint8)
        self.scene = Renderer(self.W, self.H, self.K)
        self.solo = Renderer(self.W, self.H, self.K)
        v, f, _, _ = render_mesh(obj)
        self.untextured = is_untextured(obj)
        if self.untextured:  # planar UVs, so that the random looks can be textures
            looks = copy.copy(obj)
            looks.render_mesh = (v, f, _planar_uv(v), None)
            self.body = self.scene.add(looks, t=_PARK, texture=self.white)
        else:
            self.body = self.scene.add(obj, t=_PARK)
        self.solo_body = self.solo.add(obj, t=_PARK)
        self.backdrop = self.scene.add(_quad(4.0), t=_PARK, texture=self.textures[0])
        self.distractors: list[MeshObject] = []
        self._live: list[int] = []  # distractor bodies of the current sample
        if config.clutter:
            cat = distractor_catalogue(obj)
            n = len(cat) if config.n_distractor_meshes <= 0 else min(config.n_distractor_meshes, len(cat))
            pick = rng.choice(len(cat), size=n, replace=False)
            for j in sorted(pick.tolist()):
                d = load_distractor(*cat[j])
                v, f, uv, tex = render_mesh(d)
                if uv is None:  # give untextured meshes UVs so procedural textures apply
                    d.render_mesh = (v, f, _planar_uv(v), None)
                self.distractors.append(d)
        self.draw_p = distractor_weights(obj, self.distractors, config.lookalike_share, config.n_lookalikes)

    def close(self) -> None:
        self.scene.close()
        self.solo.close()

    # -- sampling ----------------------------------------------------------------------
    def _object_pose(self, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """R (3,3), t (3,) model-to-camera, c (3,) the bbox centre in the camera frame, and the upward
        normal (3,) of the support the object rests on (None: it floats; a uniform rotation does)."""
        R = random_rotation(rng)
        Z = rng.uniform(*self.cfg.distance)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        r = self.obj.radius
        mu = fx * r / Z + self.cfg.margin_px
        mv = fy * r / Z + self.cfg.margin_px
        u = rng.uniform(mu, self.W - 1 - mu) if self.W - 1 > 2 * mu else cx
        v = rng.uniform(mv, self.H - 1 - mv) if self.H - 1 > 2 * mv else cy
        c = Z * np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        return R, c - R @ self.obj.bbox_center, c, None

    def _place_distractors(self, rng, c: np.ndarray, table: tuple[np.ndarray, np.ndarray] | None = None) -> list[int]:
        """Pose k distractors (some occluding); returns the occluder bodies (most disruptive first).

        table: (foot (3,), up (3,)) the support under the target (_on_table): the distractors rest on it."""
        for b in self._live:  # bodies are cheap; parked ones would still cost render time
            self.scene.remove(b)
        self._live = []
        if not self.cfg.clutter or not self.distractors:
            return []
        n_occ = int(rng.integers(0, self.cfg.max_occluders + 1))
        k = max(n_occ, int(rng.integers(0, self.cfg.max_distractors + 1)))
        chosen = rng.choice(len(self.distractors), size=min(k, len(self.distractors)), replace=False, p=self.draw_p)
        r_obj, Z = self.obj.radius, c[2]
        fx = self.K[0, 0]
        occluders = []
        for j, idx in enumerate(chosen.tolist()):
            d = self.distractors[idx]
            r_d = d.radius
            R = random_rotation(rng)
            rgba, tex = self._random_looks(rng)
            if table is not None:
                pc, occ = self._resting_place(rng, d, R, c, table, j < n_occ), j < n_occ
                if pc[2] - r_d < 0.2:  # at or behind the camera
                    continue
            elif j < n_occ and Z - r_obj - r_d > 0.22:
                # between camera and object, overlapping its silhouette in the image
                zo = rng.uniform(max(0.2, 0.5 * (Z - r_obj - r_d)), Z - r_obj - r_d)
                ang = rng.uniform(0, 2 * np.pi)
                off_px = (fx * r_obj / Z + fx * r_d / zo) * rng.uniform(0.1, 0.8)
                pc = c / c[2] * zo
                pc[:2] += off_px * zo / fx * np.array([np.cos(ang), np.sin(ang)])
                occ = True
            else:
                for _ in range(8):
                    zo = rng.uniform(max(0.25, Z - 0.3), Z + 0.6)
                    u, v = rng.uniform(0, self.W), rng.uniform(0, self.H)
                    pc = zo * np.array([(u - self.K[0, 2]) / fx, (v - self.K[1, 2]) / self.K[1, 1], 1.0])
                    if np.linalg.norm(pc - c) > r_obj + r_d:
                        break
                else:
                    continue
                occ = False
            body = self.scene.add(d, R, pc - R @ d.bbox_center, rgba=rgba, texture=tex)
            self.scene.set_appearance(body, rgba=rgba, texture=tex)
            self._live.append(body)
            if occ:
                occluders.append(body)
        return occluders

    def _resting_place(self, rng, d: MeshObject, R: np.ndarray, c: np.ndarray, table: tuple[np.ndarray, np.ndarray],
                       in_front: bool) -> np.ndarray:
        """Where distractor d's bbox centre goes (camera frame) for it to rest on the table, in rotation R,
        beside the target (bbox centre c): cfg.table_gap x the sum of the radii away along the table,
        towards the camera (within 45 degrees) when in_front."""
        foot, up = table
        towards = -c - up * float(-c @ up)  # the camera's direction along the table
        e1 = towards / max(float(np.linalg.norm(towards)), 1e-9)
        e2 = np.cross(up, e1)
        a = rng.uniform(-np.pi / 4, np.pi / 4) if in_front else rng.uniform(0, 2 * np.pi)
        lo, hi = self.cfg.table_gap
        gap = (self.obj.radius + d.radius) * rng.uniform(lo, min(hi, 1.0) if in_front else hi)
        lowest = float(((d.vertices.astype(np.float64) - d.bbox_center) @ R.T @ up).min())
        return foot + gap * (np.cos(a) * e1 + np.sin(a) * e2) - lowest * up

    def _on_table(self, rng, posed: np.ndarray, up: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The backdrop as the support the target rests on (plane of normal up through its lowest
        point; posed: its vertices (V,3) in the camera frame); returns (foot (3,): c's projection on it, up)."""
        low = float((posed @ up).min())
        foot = c - up * (float(c @ up) - low)
        self.scene.set_pose(self.backdrop, _rotation_to(up) @ random_rotation_z(rng), foot)
        self.scene.set_appearance(self.backdrop, texture=self.textures[int(rng.integers(len(self.textures)))])
        return foot, up

    def _random_looks(self, rng) -> tuple[tuple, np.ndarray]:
        """(rgba, texture): a procedural texture in half the draws (mostly untinted), else a flat colour."""
        textured = rng.random() < 0.5
        tex = self.textures[int(rng.integers(len(self.textures)))] if textured else self.white
        rgba = tuple(float(x) for x in rng.uniform(0.15, 1.0, 3)) + (1.0,)
        if textured and rng.random() < 0.7:
            rgba = (1.0, 1.0, 1.0, 1.0)
        return rgba, tex

    def _target_looks(self, index: int) -> None:
        """An untextured target's looks for sample `index` (own stream: the other draws stay the same)."""
        if not self.untextured:
            return
        rng = np.random.default_rng([self.seed, int(index), 0x100C5])
        share = self.cfg.known_colour_looks if self.obj.colour_known else self.cfg.untextured_looks
        rgba, tex = self._random_looks(rng) if rng.random() < share else (self.obj.rgba, self.white)
        self.scene.set_appearance(self.body, rgba=rgba, texture=tex)

    def _backdrop(self, rng, c: np.ndarray) -> bool:
        if rng.random() >= self.cfg.backdrop_prob:
            self.scene.set_pose(self.backdrop, np.eye(3), _PARK)
            return False
        to_cam = -c / np.linalg.norm(c)
        tilt = np.deg2rad(rng.uniform(0, self.cfg.backdrop_max_tilt_deg))
        axis = np.cross(to_cam, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        n = to_cam * np.cos(tilt) + np.cross(axis, to_cam) * np.sin(tilt)
        p0 = c - n * (self.obj.radius + rng.uniform(*self.cfg.backdrop_gap))
        R = _rotation_to(n) @ random_rotation_z(rng)
        self.scene.set_pose(self.backdrop, R, p0)
        self.scene.set_appearance(self.backdrop, texture=self.textures[int(rng.integers(len(self.textures)))])
        return True

    def _image_background(self, rng) -> np.ndarray:
        tex = self.textures[int(rng.integers(len(self.textures)))]
        s = int(rng.integers(tex.shape[0] // 2, tex.shape[0] + 1))
        y0, x0 = (int(rng.integers(0, tex.shape[0] - s + 1)) for _ in range(2))
        crop = tex[y0:y0 + s, x0:x0 + s]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return cv2.resize(np.ascontiguousarray(crop), (self.W, self.H), interpolation=cv2.INTER_LINEAR)

    def sample(self, index: int) -> Sample:
        rng = np.random.default_rng([self.seed, int(index)])
        R, t, c, up = self._object_pose(rng)
        self.scene.set_pose(self.body, R, t)
        self.solo.set_pose(self.solo_body, R, t)
        self._target_looks(index)
        posed = self.obj.vertices.astype(np.float64) @ R.T + t
        # its own stream, so the samples not on a table stay as they were
        if up is not None and np.random.default_rng([self.seed, int(index), 0x7AB1E]).random() < self.cfg.table_share:
            self._place_distractors(rng, c, self._on_table(rng, posed, up, c))
        else:
            self._backdrop(rng, c)
            self._place_distractors(rng, c)
        light = random_light(rng, up=(0.0, -0.5, -1.0) / np.linalg.norm([0.0, -0.5, -1.0]))
        bg = self._image_background(rng)
        noise_seed = int(rng.integers(2**63))
        photo_seed = int(rng.integers(2**63))
        mask, _ = self.solo.silhouette(self.solo_body, np.eye(3), np.zeros(3), posed)
        n_all = max(int(mask.sum()), 1)
        while True:
            res = self.scene.render(np.eye(3), np.zeros(3), light)
            vis = (res.seg == self.body) & mask
            if vis.sum() / n_all >= self.cfg.min_visib:
                break
            # too hidden: take away the distractor covering most of the object, render again
            hidden = res.seg[mask & ~vis]
            cover = [(int((hidden == b).sum()), b) for b in self._live]
            if not cover or max(cover)[0] == 0:
                break
            b = max(cover)[1]
            self.scene.remove(b)
            self._live.remove(b)
        rgb = np.where((res.seg < 0)[..., None], bg, res.rgb)
        noisy = apply_sensor_noise(res.depth, np.random.default_rng(noise_seed), self.noise, fx=self.K[0, 0],
                                   rgb=rgb, K=self.K)
        rgb = camera_effects(rgb, np.random.default_rng(photo_seed), self.cfg.photometric_strength)
        return Sample(int(index), rgb, res.depth, noisy, vis, mask, R, t, self.K.copy(), self.obj.obj_id)


def random_rotation_z(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def cache_key(obj: MeshObject, seed: int, width: int, height: int, K: np.ndarray,
              config: SceneConfig, noise: SensorNoise) -> str:
    """Folder name for cached samples: everything that changes a sample is hashed."""
    blob = json.dumps({"v": CACHE_VERSION, "obj": obj.key, "seed": seed, "w": width, "h": height,
                       "K": np.round(np.asarray(K, float), 9).tolist(), "cfg": asdict(config),
                       "noise": noise.to_dict(), "sensor": type(noise).__name__}, sort_keys=True, default=str)
    return f"{obj.name}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"


def iter_training_samples(obj: MeshObject, n: int, seed: int, width: int = 640, height: int = 480,
                          K: np.ndarray | None = None, clutter: bool = True, start: int = 0,
                          distance: tuple[float, float] = (0.35, 1.2), noise: SensorNoise = StereoNoise(),
                          config: SceneConfig | None = None, cache_dir: str | os.PathLike | None = None,
                          progress: bool = True) -> Iterator[Sample]:
    """Yield samples start .. start+n-1 of the stream (obj, seed, ...); see the module docstring.

    K: (3,3) for (width, height); default camera.default_K(width, height) (OAK-D-like).
    cache_dir: if given, samples are stored as <cache_dir>/<key>/<index:06d>.npz (no pickle)
    and read back on the next call with the same arguments.
    """
    from tqdm import tqdm

    K = default_K(width, height) if K is None else np.asarray(K, dtype=np.float64)
    cfg = config or SceneConfig(distance=tuple(distance), clutter=clutter)
    folder = None
    if cache_dir is not None:
        folder = Path(cache_dir) / cache_key(obj, seed, width, height, K, cfg, noise)
        folder.mkdir(parents=True, exist_ok=True)
    scene = None
    bar = tqdm(total=n, desc=f"render {obj.name}", unit="img", disable=not progress, file=sys.stderr)
    try:
        for i in range(start, start + n):
            path = folder / f"{i:06d}.npz" if folder is not None else None
            s = None
            if path is not None and path.exists():
                try:
                    s = Sample.load_npz(path)
                except Exception:  # truncated cache file: render again
                    s = None
            if s is None:
                if scene is None:
                    scene = TrainingScene(obj, width, height, K, seed, cfg, noise)
                s = scene.sample(i)
                if path is not None:
                    s.save_npz(path)
            bar.update(1)
            yield s
    finally:
        bar.close()
        if scene is not None:
            scene.close()


def _bench(argv: list[str]) -> int:
    import argparse
    import time

    from .objects import duck

    ap = argparse.ArgumentParser(description="training-sample render speed")
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--no-clutter", action="store_true")
    a = ap.parse_args(argv)
    it = iter_training_samples(duck(), a.n + 1, seed=0, width=a.width, height=a.height,
                               clutter=not a.no_clutter, progress=False)
    next(it)  # set-up (mesh loading) excluded
    t0 = time.perf_counter()
    for _ in it:
        pass
    dt = time.perf_counter() - t0
    print(f"{a.width}x{a.height} clutter={not a.no_clutter}: {a.n / dt:.1f} samples/s ({1000 * dt / a.n:.1f} ms each)")
    return 0


if __name__ == "__main__":
    sys.exit(_bench([x for x in sys.argv[1:] if x != "--bench"]))
