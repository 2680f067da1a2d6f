"""Multi-object scenes: several object types, several copies of some, dropped together on a table.

The scene for the many-objects issue: every instance is an annotated object
(BOP scene_gt.json lists each), the copies are dropped against each other so
they touch, the types next to each other so that they occlude one another
from most views. Physics (pybullet) settles them; the camera orbits their
common centre. One seeded generator draws everything, as in TableScene.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np
import pybullet as pb

from .appearance import photometric, procedural_texture, random_light
from .camera import look_at, project
from .depth_noise import SensorNoise, StereoNoise, apply_sensor_noise
from .objects import MeshObject
from .render import Renderer
from .scenes import _rot_z, _upright, add_table
from .training import _planar_uv

_PARK = np.array([0.0, 0.0, -100.0])


@dataclass(frozen=True)
class BinSceneConfig:
    """Where the objects land and where the camera may be."""

    spacing: float = 0.7                          # copies dropped this many widths apart: they land against each other
    ring: float = 0.55                            # other types at this x their summed radii from the copies
    distance: tuple[float, float] = (0.40, 0.75)  # camera to the scene centre (m)
    elevation_deg: tuple[float, float] = (30.0, 70.0)
    roll_deg: float = 10.0
    min_visib_px: int = 150                       # every instance at least this visible
    margin_px: int = 4
    photometric_strength: float = 0.4
    settle_steps: int = 720
    table_size: float = 3.0


@dataclass
class Instance:
    """One annotated object of a frame: R, t model-to-camera (m), full and visible masks."""

    obj: MeshObject
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray

    @property
    def visib_fract(self) -> float:
        n = int(self.mask.sum())
        return float(self.mask_visib.sum()) / n if n else 0.0


@dataclass
class BinFrame:
    rgb: np.ndarray
    depth_noisy: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    instances: list[Instance]


def _looks(obj: MeshObject, rng: np.random.Generator) -> tuple[MeshObject, np.ndarray | None, tuple]:
    """An object's texture and colour: its own texture if it has one, else a procedural one (on a copy
    with planar UVs, so that the next scene of the same objects draws its own)."""
    if obj.uv is not None or getattr(obj, "render_mesh", None) is not None:
        return obj, None, (1.0, 1.0, 1.0, 1.0)
    looks = copy.copy(obj)
    looks.render_mesh = (obj.vertices, obj.faces, _planar_uv(obj.vertices), None)
    return looks, procedural_texture(rng, 128), (1.0, 1.0, 1.0, 1.0)


class BinScene:
    """Objects (type, copies) settled on a table, rendered from orbiting cameras."""

    def __init__(self, objects: list[tuple[MeshObject, int]], width: int, height: int, K: np.ndarray, seed: int,
                 config: BinSceneConfig = BinSceneConfig(), noise: SensorNoise = StereoNoise()):
        self.W, self.H, self.K = int(width), int(height), np.asarray(K, np.float64)
        self.cfg, self.noise = config, noise
        self.rng = rng = np.random.default_rng(seed)
        self.r = Renderer(self.W, self.H, self.K)
        self.solo = Renderer(self.W, self.H, self.K)
        self.background = cv2.resize(procedural_texture(rng, 256), (self.W, self.H))
        add_table(self.r, rng, config.table_size)
        self.bodies: list[tuple[MeshObject, int]] = []
        self._looks: list[tuple[np.ndarray | None, tuple]] = []
        (first, copies), others = objects[0], objects[1:]
        look = {}
        for obj, _ in objects:
            look[id(obj)] = _looks(obj, rng)
        # the copies in a row along x, each against the next: touching once settled
        width = max(float(np.ptp(first.vertices[:, 0])), float(np.ptp(first.vertices[:, 1])))
        for i in range(copies):
            self._drop(first, look[id(first)], np.array([(i - (copies - 1) / 2) * width * config.spacing, 0.0]),
                       0.01 + 0.03 * i)
        # the other types around the row, close enough to hide parts of it
        for j, (obj, n) in enumerate(others):
            for i in range(n):
                ang = np.pi / 2 + np.pi * (j + 0.5) / max(len(others), 1) + rng.uniform(-0.3, 0.3)
                rad = config.ring * (first.radius * copies + obj.radius) + 0.02 * i
                self._drop(obj, look[id(obj)], rad * np.array([np.cos(ang), np.sin(ang)]), 0.02 + 0.04 * (i + j))
        self.r.step(config.settle_steps)
        self.poses = [self.r.get_pose(b) for _, b in self.bodies]  # model -> world
        self.solo_bodies = [self.solo.add(obj, *_park(), rgba=rgba, texture=tex)
                            for (obj, _), (tex, rgba) in zip(self.bodies, self._looks)]
        pts = np.concatenate([o.vertices.astype(np.float64) @ R.T + t
                              for (o, _), (R, t) in zip(self.bodies, self.poses)])
        self.center_w = 0.5 * (pts.max(0) + pts.min(0))
        self.light = random_light(rng)

    def _drop(self, obj: MeshObject, looks, xy: np.ndarray, lift: float) -> None:
        obj, tex, rgba = looks
        R0 = _rot_z(self.rng.uniform(0, 2 * np.pi)) @ _upright(obj)
        lowest = (obj.vertices.astype(np.float64) @ R0.T)[:, 2].min()
        b = self.r.add(obj, R0, [float(xy[0]), float(xy[1]), lift - lowest], rgba=rgba, texture=tex, mass=0.1)
        if tex is not None:
            self.r.set_appearance(b, rgba=rgba, texture=tex)
        pb.changeDynamics(b, -1, lateralFriction=0.8, rollingFriction=0.001, physicsClientId=self.r.cid)
        self.bodies.append((obj, b))
        self._looks.append((tex, rgba))

    def close(self) -> None:
        self.r.close()
        self.solo.close()

    def _camera(self) -> tuple[np.ndarray, np.ndarray]:
        c, rng = self.cfg, self.rng
        az = rng.uniform(0, 2 * np.pi)
        el = np.deg2rad(rng.uniform(*c.elevation_deg))
        eye = self.center_w + rng.uniform(*c.distance) * np.array([np.cos(el) * np.cos(az),
                                                                    np.cos(el) * np.sin(az), np.sin(el)])
        R_cw, _ = look_at(eye, self.center_w, up=(0.0, 0.0, 1.0))
        roll = np.deg2rad(rng.uniform(-c.roll_deg, c.roll_deg))
        cr, sr = np.cos(roll), np.sin(roll)
        R_cw = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]]) @ R_cw
        return R_cw, -R_cw @ eye

    def _in_view(self, R_cw: np.ndarray, t_cw: np.ndarray) -> bool:
        m = self.cfg.margin_px
        for (obj, _), (R, t) in zip(self.bodies, self.poses):
            uv = project(obj.vertices.astype(np.float64) @ (R_cw @ R).T + R_cw @ t + t_cw, self.K)
            if not ((uv[:, 0] >= m).all() and (uv[:, 0] <= self.W - 1 - m).all()
                    and (uv[:, 1] >= m).all() and (uv[:, 1] <= self.H - 1 - m).all()):
                return False
        return True

    def _silhouette(self, k: int, R_cw, t_cw) -> np.ndarray:
        """Full mask of instance k: the solo renderer with only that instance in place."""
        obj, _ = self.bodies[k]
        R, t = self.poses[k]
        self.solo.set_pose(self.solo_bodies[k], R, t)
        try:
            mask, _ = self.solo.silhouette(self.solo_bodies[k], R_cw, t_cw, obj.vertices.astype(np.float64) @ R.T + t)
        finally:
            self.solo.set_pose(self.solo_bodies[k], *_park())
        return mask

    def frames(self, n: int, max_tries: int = 300) -> Iterator[BinFrame]:
        """n accepted frames: every instance fully in view and at least min_visib_px visible."""
        for _ in range(n):
            for _try in range(max_tries):
                R_cw, t_cw = self._camera()
                if not self._in_view(R_cw, t_cw):
                    continue
                res = self.r.render(R_cw, t_cw, self.light)
                insts = []
                for k, ((obj, b), (R, t)) in enumerate(zip(self.bodies, self.poses)):
                    mask = self._silhouette(k, R_cw, t_cw)
                    insts.append(Instance(obj, R_cw @ R, R_cw @ t + t_cw, mask, (res.seg == b) & mask))
                if all(int(i.mask_visib.sum()) >= self.cfg.min_visib_px for i in insts):
                    break
            else:
                raise RuntimeError(f"no camera pose shows every instance in {max_tries} tries")
            rgb = np.where((res.seg < 0)[..., None], self.background, res.rgb)
            rgb = photometric(rgb, self.rng, self.cfg.photometric_strength, False)
            noisy = apply_sensor_noise(res.depth, self.rng, self.noise, fx=self.K[0, 0], rgb=rgb, K=self.K)
            yield BinFrame(rgb, noisy, res.depth, self.K.copy(), insts)


def _park() -> tuple[np.ndarray, np.ndarray]:
    return np.eye(3), _PARK.copy()


def write_bin_scene(out, scene_id: int, objects: list[tuple[MeshObject, int]], frames: int, seed: int,
                    K: np.ndarray, width: int = 640, height: int = 480, config: BinSceneConfig = BinSceneConfig(),
                    progress: bool = True):
    """Render a BinScene into out/<scene_id:06d>/ (BOP: one scene_gt entry and one mask per instance)."""
    import sys
    from pathlib import Path

    from tqdm import tqdm

    from edge.sources.bop_scene import GroundTruth, SceneWriter

    from .depth_noise import to_uint16_mm

    scene_dir = Path(out) / f"{scene_id:06d}"
    scene = BinScene(objects, width, height, K, seed, config)
    try:
        with SceneWriter(scene_dir, scene_id) as w:
            for im_id, f in enumerate(tqdm(scene.frames(frames), total=frames, desc=f"scene {scene_id:06d}",
                                           disable=not progress, file=sys.stderr)):
                w.add(im_id, f.rgb, to_uint16_mm(f.depth_noisy), f.K, 1.0,
                      gt=[GroundTruth(i.obj.obj_id, i.R, i.t) for i in f.instances],
                      masks=[i.mask for i in f.instances], masks_visib=[i.mask_visib for i in f.instances])
    finally:
        scene.close()
    return scene_dir


MAX_HEAP_TRIES = 8  # heaps drawn for one training heap before giving up
FRAMES_PER_HEAP = 20  # camera views of one training heap
# Training heaps: wider camera ranges than the recorded scene's, fewer visible pixels required.
TRAINING_BINS = BinSceneConfig(distance=(0.35, 1.0), elevation_deg=(25.0, 80.0), min_visib_px=60)


@dataclass
class BinSample:
    """One training frame of a heap (export.dataset.write_cache): rgb (H,W,3) uint8, depth / depth_noisy (H,W)
    float32 m, K (3,3), and its instances as (channel, R (3,3), t (3,) model-to-camera m, mask_visib (H,W) bool),
    channel: the object's index in the objects given to bin_training_frames."""

    rgb: np.ndarray
    depth: np.ndarray
    depth_noisy: np.ndarray
    K: np.ndarray
    instances: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]


def heap_composition(n_objects: int, rng: np.random.Generator, max_copies: int = 3,
                     max_others: int = 6) -> list[tuple[int, int]]:
    """(object index, copies) of one training heap: a random type first, as a row of 1..max_copies touching
    copies, then up to max_others other types in random order with 1 or 2 copies each (BinScene's layout;
    at most 15 instances)."""
    order = rng.permutation(n_objects)
    out = [(int(order[0]), int(rng.integers(1, max_copies + 1)))]
    return out + [(int(k), int(rng.integers(1, 3))) for k in order[1:1 + max_others]]


def _heap_frames(objects: list[MeshObject], seed: int, s: int, count: int, width: int, height: int,
                 K: np.ndarray, config: BinSceneConfig, noise: SensorNoise) -> Iterator[BinSample]:
    """The count frames of training heap s: when no camera shows a heap whole, the rest come from the
    next heap drawn for s (try 1, 2, ...), so every heap has its count frames."""
    channel = {o.obj_id: k for k, o in enumerate(objects)}
    done, attempt = 0, 0
    while done < count:
        if attempt == MAX_HEAP_TRIES:
            raise ValueError(f"heap {s}: no camera showed {MAX_HEAP_TRIES} heaps of "
                               f"{', '.join(o.name for o in objects)} whole with {config.min_visib_px} px of each "
                               f"at {config.distance[0]}-{config.distance[1]} m (objects too small or too large?)")
        rng = np.random.default_rng([seed, s, attempt])
        comp = heap_composition(len(objects), rng)
        scene = BinScene([(objects[k], c) for k, c in comp], width, height, K, int(rng.integers(2**62)),
                         config, noise)
        try:
            frames = scene.frames(count - done, max_tries=60)
            while done < count:
                try:
                    f = next(frames)
                except RuntimeError:
                    break
                done += 1
                yield BinSample(f.rgb, f.depth, f.depth_noisy, f.K,
                                [(channel[i.obj.obj_id], i.R, i.t, i.mask_visib) for i in f.instances])
        finally:
            scene.close()
        attempt += 1


def bin_training_frames(objects: list[MeshObject], seed: int, start: int, n: int, width: int, height: int,
                        K: np.ndarray, frames_per_scene: int = FRAMES_PER_HEAP, config: BinSceneConfig = TRAINING_BINS,
                        noise: SensorNoise = StereoNoise()) -> Iterator[BinSample]:
    """Frames start .. start+n-1 of a seeded stream of heaps of these objects (heap s: frames
    s*frames_per_scene ... of it, its composition heap_composition, drawn from (seed, s)): every object a
    target, the copies touching, the types hiding each other. A frame depends only on (seed, index) and
    the arguments."""
    index = start
    while index < start + n:
        s, first = divmod(index, frames_per_scene)
        for j, f in enumerate(_heap_frames(objects, seed, s, frames_per_scene, width, height, K, config, noise)):
            if j < first:
                continue
            yield f
            index += 1
            if index >= start + n:
                return
