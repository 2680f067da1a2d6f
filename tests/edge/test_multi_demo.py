"""The shipped three-object bundle (sim_inputs/multi/bundle) on the recorded multi-object scene.

One network for the duck, the mug and the pear (schema 2), made by one `rcvpose-export new-object`
command on renders only; sim_inputs/multi/bundle/README.md has its figures.
"""
from pathlib import Path

import pytest

from edge.bundle import load_objects

ROOT = Path(__file__).resolve().parents[2] / "sim_inputs" / "multi"
BUNDLE = ROOT / "bundle"
# instances with visib >= 0.5 right (ADD < 10% d), both duck copies, 2 poses per object: the
# many-objects issue's goal is 85%; the shipped INT8 bundle measures duck 38 of 39, mug 16 of 20,
# pear 19 of 20 (73 of 79)
DUCK_FLOOR = 0.8
ALL_FLOOR = 0.8


@pytest.fixture(scope="module")
def figures():
    from export.evaluate import evaluate_scene

    return evaluate_scene(BUNDLE, ROOT / "000001", max_instances=2)


def test_the_bundle_holds_three_objects_behind_one_network():
    objs = load_objects(BUNDLE)
    assert [(b.name, b.obj_id) for b in objs] == [("duck", 1), ("mug", 2), ("pear", 3)]
    assert len({b.networks[0].file for b in objs}) == 1
    assert [b.networks[0].seg_channel for b in objs] == [0, 1, 2]


@pytest.mark.slow
def test_instances_floor_and_no_false_instances(figures):
    duck = figures["by_visibility"]["1"]["visib >= 0.5"]
    assert duck["n"] == 39 and duck["right"] / duck["n"] >= DUCK_FLOOR, figures
    seen = [figures["by_visibility"][o]["visib >= 0.5"] for o in ("1", "2", "3")]
    assert sum(b["right"] for b in seen) / sum(b["n"] for b in seen) >= ALL_FLOOR, figures
    assert figures["false_positives"] == 0


@pytest.mark.slow
def test_ok_poses_are_right(figures):
    # the duck's and the mug's thresholds were reached on their validation renders, the pear's was
    # not, so only duck and mug poses can be ok (measured 23 and 9, all right)
    assert figures["ok_wrong"] == 0 and figures["statuses"]["ok"] >= 27, figures
