"""export.symmetry: a mesh's rotational symmetries, found by registering it onto itself."""
import json

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh", reason="trimesh is not installed")

from export import symmetry  # noqa: E402
from export.sim.objects import MeshObject  # noqa: E402


def _mesh(m, name="thing") -> MeshObject:
    return MeshObject(name, 1, np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32))


def _find(obj):
    return symmetry.find(obj.model_points(symmetry.SURFACE_POINTS), obj.diameter)


def test_a_box_has_three_half_turns_about_its_centre():
    box = trimesh.creation.box((0.08, 0.06, 0.04))
    box.apply_translation((0.1, -0.02, 0.03))
    disc, cont = _find(_mesh(box))
    assert cont == [] and len(disc) == 3
    c = np.array([0.1, -0.02, 0.03])
    for T in disc:
        R = T[:3, :3]
        assert np.trace(R) == pytest.approx(-1.0, abs=0.05)  # 180 degrees
        axis = np.argmax(np.diag(R))
        assert R[axis, axis] == pytest.approx(1.0, abs=0.02)  # about a box axis
        assert np.allclose(R @ c + T[:3, 3], c, atol=1e-3)  # the centre stays
    assert sorted(int(np.argmax(np.diag(T[:3, :3]))) for T in disc) == [0, 1, 2]
    e = symmetry.bop_discrete(disc[0])
    assert len(e) == 16 and e[15] == 1.0 and np.allclose(np.array(e).reshape(4, 4)[:3, 3], disc[0][:3, 3] * 1000)


def test_a_cylinder_is_continuous_about_its_axis_and_a_sphere_about_all():
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
    disc, cont = _find(_mesh(cyl))
    assert disc == [] and len(cont) == 1 and abs(cont[0]["axis"][2]) > 0.98
    assert symmetry.bop_continuous(cont[0])["offset"] == pytest.approx([0, 0, 0], abs=1.0)  # mm
    disc, cont = _find(_mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.04)))
    assert disc == [] and len(cont) == 3


def test_the_duck_and_an_l_have_none():
    from export.sim.objects import duck

    assert _find(duck()) == ([], [])
    el = trimesh.util.concatenate([trimesh.creation.box((0.08, 0.03, 0.03)),
                                   trimesh.creation.box((0.03, 0.06, 0.03), trimesh.transformations.
                                                        translation_matrix((0.025, 0.045, 0.0)))])
    assert _find(_mesh(el)) == ([], [])


def test_define_object_records_what_it_found(tmp_path):
    from export.workdir import define_object, load_object_mesh, read_object

    box = trimesh.creation.box((0.08, 0.06, 0.04))
    path = tmp_path / "box.stl"
    box.export(path)
    from export.sim.objects import load_mesh_object

    obj = define_object(tmp_path / "auto", load_mesh_object(path, name="box"))
    assert obj["symmetric"] and len(obj["symmetries_discrete"]) == 3
    assert obj["symmetry_source"].startswith("detected")
    again = load_object_mesh(read_object(tmp_path / "auto"))
    info = again.models_info_entry()
    assert info["symmetries_discrete"] == obj["symmetries_discrete"]
    json.dumps(info)
    off = define_object(tmp_path / "off", load_mesh_object(path, name="box"), symmetry="none")
    assert not off["symmetric"] and off["symmetry_source"] == "none"
    with pytest.raises(ValueError, match="symmetry must be auto or none"):
        define_object(tmp_path / "x", load_mesh_object(path, name="box"), symmetry="maybe")
