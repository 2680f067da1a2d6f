"""The committed sim_inputs/duck set: complete, within spec, labels consistent with the pose."""
import hashlib
from pathlib import Path

import numpy as np
import pytest

from edge.sources.bop_scene import Frame, read_models_info, read_scene
from export.sim.objects import load_mesh_object

from .helpers import iou, projected_silhouette

ROOT = Path(__file__).resolve().parents[2] / "sim_inputs" / "duck"


def test_checksums_and_size():
    lines = (ROOT / "SHA256SUMS").read_text().split("\n")
    entries = [ln.split(maxsplit=1) for ln in lines if ln.strip()]
    assert len(entries) > 100
    for digest, name in entries:
        assert hashlib.sha256((ROOT / name.strip()).read_bytes()).hexdigest() == digest, name
    total = sum(p.stat().st_size for p in ROOT.rglob("*") if p.is_file() and "bundle" not in p.parts)
    assert total <= 25 * 2**20


@pytest.fixture(scope="module")
def model():
    return load_mesh_object(ROOT / "models" / "obj_000001.ply", scale=0.001, obj_id=1)


@pytest.mark.parametrize("scene, visib", [("000001", (0.999, 1.0)), ("000002", (0.3, 0.9))])
def test_scene_within_spec(scene, visib, model):
    info = read_models_info(ROOT / "models" / "models_info.json")
    assert info[1].diameter == pytest.approx(model.diameter, abs=1e-6)
    frames = list(read_scene(ROOT / scene))
    assert len(frames) >= 20 and all(isinstance(f, Frame) for f in frames)
    valid = []
    for f in frames:
        assert f.rgb.shape == (480, 640, 3) and f.depth_scale == 1.0
        (g,) = f.gt
        assert g.obj_id == 1 and visib[0] <= g.visib_fract <= visib[1]
        assert 0.35 <= np.linalg.norm(g.R @ model.bbox_center + g.t) <= 1.2
        vis = f.mask_visib(0)
        depth = f.depth_m()
        valid.append((depth[vis] > 0).mean())  # stereo holes: edges, shadows, dropouts
    assert min(valid) > 0.3 and np.mean(valid) > 0.8
    for f in frames[::6]:  # exact silhouette check on a subset (python rasteriser)
        g = f.gt[0]
        sil = projected_silhouette(model.vertices, model.faces, g.R, g.t, f.K, (480, 640))
        assert iou(sil, f.mask(0)) > 0.99
        assert not (f.mask_visib(0) & ~f.mask(0)).any()


@pytest.mark.parametrize("scene_id, n", [(1, 2), (2, 1)])
def test_first_frames_regenerate_bit_for_bit(tmp_path, scene_id, n):
    """The preset's first frames (frames come from one sequential generator) equal the committed bytes."""
    import json

    from export.sim.camera import default_K
    from export.sim.generate import SIM_INPUTS, write_table_scene
    from export.sim.objects import duck

    spec = SIM_INPUTS[scene_id]
    d = write_table_scene(tmp_path, scene_id, duck(), n, spec["seed"], spec["config"], default_K(640, 480),
                          640, 480, progress=False)
    ref = ROOT / f"{scene_id:06d}"
    for im in range(n):
        for rel in (f"rgb/{im:06d}.png", f"depth/{im:06d}.png", f"mask_visib/{im:06d}_000000.png"):
            assert (d / rel).read_bytes() == (ref / rel).read_bytes(), rel
        for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
            assert json.loads((d / name).read_text())[str(im)] == json.loads((ref / name).read_text())[str(im)]
