"""The Cycles renderer (export/sim/cycles.py) images the pybullet world with the same camera:
same silhouettes and depth as TinyRenderer, a different image. Needs the pbr extra (bpy)."""
import cv2
import numpy as np
import pytest

pytest.importorskip("bpy")

from export.sim.camera import look_at  # noqa: E402
from export.sim.cycles import CyclesRenderer, CyclesSettings  # noqa: E402
from export.sim.render import Light, Renderer  # noqa: E402
from export.sim.training import _quad  # noqa: E402

from .helpers import iou  # noqa: E402

W, H = 80, 60
# off-centre principal point and fx != fy: the lens shift and pixel aspect are exercised
K = np.array([[70.0, 0.0, 41.3], [0.0, 73.5, 28.2], [0.0, 0.0, 1.0]])
FAST = CyclesSettings(samples=2, denoise_quality="FAST")


@pytest.fixture(scope="module")
def world(duck_obj):
    """A duck standing on a textured plane, seen from above at an angle; both renderers' results."""
    rng = np.random.default_rng(0)
    floor_tex = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    with Renderer(W, H, K) as r:
        floor = r.add(_quad(0.6), t=(0.0, 0.0, -0.03), texture=floor_tex)
        duck = r.add(duck_obj, np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), (0.0, 0.0, 0.0))
        R_cw, t_cw = look_at(np.array([0.18, -0.22, 0.2]), np.array([0.0, 0.0, 0.0]))
        tiny = r.render(R_cw, t_cw, Light())
        with CyclesRenderer(W, H, K, FAST, seed=3) as cy:
            cy.sync(r.visuals(), table=floor)
            cy.set_light(Light())
            a = cy.render(R_cw, t_cw, frame_seed=0)
            b = cy.render(R_cw, t_cw, frame_seed=0)
    return dict(tiny=tiny, cycles=a, again=b, duck=duck, floor=floor)


def test_segmentation_matches_tinyrenderer(world):
    t, c = world["tiny"], world["cycles"]
    for body in (world["duck"], world["floor"]):
        assert iou(t.seg == body, c.seg == body) > 0.9  # the same rays through the pixel centres: measured 1.0
    assert ((t.seg < 0) == (c.seg < 0)).mean() > 0.99
    assert (c.seg == world["duck"]).sum() > 100


def test_depth_is_z_along_the_optical_axis(world):
    t, c = world["tiny"], world["cycles"]
    duck = (t.seg == world["duck"]) & (c.seg == world["duck"])
    d = np.abs(c.depth[duck] - t.depth[duck])
    assert np.median(d) < 1e-3 and np.percentile(d, 95) < 3e-3  # metres; measured < 0.01 mm
    both = (t.seg >= 0) & (c.seg >= 0)  # the floor too, where Z and ray distance differ by up to 30 mm
    assert np.percentile(np.abs(c.depth[both] - t.depth[both]), 95) < 3e-3
    assert (c.depth[c.seg < 0] == 0).all() and c.depth.dtype == np.float32


def test_image_is_a_different_rendering_and_deterministic(world):
    t, c = world["tiny"], world["cycles"]
    assert c.rgb.shape == (H, W, 3) and c.rgb.dtype == np.uint8
    duck = c.seg == world["duck"]
    diff = np.abs(c.rgb.astype(int) - t.rgb.astype(int))[duck]
    assert diff.mean() > 5  # other shading, not a copy
    assert c.rgb[duck].mean() > 40  # lit, not black
    hit = c.seg >= 0
    near = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # antialiased edges
    assert (c.alpha[hit] > 0.99).mean() > 0.95 and (c.alpha[~near] < 0.01).all()
    a = world["again"]
    assert np.array_equal(a.rgb, c.rgb) and np.array_equal(a.depth, c.depth) and np.array_equal(a.seg, c.seg)


def test_table_scene_with_cycles_keeps_poses_and_masks(tmp_path, duck_obj):
    """`render --renderer cycles`: the same GT, cameras and masks as TinyRenderer's scene, another image."""
    import json

    from export.sim.camera import default_K
    from export.sim.generate import write_table_scene
    from export.sim.scenes import TableSceneConfig

    cfg = TableSceneConfig(min_visib_px=20, distance=(0.3, 0.5))
    K = default_K(W, H)
    dirs = {r: write_table_scene(tmp_path / r, 1, duck_obj, 2, 5, cfg, K, W, H, progress=False, renderer=r)
            for r in ("tiny", "cycles")}
    for name in ("scene_gt.json", "scene_camera.json"):
        assert json.loads((dirs["tiny"] / name).read_text()) == json.loads((dirs["cycles"] / name).read_text())
    for im in range(2):
        for rel in (f"mask/{im:06d}_000000.png", f"mask_visib/{im:06d}_000000.png"):
            assert (dirs["tiny"] / rel).read_bytes() == (dirs["cycles"] / rel).read_bytes(), rel
        a, b = (cv2.imread(str(dirs[r] / f"rgb/{im:06d}.png")) for r in ("tiny", "cycles"))
        assert a.shape == b.shape == (H, W, 3) and np.abs(a.astype(int) - b.astype(int)).mean() > 3
        depth = cv2.imread(str(dirs["cycles"] / f"depth/{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and (depth > 0).mean() > 0.5  # stereo noise model applied, mostly valid
