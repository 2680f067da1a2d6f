"""Multi-object scenes (export.sim.bin_scene): every instance annotated, copies touching, seeded."""
import json

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="pybullet (the renderer) is not installed")

from export.sim.bin_scene import write_bin_scene  # noqa: E402
from export.sim.camera import default_K  # noqa: E402
from export.sim.objects import duck, load_mesh_object  # noqa: E402


def _objects():
    import trimesh

    return [(duck(1), 2), (load_mesh_object(_mesh(trimesh.creation.cylinder(0.035, 0.09)), 1.0, "can", 2), 1)]


def _mesh(m):
    import tempfile
    from pathlib import Path

    p = Path(tempfile.mkdtemp()) / "m.ply"
    m.export(str(p))
    return p


@pytest.mark.slow
def test_every_instance_is_annotated_and_the_copies_touch(tmp_path):
    d = write_bin_scene(tmp_path, 1, _objects(), 2, seed=3, K=default_K(320, 240), width=320, height=240,
                        progress=False)
    gt = json.loads((d / "scene_gt.json").read_text())
    info = json.loads((d / "scene_gt_info.json").read_text())
    assert set(gt) == {"0", "1"}
    for k in gt:
        assert [g["obj_id"] for g in gt[k]] == [1, 1, 2]
        assert len(info[k]) == 3 and all(e["px_count_visib"] >= 150 for e in info[k])
        for i in range(3):
            assert (d / "mask_visib" / f"{int(k):06d}_{i:06d}.png").is_file()
    # the two copies against each other: centres closer than the duck's diameter
    t = [np.array(g["cam_t_m2c"]) for g in gt["0"][:2]]
    assert np.linalg.norm(t[0] - t[1]) < duck().diameter * 1000
    # the same seed gives the same bytes
    again = write_bin_scene(tmp_path / "again", 1, _objects(), 2, seed=3, K=default_K(320, 240), width=320,
                            height=240, progress=False)
    assert (d / "rgb" / "000001.png").read_bytes() == (again / "rgb" / "000001.png").read_bytes()
    assert (d / "scene_gt.json").read_bytes() == (again / "scene_gt.json").read_bytes()
