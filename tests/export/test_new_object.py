"""End to end: a mesh file -> rendered frames -> training -> ONNX -> INT8 + gate -> verified bundle."""
import json

import numpy as np
import pytest

pytest.importorskip("torch", reason="torch (the train extra) is not installed")
pytest.importorskip("pybullet", reason="pybullet (the renderer) is not installed")
trimesh = pytest.importorskip("trimesh", reason="trimesh is not installed")

from edge.bundle import load_bundle  # noqa: E402
from export import new_object, verify  # noqa: E402


@pytest.mark.slow
def test_new_object_end_to_end(tmp_path, capsys):
    mesh = tmp_path / "box.ply"
    trimesh.creation.box(extents=(0.06, 0.04, 0.03)).export(str(mesh))
    out = tmp_path / "bundle"
    rc = new_object.main(["--mesh", str(mesh), "--name", "box", "--obj-id", "5", "--out", str(out),
                          "--work", str(tmp_path / "work"), "--frames", "10", "--epochs", "1", "--batch", "4",
                          "--crop", "64", "--width", "0.125", "--shared", "--sensor", "kinect",
                          "--validation-frames", "2"])
    assert rc == 0
    b = load_bundle(out)
    assert b.name == "box" and b.obj_id == 5 and abs(b.diameter - 0.0781) < 1e-3
    m = json.loads((out / "manifest.json").read_text())
    assert m["training"]["data"]["count"] == 10 and m["input"]["resize"] == {"width": 320, "height": 240}
    assert m["training"]["data"]["sensor"] == "kinect"
    c = m["confidence"]  # the ok threshold, chosen on 2 + 2 validation frames of seeds used nowhere else
    assert c["chosen_on"]["frames"] == 4 and c["chosen_on"]["seeds"] == [201, 202]
    assert 0.9 <= c["min_confidence"] <= 1.0
    # the bundle's threshold; an unreached precision target (likely after 1 epoch) makes no pose ok
    assert b.min_confidence == (c["min_confidence"] if c["reached"] else float("inf"))
    # the same frames decide the zoom pass: kept in the manifest only where it helps
    from export.confidence import ZoomFigures, keeps_zoom

    z = c["zoom_pass"]
    assert z["kept"] == keeps_zoom(ZoomFigures(z["right_with"], z["ok_with"], z["trusted_with"]),
                                   ZoomFigures(z["right_without"], z["ok_without"], z["trusted_without"]))
    assert z["kept"] == ("zoom" in m) == (b.zoom is not None)
    assert ("target" in z) != z["kept"]
    assert not (tmp_path / "work" / "validation").exists()
    assert verify.main([str(out)]) == 0
    assert "OK" in capsys.readouterr().out


def test_new_object_refuses_a_negative_heap_count_before_it_starts(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        new_object.main(["--mesh", "a.ply", "--name", "a", "--out", str(tmp_path / "b"), "--bin-frames", "-1"])
    assert e.value.code == 2 and "--bin-frames must be 0 or more, got -1" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_new_object_refuses_a_scale_count_that_is_neither_one_nor_one_per_mesh(tmp_path, capsys):
    args = ["--mesh", "a.ply", "--name", "a", "--mesh", "b.ply", "--name", "b", "--out", str(tmp_path / "b")]
    with pytest.raises(SystemExit) as e:
        new_object.main([*args, "--scale", "1", "--scale", "0.001", "--scale", "1"])
    assert e.value.code == 2 and "2 meshes, 2 names, 2 obj_ids, 3 scales, 2 colours" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("colour", ["180,40", "180,40,300", "red"])
def test_new_object_refuses_a_bad_colour_before_it_starts(tmp_path, capsys, colour):
    with pytest.raises(SystemExit) as e:
        new_object.main(["--mesh", "a.ply", "--name", "a", "--out", str(tmp_path / "b"), "--colour", colour])
    assert e.value.code == 2 and "--colour: colour must be R,G,B integers 0-255" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_new_object_with_two_meshes_writes_one_network_for_both(tmp_path, capsys):
    from edge.bundle import load_objects

    meshes = []  # the bar's mesh is in mm: a --scale per mesh
    for name, ext in (("box", (0.06, 0.04, 0.03)), ("bar", (90.0, 20.0, 20.0))):
        meshes += ["--mesh", str(tmp_path / f"{name}.ply"), "--name", name]
        trimesh.creation.box(extents=ext).export(str(tmp_path / f"{name}.ply"))
    out, work = tmp_path / "bundle", tmp_path / "work"
    rc = new_object.main([*meshes, "--obj-id", "4", "--obj-id", "9", "--scale", "1", "--scale", "0.001",
                          "--out", str(out), "--work", str(work),
                          "--frames", "6", "--bin-frames", "2", "--epochs", "1", "--batch", "4", "--crop", "64",
                          "--width", "0.125", "--validation-frames", "2"])
    assert rc == 0
    objs = load_objects(out)
    assert [(b.name, b.obj_id) for b in objs] == [("box", 4), ("bar", 9)]
    diagonals = [np.linalg.norm(e) for e in ((0.06, 0.04, 0.03), (0.09, 0.02, 0.02))]
    assert [b.diameter for b in objs] == pytest.approx(diagonals, rel=1e-3)
    assert objs[0].networks[0].file == objs[1].networks[0].file and objs[1].networks[0].radius_channels == (3, 4, 5)
    m = json.loads((out / "manifest.json").read_text())
    assert m["schema_version"] == 2 and [d["count"] for d in m["training"]["data"]] == [6, 6]
    assert m["training"]["bins"]["count"] == 2 and m["training"]["bins"]["objects"] == ["box", "bar"]
    assert (work / "objects" / "bar" / "cache").is_dir() and (work / "objects.json").is_file()
    for o in m["objects"]:  # an ok threshold per object, each on its own validation scenes
        assert o["confidence"]["chosen_on"]["frames"] == 4 and 0.9 <= o["confidence"]["min_confidence"] <= 1.0
    assert [b.min_confidence for b in objs] == [o["confidence"]["min_confidence"] if o["confidence"]["reached"]
                                                else float("inf") for o in m["objects"]]
    assert "ok threshold on validation scenes of each object" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a name per mesh
        new_object.main([*meshes[:4], "--name", "extra", "--out", str(tmp_path / "b2")])
