"""--obj-map and the models_info diameter check (edge.objmap), through `rcvpose-edge replay`."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge.objmap import bundle_id, check_diameters, models_info_path, parse_obj_map
from edge.replay import DEMO_BUNDLE, DEMO_SCENES

ROOT = Path(__file__).resolve().parents[2]


def test_parse_obj_map():
    assert parse_obj_map(["1=9", "2=5"]) == {1: 9, 2: 5}
    assert parse_obj_map(None) == {}
    for bad, why in [("1", "BUNDLE_ID=DATASET_ID"), ("a=2", "BUNDLE_ID=DATASET_ID"), ("0=3", "1..65535")]:
        with pytest.raises(ValueError, match=why):
            parse_obj_map([bad])
    with pytest.raises(ValueError, match="twice"):
        parse_obj_map(["1=2", "1=3"])
    with pytest.raises(ValueError, match="one dataset object"):
        parse_obj_map(["1=2", "3=2"])


def test_dataset_ids_become_bundle_ids():
    m = {1: 9}
    assert bundle_id(9, m) == 1  # the dataset's duck is scored as bundle object 1
    assert bundle_id(1, m) == 0  # the dataset's obj 1 (LM-O's ape) is no bundle's any more
    assert bundle_id(5, m) == 5


def _dataset(tmp_path, diameter_mm, obj_id=1):
    """sim_inputs/duck's scene 000001 in a dataset whose models_info says diameter_mm for obj_id."""
    root = tmp_path / "ds"
    shutil.copytree(DEMO_SCENES / "000001", root / "test" / "000001")
    (root / "models").mkdir()
    (root / "models" / "models_info.json").write_text(json.dumps({str(obj_id): {"diameter": diameter_mm}}))
    return root / "test" / "000001"


def _replay(*args):
    return subprocess.run([sys.executable, "-m", "edge.cli", "replay", *args, "--bundle", str(DEMO_BUNDLE),
                           "--no-progress", "--limit", "2"], capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={"DEPTHAI_PROTOCOL": "usb", "DEPTHAI_TELEMETRY": "0", "PATH": "/usr/bin:/bin"})


def test_a_bundle_scored_against_another_object_is_refused(tmp_path):
    scene = _dataset(tmp_path, 102.09)  # LINEMOD's ape under obj_id 1, the duck bundle's id
    assert models_info_path(scene) == tmp_path / "ds" / "models" / "models_info.json"
    p = _replay(str(scene))
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert "models_info.json: obj_id 1 diameter 102.1 mm, bundle 'duck' (obj_id 1) 96.5 mm (6% off)" in line
    assert "--obj-map 1=DATASET_ID" in line
    assert _replay(str(scene), "--no-model-check").returncode == 0


def test_obj_map_scores_the_bundle_against_the_right_dataset_object(tmp_path):
    scene = _dataset(tmp_path, 96.46, obj_id=9)
    # without the map: obj 1 is not in models_info (noted, not checked), and the GT's obj 1 is scored
    info = json.loads((scene / "scene_gt.json").read_text())
    for k in info:  # the dataset numbers the duck 9
        for g in info[k]:
            g["obj_id"] = 9
    (scene / "scene_gt.json").write_text(json.dumps(info))
    plain = _replay(str(scene))
    assert plain.returncode == 0
    assert json.loads(plain.stdout.strip().splitlines()[-1])["targets"] == 0  # nothing to score against
    mapped = _replay(str(scene), "--obj-map", "1=9")
    assert mapped.returncode == 0, mapped.stderr
    d = json.loads(mapped.stdout.strip().splitlines()[-1])
    assert d["targets"] == 2 and d["add_accuracy"] == 1.0
    bad = _replay(str(scene), "--obj-map", "2=9")
    assert bad.returncode == 2 and "no --bundle has" in bad.stderr


def test_check_diameters_notes_what_it_cannot_check(tmp_path):
    from edge.bundle import load_bundle

    scene = _dataset(tmp_path, 96.46, obj_id=4)
    notes = check_diameters([load_bundle(DEMO_BUNDLE, check_onnx=False)], [scene], {})
    assert len(notes) == 1 and "no diameter for obj_id 1" in notes[0]
