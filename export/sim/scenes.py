"""Table-top scenes: objects dropped onto a table (pybullet physics), a camera orbiting them.

World frame: z up, table top at z = 0. A scene is built once (drop, settle),
then rendered from many camera poses on the view hemisphere; each frame gives
the target's GT pose, its full and visible masks and noisy + clean depth.
Everything is drawn from one seeded generator, so a scene is reproducible
bit for bit with the same pybullet/numpy/OpenCV versions.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import cv2
import numpy as np
import pybullet as pb

from .appearance import photometric, procedural_texture, random_light
from .camera import look_at, project
from .depth_noise import StereoNoise, apply_stereo_noise
from .objects import MeshObject, distractor_catalogue, load_distractor
from .render import Renderer
from .training import _planar_uv, _quad, distractor_weights, random_rotation


@dataclass(frozen=True)
class TableSceneConfig:
    """What goes on the table and where the camera may be."""

    n_distractors: int = 0                       # YCB / pybullet_data objects dropped near the target
    distractor_ring: tuple[float, float] = (0.06, 0.22)  # their distance from the target (m)
    distance: tuple[float, float] = (0.40, 1.10)  # camera to target centre (m)
    elevation_deg: tuple[float, float] = (20.0, 75.0)
    look_jitter: float = 0.04                     # look-at point offset from the target (m)
    roll_deg: float = 10.0
    visib_range: tuple[float, float] = (0.0, 1.0)  # accept frames with visib_fract in this range
    min_visib_px: int = 200
    margin_px: int = 4                            # target fully inside the image by this much
    photometric_strength: float = 0.4
    sensor_noise: bool = False                    # pixel noise makes PNGs ~3x larger
    settle_steps: int = 720                       # 3 s at 240 Hz
    table_size: float = 3.0
    # this share of the distractors drawn from the n_lookalikes catalogue meshes nearest the target in
    # shape (training.distractor_weights); 0: all alike, as the test scenes and sim_inputs are drawn
    lookalike_share: float = 0.0
    n_lookalikes: int = 8


@dataclass
class SceneFrame:
    """One rendered frame: rgb (H,W,3) uint8, depth_noisy / depth (H,W) float32 m,
    mask / mask_visib (H,W) bool of the target, R, t model-to-camera (m), K."""

    rgb: np.ndarray
    depth_noisy: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    R_cw: np.ndarray = field(repr=False, default=None)
    t_cw: np.ndarray = field(repr=False, default=None)

    @property
    def visib_fract(self) -> float:
        n = int(self.mask.sum())
        return float(self.mask_visib.sum()) / n if n else 0.0


def _upright(obj: MeshObject) -> np.ndarray:
    """Rotation that stands the object on its flattest side: smallest bbox extent -> world z.

    The duck (y up in its file) is special-cased: its up axis is +y."""
    if obj.name == "duck":
        return np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # model y -> world z
    k = int(np.argmin(obj.bbox_size))
    R = np.eye(3)[[(k + 1) % 3, (k + 2) % 3, k]]
    return R if np.linalg.det(R) > 0 else -R


def add_table(r: Renderer, rng: np.random.Generator, size: float) -> int:
    """A static table in r: z = 0 plane collision, a textured quad of side size (m); returns its body."""
    tex = procedural_texture(rng, 512, pattern=str(rng.choice(["wood", "noise", "checker", "grid"])))
    plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=r.cid)
    vs = r._visual_shape(_quad(size))
    body = pb.createMultiBody(0, plane, vs, physicsClientId=r.cid)
    pb.changeVisualShape(body, -1, textureUniqueId=r.texture(tex), physicsClientId=r.cid)
    r.register(body, vs, texture=tex)
    pb.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=r.cid)
    return body


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class NoCameraPose(RuntimeError):
    """No camera pose of a scene's layout shows its target as the config asks (TableScene.frames)."""


class TableScene:
    """A settled table-top scene around a target object, rendered from orbiting cameras."""

    def __init__(self, obj: MeshObject, width: int, height: int, K: np.ndarray, seed: int | list[int],
                 config: TableSceneConfig = TableSceneConfig(), noise: StereoNoise = StereoNoise()):
        self.obj, self.W, self.H = obj, int(width), int(height)
        self.K = np.asarray(K, dtype=np.float64)
        self.cfg, self.noise = config, noise
        self.rng = np.random.default_rng(seed)
        rng = self.rng
        self.r = Renderer(self.W, self.H, self.K)
        self.solo = Renderer(self.W, self.H, self.K)
        self.background = cv2.resize(procedural_texture(rng, 256), (self.W, self.H))
        self.table = add_table(self.r, rng, config.table_size)
        cid = self.r.cid
        # target, upright with a random yaw, dropped from just above the table
        R0 = _rot_z(rng.uniform(0, 2 * np.pi)) @ _upright(obj)
        lowest = (obj.vertices.astype(np.float64) @ R0.T)[:, 2].min()
        self.body = self.r.add(obj, R0, [0.0, 0.0, 0.01 - lowest], mass=0.1)
        pb.changeDynamics(self.body, -1, lateralFriction=0.8, rollingFriction=0.001, physicsClientId=cid)
        self.distractors = []  # bodies
        self.distractor_names: list[str] = []
        if config.n_distractors:
            cat = distractor_catalogue(obj)  # no unlabelled copy of the target
            meshes = [load_distractor(*c) for c in cat] if config.lookalike_share > 0 else None
            p = None if meshes is None else distractor_weights(obj, meshes, config.lookalike_share,
                                                               config.n_lookalikes)
            pick = rng.choice(len(cat), size=config.n_distractors, replace=False, p=p)
            for j, idx in enumerate(pick.tolist()):
                d = load_distractor(*cat[idx]) if meshes is None else meshes[idx]
                if d.uv is None and getattr(d, "render_mesh", None) is None:
                    d.render_mesh = (d.vertices, d.faces, _planar_uv(d.vertices), None)
                ang = 2 * np.pi * j / config.n_distractors + rng.uniform(-0.4, 0.4)
                rad = rng.uniform(*config.distractor_ring) + d.radius * 0.5
                R = random_rotation(rng)
                rv = d.vertices.astype(np.float64) @ R.T
                tpos = np.array([rad * np.cos(ang), rad * np.sin(ang), 0.0]) - R @ d.bbox_center
                tpos[2] = 0.02 + 0.06 * j - rv[:, 2].min()  # lowest point 2 cm up, staggered
                textured = rng.random() < 0.6
                tex = procedural_texture(rng, 128) if textured else np.full((4, 4, 3), 255, np.uint8)
                rgba = (1.0, 1.0, 1.0, 1.0) if textured else tuple(rng.uniform(0.15, 1.0, 3)) + (1.0,)
                b = self.r.add(d, R, tpos, rgba=rgba, texture=tex, mass=0.2)
                self.r.set_appearance(b, rgba=rgba, texture=tex)
                self.distractors.append(b)
                self.distractor_names.append(d.name)
        self.r.step(config.settle_steps)
        self.R_wm, self.t_wm = self.r.get_pose(self.body)  # model -> world
        self.solo_body = self.solo.add(obj, self.R_wm, self.t_wm)
        self.center_w = self.R_wm @ obj.bbox_center + self.t_wm
        self.light = random_light(rng)

    def close(self) -> None:
        self.r.close()
        self.solo.close()

    def _camera(self, rng) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        az = rng.uniform(0, 2 * np.pi)
        el = np.deg2rad(rng.uniform(*c.elevation_deg))
        dist = rng.uniform(*c.distance)
        eye = self.center_w + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = self.center_w + rng.uniform(-c.look_jitter, c.look_jitter, 3)
        R_cw, _ = look_at(eye, target, up=(0.0, 0.0, 1.0))
        roll = np.deg2rad(rng.uniform(-c.roll_deg, c.roll_deg))
        cr, sr = np.cos(roll), np.sin(roll)
        R_cw = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]]) @ R_cw
        return R_cw, -R_cw @ eye

    def _in_view(self, R: np.ndarray, t: np.ndarray) -> bool:
        uv = project(self.obj.vertices.astype(np.float64) @ R.T + t, self.K)
        m = self.cfg.margin_px
        return bool((uv[:, 0] >= m).all() and (uv[:, 0] <= self.W - 1 - m).all()
                    and (uv[:, 1] >= m).all() and (uv[:, 1] <= self.H - 1 - m).all())

    def frames(self, n: int, max_tries: int = 200) -> Iterator[SceneFrame]:
        """n accepted frames (target fully in view, visib_fract within the configured range)."""
        rng = self.rng
        for _ in range(n):
            for _try in range(max_tries):
                R_cw, t_cw = self._camera(rng)
                R = R_cw @ self.R_wm
                t = R_cw @ self.t_wm + t_cw
                if not self._in_view(R, t):
                    continue
                pts_w = self.obj.vertices.astype(np.float64) @ self.R_wm.T + self.t_wm
                mask, _ = self.solo.silhouette(self.solo_body, R_cw, t_cw, pts_w)
                light = self.light
                res = self.r.render(R_cw, t_cw, light)
                vis = (res.seg == self.body) & mask
                n_all = int(mask.sum())
                vf = vis.sum() / n_all if n_all else 0.0
                lo, hi = self.cfg.visib_range
                if n_all == 0 or vis.sum() < self.cfg.min_visib_px or not (lo <= vf <= hi):
                    continue
                break
            else:
                raise NoCameraPose(f"no acceptable camera pose in {max_tries} tries (visib range {self.cfg.visib_range})")
            rgb = np.where((res.seg < 0)[..., None], self.background, res.rgb)
            rgb = photometric(rgb, rng, self.cfg.photometric_strength, self.cfg.sensor_noise)
            noisy = apply_stereo_noise(res.depth, rng, self.noise, fx=self.K[0, 0])
            yield SceneFrame(rgb, noisy, res.depth, mask, vis, R, t, self.K.copy(), R_cw, t_cw)
