"""BOP scene folders of ray-cast box frames (with GT and masks) for the replay tests."""
from __future__ import annotations

from pathlib import Path

from edge.sources import bop_scene as bop
from tests.support import synthetic as synth

BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)


def write_box_scene(root: Path, n: int = 4, scene_id: int = 1) -> Path:
    """n identical frames of BOX (scene folder root), with scene_gt, scene_gt_info and masks."""
    rgb, depth, masks = synth.render([BOX])
    w = bop.SceneWriter(root, scene_id)
    for i in range(n):
        w.add(i, rgb, depth, synth.K_DEFAULT, 1.0, gt=[bop.GroundTruth(1, BOX.R, BOX.t)], masks=[masks[0]],
              masks_visib=[masks[0]])
    w.close()
    return root
