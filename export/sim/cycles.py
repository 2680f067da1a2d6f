"""Blender Cycles (bpy, CPU) renders of the world a pybullet `Renderer` holds: a second, physically
based renderer for cross-renderer tests (train on TinyRenderer, test on Cycles).

    pip install -e ".[pbr]"          # bpy 4.4 (Blender as a Python module, ~370 MB wheel)
    rcvpose-export render --preset sim_inputs --renderer cycles --out DIR

What is mirrored, body by body (`Renderer.visuals()`): the exact mesh given to pybullet with its
vertex normals and UVs, the texture times the rgba colour, and the model-to-world pose; the
table is a body like any other. Materials are Principled BSDF (base colour from the texture,
roughness and specular drawn per body from the seed); light is a sun with a soft shadow from the
scene's `Light` direction plus a uniform environment (ambient, glossy reflections); the film is
transparent so the caller composites the same background as TinyRenderer frames.

Camera: the same pinhole K, width and height. Blender's camera looks down its -z with y up,
OpenCV's down +z with y down, so the camera object's world matrix is
[R_cw^T diag(1,-1,-1) | -R_cw^T t_cw]. fx sets the lens on a horizontal sensor fit, fy != fx
becomes the pixel aspect, and the principal point the lens shift, with OpenCV's pixel centres
at integers (Blender's at +0.5): shift_x = ((W-1)/2 - cx)/W, shift_y = (fx/fy)(cy - (H-1)/2)/W.

Two Cycles renders per frame: the image (antialiased, `samples` paths per pixel, OpenImageDenoise)
and a 1-sample pass through the pixel centres (filter width 0.01 px) for depth (Z along the optical
axis, Cycles' Z pass for perspective cameras) and object index, so that both sample the same rays
as TinyRenderer. Determinism: with the same seed, settings, machine and bpy version, depth, body
ids and masks are always the same bytes, and so was the image in repeated runs on an otherwise
idle CPU; with other processes loading the CPU, up to ~0.5% of the image pixels (near object
contacts, up to 14 levels after the denoiser) differed between some runs, denoiser on or off.

Measured on 2 CPU cores (AMD EPYC), 640x480, sim_inputs scenes, default `CyclesSettings`:
see docs/training.md, "Cross-renderer test".

bpy is one process-wide Blender: keep one CyclesRenderer alive at a time (a new one resets it).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import cv2
import numpy as np

from .appearance import photometric
from .camera import srgb_to_linear
from .depth_noise import apply_stereo_noise
from .render import BodyVisual, Light, RenderResult

if TYPE_CHECKING:
    from .scenes import SceneFrame, TableScene


@dataclass(frozen=True)
class CyclesSettings:
    """Render settings. samples: paths per pixel of the image; max_bounces: light bounces (diffuse
    and glossy capped at 2); threads 0 = all cores; view_transform: Blender's ('Standard' = plain sRGB)."""

    samples: int = 8
    denoise: bool = True
    denoise_quality: str = "BALANCED"  # OIDN: HIGH, BALANCED or FAST
    max_bounces: int = 3
    threads: int = 0
    view_transform: str = "Standard"
    sun_strength: float = 3.5         # sun irradiance (W/m^2) at light.diffuse = 0.55
    environment: float = 0.55         # world strength per unit of light.ambient


@dataclass
class CyclesResult(RenderResult):
    """RenderResult (rgb (H,W,3) uint8, depth (H,W) float32 m, seg (H,W) int32 body or -1) plus
    alpha (H,W) float32 in [0,1]: film coverage (0 = background, soft at antialiased edges)."""

    alpha: np.ndarray | None = None


@contextlib.contextmanager
def _quiet(fds: tuple[int, ...] = (1,)) -> Iterator[None]:
    """Send Blender's C-level prints (render progress, 'Saved:' lines) on these descriptors to /dev/null."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(null, fd)
        yield
    finally:
        for fd, s in zip(fds, saved):
            os.dup2(s, fd)
            os.close(s)
        os.close(null)


def _bpy():
    if "bpy" not in sys.modules:
        try:
            # bpy's audio module, built against NumPy 1.x, prints an import error under NumPy 2 and
            # goes without audio; rendering is unaffected, so keep that off the terminal
            with _quiet((1, 2)):
                import bpy  # noqa: F401
        except ImportError as e:
            raise RuntimeError('the Cycles renderer needs Blender as a Python module: '
                               'pip install -e ".[pbr]"') from e
    return sys.modules["bpy"]


def _matrix(R: np.ndarray, t: np.ndarray):
    from mathutils import Matrix

    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return Matrix(T.tolist())


_CV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0])


def camera_to_world_blender(R_cw: np.ndarray, t_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender camera object pose (rotation (3,3), location (3,) m) from an OpenCV world-to-camera pose."""
    R_cw = np.asarray(R_cw, np.float64)
    return R_cw.T @ _CV_TO_BLENDER_CAM, -R_cw.T @ np.asarray(t_cw, np.float64)


class CyclesRenderer:
    """A Blender scene mirroring a pybullet Renderer's bodies; renders OpenCV cameras with Cycles on the CPU."""

    def __init__(self, width: int, height: int, K: np.ndarray, settings: CyclesSettings = CyclesSettings(),
                 seed: int = 0):
        bpy = _bpy()
        self.width, self.height = int(width), int(height)
        self.K = np.asarray(K, np.float64)
        if abs(self.K[0, 1]) > 1e-9:
            raise ValueError("Cycles camera: K with skew is not supported")
        self.settings, self.seed = settings, int(seed)
        self._tmp = Path(tempfile.mkdtemp(prefix="rcvpose_cycles_"))
        self._objects: dict[int, object] = {}    # body -> Blender object
        self._materials: dict[tuple, object] = {}
        with _quiet():
            bpy.ops.wm.read_factory_settings(use_empty=True)
        self.scene = sc = bpy.context.scene
        sc.render.engine = "CYCLES"
        c = sc.cycles
        c.device = "CPU"
        c.use_adaptive_sampling = False
        c.use_light_tree = False  # one sun and the world gain nothing from it, and its build varied run to run
        c.max_bounces = settings.max_bounces
        c.diffuse_bounces = min(2, settings.max_bounces)
        c.glossy_bounces = min(2, settings.max_bounces)
        c.transmission_bounces = c.volume_bounces = c.transparent_max_bounces = 0
        c.caustics_reflective = c.caustics_refractive = False
        c.denoiser = "OPENIMAGEDENOISE"
        c.denoising_use_gpu = False
        c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        c.denoising_prefilter = "FAST"
        c.denoising_quality = settings.denoise_quality
        r = sc.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = self.width, self.height, 100
        r.film_transparent = True
        r.use_persistent_data = True  # keep the BVH between frames: only the camera moves
        r.threads_mode = "FIXED"
        r.threads = settings.threads or os.cpu_count() or 1
        sc.view_settings.view_transform = settings.view_transform
        sc.view_settings.look = "None"
        sc.display_settings.display_device = "sRGB"
        vl = sc.view_layers[0]
        vl.use_pass_z = True
        vl.use_pass_object_index = True
        self._camera()
        self.world = bpy.data.worlds.new("environment")
        sc.world = self.world
        self.world.use_nodes = True
        self._key = bpy.data.objects.new("key", bpy.data.lights.new("key", "SUN"))
        sc.collection.objects.link(self._key)
        self._compositor()
        self.set_light(Light())

    # -- set-up --------------------------------------------------------------------
    def _camera(self) -> None:
        bpy = _bpy()
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        W, H = self.width, self.height
        cam = bpy.data.cameras.new("camera")
        cam.type = "PERSP"
        cam.sensor_fit = "HORIZONTAL"
        cam.sensor_width = 36.0
        cam.lens = fx * cam.sensor_width / W
        ycor = fx / fy  # Blender: fy = fx * pixel_aspect_x / pixel_aspect_y
        r = self.scene.render
        r.pixel_aspect_x, r.pixel_aspect_y = (1.0, ycor) if ycor >= 1.0 else (1.0 / ycor, 1.0)
        cam.shift_x = ((W - 1) / 2.0 - cx) / W
        cam.shift_y = ycor * (cy - (H - 1) / 2.0) / W
        cam.clip_start, cam.clip_end = 0.01, 100.0
        self._cam = bpy.data.objects.new("camera", cam)
        self.scene.collection.objects.link(self._cam)
        self.scene.camera = self._cam

    def _compositor(self) -> None:
        sc = self.scene
        sc.use_nodes = True
        tree = sc.node_tree
        for n in list(tree.nodes):
            tree.nodes.remove(n)
        rl = tree.nodes.new("CompositorNodeRLayers")
        comp = tree.nodes.new("CompositorNodeComposite")
        tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
        out = tree.nodes.new("CompositorNodeOutputFile")
        out.base_path = str(self._tmp)
        out.format.file_format = "OPEN_EXR"
        out.format.color_depth = "32"
        out.format.exr_codec = "NONE"
        out.file_slots.clear()
        for name, socket in (("rgb", "Image"), ("depth", "Depth"), ("index", "IndexOB")):
            out.file_slots.new(name)
            tree.links.new(rl.outputs[socket], out.inputs[name])
        s = out.file_slots["rgb"]
        s.use_node_format = False
        s.format.file_format = "PNG"  # 8-bit, through the view transform (display sRGB)
        s.format.color_mode = "RGBA"
        s.format.color_depth = "8"
        s.format.compression = 0

    def _material(self, texture: np.ndarray | None, rgba: tuple, key: int, table: bool):
        """Principled BSDF: base colour = texture x rgba (both sRGB-encoded, multiplied in linear light)."""
        bpy = _bpy()
        mkey = (id(texture) if texture is not None else None, tuple(rgba), key)
        if mkey in self._materials:
            return self._materials[mkey]
        rng = np.random.default_rng([self.seed, 0xC1C1E5, key])
        m = bpy.data.materials.new(f"m{len(self._materials)}")
        m.use_nodes = True
        nodes, links = m.node_tree.nodes, m.node_tree.links
        bsdf = nodes["Principled BSDF"]
        # a matte-ish table, glossier objects
        rough, spec = ((0.55, 0.95), (0.05, 0.35)) if table else ((0.2, 0.75), (0.25, 0.75))
        bsdf.inputs["Roughness"].default_value = float(rng.uniform(*rough))
        bsdf.inputs["Specular IOR Level"].default_value = float(rng.uniform(*spec))
        lin = [float(x) for x in srgb_to_linear(np.asarray(rgba[:3], np.float32))] + [1.0]
        if texture is None:
            bsdf.inputs["Base Color"].default_value = lin
        else:
            tex = nodes.new("ShaderNodeTexImage")
            tex.image = self._image(texture)
            tex.interpolation = "Closest"  # texels as TinyRenderer shows them (crisp when magnified)
            tex.extension = "REPEAT"
            if np.allclose(rgba[:3], 1.0):
                links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
            else:
                mix = nodes.new("ShaderNodeMix")
                mix.data_type, mix.blend_type = "RGBA", "MULTIPLY"
                mix.inputs["Factor"].default_value = 1.0
                links.new(tex.outputs["Color"], mix.inputs["A"])
                mix.inputs["B"].default_value = lin
                links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
        self._materials[mkey] = m
        return m

    def _image(self, texture: np.ndarray):
        """A packed sRGB Blender image of an (h,w,3) uint8 RGB texture (row 0 on top, as OBJ UVs expect)."""
        bpy = _bpy()
        h, w = texture.shape[:2]
        img = bpy.data.images.new(f"tex{len(bpy.data.images)}", w, h, alpha=False)
        px = np.ones((h, w, 4), np.float32)
        px[:, :, :3] = texture[::-1].astype(np.float32) / 255.0  # Blender stores the bottom row first
        img.pixels.foreach_set(px.ravel())
        img.pack()
        return img

    def _mesh(self, body: int, vis: BodyVisual):
        bpy = _bpy()
        v = np.asarray(vis.vertices, np.float32)
        f = np.asarray(vis.faces, np.int32)
        me = bpy.data.meshes.new(f"body{body}")
        me.vertices.add(len(v))
        me.vertices.foreach_set("co", v.ravel())
        me.loops.add(f.size)
        me.loops.foreach_set("vertex_index", f.ravel())
        me.polygons.add(len(f))
        me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
        if vis.uv is not None:
            uv = me.uv_layers.new(name="UVMap")
            uv.data.foreach_set("uv", np.asarray(vis.uv, np.float32)[f.ravel()].ravel())
        me.update(calc_edges=True)
        me.validate(clean_customdata=False)
        me.shade_smooth()
        # the same vertex normals as pybullet's
        me.normals_split_custom_set_from_vertices(np.asarray(vis.normals, np.float32).tolist())
        return me

    # -- world ---------------------------------------------------------------------
    def sync(self, visuals: dict[int, BodyVisual], table: int | None = None) -> None:
        """Mirror the bodies (Renderer.visuals()): new ones are built once, poses and looks refreshed.
        table: the body id of the table (gets a rougher material)."""
        bpy = _bpy()
        for body in [b for b in self._objects if b not in visuals]:
            bpy.data.objects.remove(self._objects.pop(body))
        for body, vis in visuals.items():
            ob = self._objects.get(body)
            if ob is None:
                ob = bpy.data.objects.new(f"body{body}", self._mesh(body, vis))
                ob.pass_index = body + 1  # 0 is the background in the index pass
                self.scene.collection.objects.link(ob)
                self._objects[body] = ob
            mat = self._material(vis.texture, vis.rgba, body, body == table)
            if not ob.data.materials:
                ob.data.materials.append(mat)
            elif ob.data.materials[0] != mat:
                ob.data.materials[0] = mat
            ob.matrix_world = _matrix(vis.R, vis.t)

    def set_light(self, light: Light) -> None:
        """Key: a sun from light.direction (world, towards the light), coloured light.color, its
        strength following light.diffuse and its angular size (shadow softness) drawn from the seed.
        Fill: a uniform environment of strength following light.ambient (also seen in reflections)."""
        from mathutils import Vector

        rng = np.random.default_rng([self.seed, 0x116B7])
        d = np.asarray(light.direction, np.float64)
        d /= np.linalg.norm(d)
        self._key.rotation_euler = Vector((-d).tolist()).to_track_quat("-Z", "Y").to_euler()
        k = self._key.data
        k.angle = float(np.deg2rad(rng.uniform(3.0, 20.0)))
        k.color = tuple(float(x) for x in light.color)
        k.energy = self.settings.sun_strength * light.diffuse / 0.55
        bg = self.world.node_tree.nodes["Background"]
        tint = 0.5 * (1.0 + np.asarray(light.color))
        bg.inputs["Color"].default_value = [float(x) for x in tint] + [1.0]
        bg.inputs["Strength"].default_value = float(self.settings.environment * light.ambient)

    # -- rendering -----------------------------------------------------------------
    def _read_exr(self, path: Path) -> np.ndarray:
        """First channel (H,W) float32 of an EXR, row 0 on top."""
        bpy = _bpy()
        img = bpy.data.images.load(str(path), check_existing=False)
        try:
            px = np.empty(self.width * self.height * img.channels, np.float32)
            img.pixels.foreach_get(px)
        finally:
            bpy.data.images.remove(img)
        return px.reshape(self.height, self.width, -1)[::-1, :, 0].copy()

    def _render_files(self) -> dict[str, Path]:
        bpy = _bpy()
        for p in self._tmp.iterdir():
            p.unlink()
        with _quiet():
            bpy.ops.render.render(write_still=False)
        n = self.scene.frame_current  # the file output node appends the frame number
        kinds = (("rgb", "png"), ("depth", "exr"), ("index", "exr"))
        return {k: self._tmp / f"{k}{n:04d}.{ext}" for k, ext in kinds}

    def render(self, R_cw: np.ndarray, t_cw: np.ndarray, frame_seed: int = 0) -> CyclesResult:
        """Render from the OpenCV world-to-camera pose. rgb: the antialiased, denoised image; depth and
        seg through the pixel centres (depth 0 and seg -1 where no body is hit)."""
        R, C = camera_to_world_blender(R_cw, t_cw)
        self._cam.matrix_world = _matrix(R, C)
        c, s = self.scene.cycles, self.settings
        c.seed = int(np.random.default_rng([self.seed, int(frame_seed)]).integers(0, 2**31 - 1))
        # image
        c.samples, c.use_denoising, c.filter_width = int(s.samples), bool(s.denoise), 1.5
        c.max_bounces = s.max_bounces
        f = self._render_files()
        rgba = cv2.imread(str(f["rgb"]), cv2.IMREAD_UNCHANGED)
        rgb = np.ascontiguousarray(rgba[:, :, 2::-1])
        alpha = rgba[:, :, 3].astype(np.float32) / 255.0
        # depth + object index, one sample through each pixel centre
        c.samples, c.use_denoising, c.filter_width, c.max_bounces = 1, False, 0.01, 0
        f = self._render_files()
        depth = self._read_exr(f["depth"])
        index = np.rint(self._read_exr(f["index"])).astype(np.int32)
        seg = np.where(index > 0, index - 1, -1).astype(np.int32)
        depth = np.where(seg >= 0, depth, 0.0).astype(np.float32)
        return CyclesResult(rgb, depth, seg, alpha)

    def close(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> "CyclesRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def table_frames(scene: "TableScene", n: int, seed: int,
                 settings: CyclesSettings = CyclesSettings()) -> Iterator["SceneFrame"]:
    """The frames of a TableScene (scenes.py) with image, depth and visible mask from Cycles.

    Camera poses, the target's GT pose and its full mask come from the scene's own (TinyRenderer)
    frames, so the same seed gives the same poses with either renderer; the Cycles image gets the
    same background and photometric variation, its depth the same stereo noise model, drawn from
    a generator of their own (seed, 0xC7C1E5). Yields scenes.SceneFrame."""
    from .scenes import SceneFrame

    rng = np.random.default_rng([int(seed), 0xC7C1E5])
    cy = CyclesRenderer(scene.W, scene.H, scene.K, settings, seed)
    try:
        cy.sync(scene.r.visuals(), table=scene.table)
        cy.set_light(scene.light)
        for i, f in enumerate(scene.frames(n)):
            res = cy.render(f.R_cw, f.t_cw, frame_seed=i)
            a = res.alpha[..., None]
            rgb = np.clip(res.rgb * a + scene.background * (1.0 - a) + 0.5, 0, 255).astype(np.uint8)
            rgb = photometric(rgb, rng, scene.cfg.photometric_strength, scene.cfg.sensor_noise)
            vis = (res.seg == scene.body) & f.mask
            noisy = apply_stereo_noise(res.depth, rng, scene.noise, fx=scene.K[0, 0])
            yield SceneFrame(rgb, noisy, res.depth, f.mask, vis, f.R, f.t, f.K, f.R_cw, f.t_cw)
    finally:
        cy.close()
