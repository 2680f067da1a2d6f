"""pybullet (DIRECT, ER_TINY_RENDERER) scene renderer with pinhole-exact cameras.

One `Renderer` = one pybullet client holding bodies made from `MeshObject`s.
`render()` returns RGB, metric depth (Z along the optical axis, 0 = nothing)
and the per-pixel body id (-1 = background). The projection is built from K
(camera.gl_projection), verified to the pixel by tests/sim/test_camera.py.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from .camera import gl_projection, gl_view, linearize_depth, to_bullet
from .objects import MAX_RENDER_VERTICES, MeshObject, cluster_vertices, render_mesh


@dataclass(frozen=True)
class Light:
    """TinyRenderer lighting: direction (towards the light, world frame), colour, Phong coefficients."""

    direction: tuple[float, float, float] = (0.3, -0.5, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    distance: float = 2.0
    ambient: float = 0.5
    diffuse: float = 0.6
    specular: float = 0.1
    shadow: bool = False


@dataclass(frozen=True)
class BodyVisual:
    """What one body looks like, exactly as given to pybullet (for mirroring the world in another renderer).

    vertices (N,3) float32 m, model frame; faces (F,3) int32; uv (N,2) in [0,1] (v up) or None;
    normals (N,3) unit vertex normals; texture (h,w,3) uint8 RGB or None; rgba multiplies it
    (display space). R (3,3), t (3,) m: the model-to-world pose."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    normals: np.ndarray
    texture: np.ndarray | None
    rgba: tuple[float, float, float, float]
    R: np.ndarray
    t: np.ndarray


@dataclass
class RenderResult:
    rgb: np.ndarray    # (H,W,3) uint8 RGB
    depth: np.ndarray  # (H,W) float32 m, 0 where nothing
    seg: np.ndarray    # (H,W) int32 body id, -1 background


def quat_xyzw(R: np.ndarray) -> list[float]:
    return [float(x) for x in Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()]


def matrix_from_quat(q) -> np.ndarray:
    return Rotation.from_quat(q).as_matrix()


class Renderer:
    """Bodies in a pybullet DIRECT client; render from OpenCV cameras.

    Body poses are of the mesh (model) frame in the world: x_world = R x_model + t.
    Physics bodies keep their centre of mass at the hull centroid; set/get_pose
    convert so callers always see model-frame poses.
    """

    def __init__(self, width: int, height: int, K: np.ndarray, near: float = 0.05, far: float = 8.0):
        self.width, self.height = int(width), int(height)
        self.K = np.asarray(K, dtype=np.float64)
        self.near, self.far = float(near), float(far)
        self.cid = pb.connect(pb.DIRECT)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        self._tmp = tempfile.mkdtemp(prefix="rcvpose_render_")
        self._visual: dict[int, int] = {}      # id(obj) -> visual shape id
        self._collision: dict[int, int] = {}
        self._tex: dict[int, int] = {}         # id(texture array) -> texture id
        self._keep: list = []                  # keep objects alive while ids refer to them
        self._com: dict[int, np.ndarray] = {}  # body -> centre of mass in model frame
        # pybullet does not report a body's mesh or texture back, so keep them for visuals()
        self._geometry: dict[int, tuple] = {}  # visual shape id -> (v, f, uv, normals)
        self._body_visual: dict[int, list] = {}  # body -> [visual shape id, texture | None, rgba]
        self._P = to_bullet(gl_projection(self.K, self.width, self.height, self.near, self.far))

    # -- resources -------------------------------------------------------------------
    def texture(self, image: np.ndarray) -> int:
        """Texture id for an (h,w,3) uint8 RGB image (cached per array object)."""
        key = id(image)
        if key not in self._tex:
            path = os.path.join(self._tmp, f"tex{len(self._tex)}.png")
            cv2.imwrite(path, np.ascontiguousarray(image[:, :, ::-1]))
            self._tex[key] = pb.loadTexture(path, physicsClientId=self.cid)
            self._keep.append(image)
        return self._tex[key]

    def _visual_shape(self, obj: MeshObject) -> int:
        key = id(obj)
        if key not in self._visual:
            v, f, uv, _ = render_mesh(obj)
            import trimesh

            if len(v) > MAX_RENDER_VERTICES:
                if uv is not None:
                    raise ValueError(f"mesh {obj.name}: {len(v)} UV vertices; pybullet renders at most "
                                     f"{MAX_RENDER_VERTICES}: decimate it first")
                voxel = float(np.ptp(v, axis=0).max()) / 1000.0
                while len(v) > MAX_RENDER_VERTICES:  # render geometry only; the model stays as loaded
                    v, f = cluster_vertices(v, f, voxel)
                    voxel *= 1.25

            normals = trimesh.Trimesh(v, f, process=False).vertex_normals
            kw = {}
            if uv is not None:
                kw["uvs"] = uv.astype(np.float64).tolist()
            try:
                vs = pb.createVisualShape(pb.GEOM_MESH, vertices=v.astype(np.float64).tolist(),
                                          indices=f.astype(np.int32).ravel().tolist(),
                                          normals=normals.tolist(), meshScale=[1, 1, 1],
                                          physicsClientId=self.cid, **kw)
            except Exception as e:
                raise RuntimeError(f"pybullet refused mesh {obj.name} ({len(v)} vertices): {e}") from e
            if vs < 0:
                raise RuntimeError(f"pybullet refused mesh {obj.name} ({len(v)} vertices)")
            self._visual[key] = vs
            self._geometry[vs] = (v, f, uv, np.asarray(normals, np.float32))
            self._keep.append(obj)
        return self._visual[key]

    def _collision_shape(self, obj: MeshObject) -> tuple[int, np.ndarray]:
        key = id(obj)
        if key not in self._collision:
            pts = obj.vertices.astype(np.float64)
            hull = pts[ConvexHull(pts).vertices]
            cs = pb.createCollisionShape(pb.GEOM_MESH, vertices=hull.tolist(), physicsClientId=self.cid)
            self._collision[key] = (cs, hull.mean(axis=0))
        return self._collision[key]

    # -- bodies ----------------------------------------------------------------------
    def add(self, obj: MeshObject, R=np.eye(3), t=(0, 0, 0), rgba=None, texture: np.ndarray | None = None,
            mass: float = 0.0) -> int:
        """Add a body; mass > 0 makes it dynamic (convex-hull collision shape). Returns the body id."""
        vs = self._visual_shape(obj)
        cs, com = (-1, np.zeros(3))
        if mass > 0:
            cs, com = self._collision_shape(obj)
        body = pb.createMultiBody(baseMass=float(mass), baseCollisionShapeIndex=cs, baseVisualShapeIndex=vs,
                                  baseInertialFramePosition=com.tolist(), physicsClientId=self.cid)
        self._com[body] = com
        self.set_pose(body, R, t)
        tex = texture if texture is not None else render_mesh(obj)[3]
        if tex is not None:
            pb.changeVisualShape(body, -1, textureUniqueId=self.texture(tex), rgbaColor=[1, 1, 1, 1],
                                 physicsClientId=self.cid)
            self._body_visual[body] = [vs, tex, (1.0, 1.0, 1.0, 1.0)]
        else:
            pb.changeVisualShape(body, -1, rgbaColor=list(rgba or obj.rgba), physicsClientId=self.cid)
            self._body_visual[body] = [vs, None, tuple(rgba or obj.rgba)]
        return body

    def register(self, body: int, visual_shape: int, texture: np.ndarray | None = None,
                 rgba=(1.0, 1.0, 1.0, 1.0)) -> None:
        """Record the look of a body made with pybullet directly (from _visual_shape), for visuals()."""
        self._body_visual[body] = [visual_shape, texture, tuple(rgba)]

    def set_appearance(self, body: int, rgba=None, texture: np.ndarray | None = None) -> None:
        if texture is not None:
            pb.changeVisualShape(body, -1, textureUniqueId=self.texture(texture),
                                 rgbaColor=list(rgba or (1, 1, 1, 1)), physicsClientId=self.cid)
            if body in self._body_visual:
                self._body_visual[body][1:] = [texture, tuple(rgba or (1, 1, 1, 1))]
        elif rgba is not None:
            pb.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=self.cid)
            if body in self._body_visual:
                self._body_visual[body][2] = tuple(rgba)

    def visuals(self) -> dict[int, BodyVisual]:
        """Every body added or registered: its mesh, texture, colour and current pose."""
        out = {}
        for body, (vs, tex, rgba) in self._body_visual.items():
            v, f, uv, n = self._geometry[vs]
            R, t = self.get_pose(body)
            out[body] = BodyVisual(v, f, uv, n, tex, rgba, R, t)
        return out

    def set_pose(self, body: int, R, t) -> None:
        R = np.asarray(R, dtype=np.float64)
        com_w = R @ self._com.get(body, np.zeros(3)) + np.asarray(t, dtype=np.float64)
        pb.resetBasePositionAndOrientation(body, com_w.tolist(), quat_xyzw(R), physicsClientId=self.cid)

    def get_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        pos, q = pb.getBasePositionAndOrientation(body, physicsClientId=self.cid)
        R = matrix_from_quat(q)
        return R, np.asarray(pos) - R @ self._com.get(body, np.zeros(3))

    def remove(self, body: int) -> None:
        pb.removeBody(body, physicsClientId=self.cid)
        self._com.pop(body, None)
        self._body_visual.pop(body, None)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.cid)

    # -- rendering -------------------------------------------------------------------
    def render(self, R_cw: np.ndarray, t_cw: np.ndarray, light: Light = Light(),
               window: tuple[int, int, int, int] | None = None) -> RenderResult:
        """Render from the OpenCV world-to-camera pose (R_cw, t_cw).

        window (u0, v0, w, h): render only that part of the image (pixel-exact crop:
        the principal point shifts by (u0, v0)), e.g. for a silhouette.
        """
        V = to_bullet(gl_view(np.asarray(R_cw, float), np.asarray(t_cw, float)))
        W, H, P = self.width, self.height, self._P
        if window is not None:
            u0, v0, W, H = (int(x) for x in window)
            Kw = self.K.copy()
            Kw[0, 2] -= u0
            Kw[1, 2] -= v0
            P = to_bullet(gl_projection(Kw, W, H, self.near, self.far))
        _, _, rgba, buf, seg = pb.getCameraImage(
            W, H, V, P, renderer=pb.ER_TINY_RENDERER,
            lightDirection=list(light.direction), lightColor=list(light.color),
            lightDistance=light.distance, lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse, lightSpecularCoeff=light.specular,
            shadow=int(light.shadow), physicsClientId=self.cid)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3].copy()
        depth = linearize_depth(np.asarray(buf, dtype=np.float64).reshape(H, W), self.near, self.far)
        seg = np.asarray(seg, dtype=np.int32).reshape(H, W)
        seg = np.where(seg < 0, -1, seg & ((1 << 24) - 1)).astype(np.int32)
        depth[seg < 0] = 0.0
        return RenderResult(rgb, depth, seg)

    def silhouette(self, body: int, R_cw: np.ndarray, t_cw: np.ndarray, points_world: np.ndarray,
                   pad: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Full-image (mask bool, depth float32) of one body, rendering only the window around the
        projection of its points (N,3 world). Other bodies in this renderer must not be in view."""
        pc = points_world @ np.asarray(R_cw).T + np.asarray(t_cw)
        mask = np.zeros((self.height, self.width), bool)
        depth = np.zeros((self.height, self.width), np.float32)
        pc = pc[pc[:, 2] > self.near]
        if len(pc) == 0:
            return mask, depth
        uv = pc[:, :2] / pc[:, 2:3] * np.diag(self.K)[:2] + self.K[:2, 2]
        u0, v0 = np.floor(uv.min(0)).astype(int) - pad
        u1, v1 = np.ceil(uv.max(0)).astype(int) + pad
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, self.width), min(v1, self.height)
        if u1 <= u0 or v1 <= v0:
            return mask, depth
        res = self.render(R_cw, t_cw, window=(u0, v0, u1 - u0, v1 - v0))
        m = res.seg == body
        mask[v0:v1, u0:u1] = m
        depth[v0:v1, u0:u1] = np.where(m, res.depth, 0.0)
        return mask, depth

    def close(self) -> None:
        if self.cid is not None:
            try:
                pb.disconnect(physicsClientId=self.cid)
            finally:
                self.cid = None
                shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
