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


def _random_poses(n, seed=0):
    from edge.horn import quaternion_to_matrix

    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return quaternion_to_matrix(q), rng.uniform(-0.1, 0.1, (n, 3)) + [0, 0, 0.6]


def _half_turns(c):
    """A box's symmetries about its centre c: 180 degrees about x, y and z, as (S_R, S_t)."""
    out = []
    for a in range(3):
        S = -np.eye(3)
        S[a, a] = 1.0
        out.append((S, c - S @ c))
    return out


def _equivalent(R, t, S_R, S_t):
    return R @ S_R, R @ S_t + t


def test_equivalent_poses_of_a_box_have_one_canonical_pose():
    c = np.array([0.01, -0.02, 0.05])
    sym = _half_turns(c)
    R, t = _random_poses(50)
    Rc, tc = symmetry.canonical_poses(R, t, sym, [])
    for S_R, S_t in sym:
        R2, t2 = symmetry.canonical_poses(*_equivalent(R, t, S_R, S_t), sym, [])
        assert np.allclose(R2, Rc, atol=1e-9) and np.allclose(t2, tc, atol=1e-9)
    # each is an equivalent, and of the 4 the one nearest the identity
    for i in range(len(R)):
        eq = [(R[i], t[i])] + [_equivalent(R[i], t[i], *s) for s in sym]
        j = int(np.argmax([np.trace(e[0]) for e in eq]))
        assert np.allclose(Rc[i], eq[j][0]) and np.allclose(tc[i], eq[j][1])
    # the model's centre stays where it was
    assert np.allclose(np.einsum("nij,j->ni", Rc, c) + tc, np.einsum("nij,j->ni", R, c) + t)


def test_a_body_of_revolution_turns_to_one_angle_and_a_sphere_to_the_identity():
    from edge.geometry import rotation_vectors

    axis, c = np.array([0.0, 0.6, 0.8]), np.array([0.0, 0.01, 0.02])
    R, t = _random_poses(40, seed=1)
    Rc, tc = symmetry.canonical_poses(R, t, [], [(axis, c)])
    th = np.random.default_rng(2).uniform(-np.pi, np.pi, len(R))
    for k in range(len(R)):
        Q = rotation_vectors(th[k] * axis)[0]
        R2, t2 = symmetry.canonical_poses(*_equivalent(R[k], t[k], Q, c - Q @ c), [], [(axis, c)])
        assert np.allclose(R2[0], Rc[k], atol=1e-9) and np.allclose(t2[0], tc[k], atol=1e-9)
        # an equivalent: a turn about the axis through c, and the largest trace of all turns
        D = R[k].T @ Rc[k]
        assert np.allclose(D @ axis, axis / np.linalg.norm(axis), atol=1e-9)
        assert np.allclose(Rc[k] @ c + tc[k], R[k] @ c + t[k])
        grid = rotation_vectors(np.outer(np.linspace(-np.pi, np.pi, 721), axis))
        assert np.trace(Rc[k]) >= np.trace(R[k] @ grid, axis1=1, axis2=2).max() - 1e-6
    axes = [(a, c) for a in np.eye(3)]
    Rs, ts = symmetry.canonical_poses(R, t, [], axes)
    assert np.allclose(Rs, np.eye(3)) and np.allclose(ts + c, np.einsum("nij,j->ni", R, c) + t)


def test_poses_without_symmetries_are_kept():
    R, t = _random_poses(5)
    Rc, tc = symmetry.canonical_poses(R, t, [], [])
    assert np.array_equal(Rc, R) and np.array_equal(tc, t) and Rc is not R


def test_work_cache_poses_are_canonical_for_a_symmetric_object(work):
    from export.dataset import load_cache
    from export.workdir import OBJECT_JSON, work_cache

    raw = load_cache(work / "cache")
    assert np.array_equal(work_cache(work).R, raw.R)  # the square patch declares no symmetry
    obj = json.loads((work / OBJECT_JSON).read_text())
    sym = _half_turns(np.zeros(3))
    obj["symmetries_discrete"] = [symmetry.bop_discrete(np.block([[S, s[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
                                  for S, s in sym]
    (work / OBJECT_JSON).write_text(json.dumps(obj))
    got = work_cache(work)
    want = symmetry.canonical_poses(raw.R, raw.t, sym, [])
    assert np.allclose(got.R, want[0]) and np.allclose(got.t, want[1])
    assert not np.allclose(got.R, raw.R)  # some in-plane turns were past 90 degrees


def test_closure_completes_a_group_and_stops_past_the_limit():
    half = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])]
    g = symmetry.closure(half)
    assert len(g) == 4 and any(np.allclose(R, np.diag([-1.0, -1.0, 1.0])) for R in g)
    from edge.geometry import rotation_vectors

    turn = rotation_vectors(np.array([0.0, 0.0, np.radians(22.0)]))[0]
    assert len(symmetry.closure([turn, half[0]])) == symmetry.MAX_GROUP + 1
