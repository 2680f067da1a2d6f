import numpy as np
import pytest

from tests.support import synthetic as synth
from edge import candidates, geometry, icp, metrics, register
from edge.bundle import load_bundle
from edge.estimator import STAGES, Estimator, EstimatorConfig
from edge.geometry import rotation_angle_deg
from edge.horn import quaternion_to_matrix

K = synth.K_DEFAULT
# an L of two boxes: no rotation maps it onto itself, so exactly one pose fits a view of it
PARTS = [(np.array([0.08, 0.03, 0.03]), np.array([0.0, 0.0, 0.0])),
         (np.array([0.03, 0.06, 0.03]), np.array([0.025, 0.045, 0.0]))]
R_TRUE = synth.rotation(0.5, -0.6, 0.3)
T_TRUE = np.array([0.02, -0.01, 0.5])


def _model() -> np.ndarray:
    return np.concatenate([synth.box_points(e, 12) + o for e, o in PARTS]).astype(np.float64)


def _view(R=R_TRUE, t=T_TRUE):
    """Camera-frame points of the L's visible surface, and the frame's depth (metres)."""
    boxes = [synth.Box(e, R, R @ o + t) for e, o in PARTS]
    _, depth, masks = synth.render(boxes)
    d = depth.astype(np.float64) / 1000
    pts, _ = geometry.backproject(d, K, masks[0] | masks[1])
    return pts, d


@pytest.fixture(scope="module")
def surface():
    return icp.model_surface(_model())


def _diameter(points):
    return float(np.max(np.linalg.norm(points[:, None] - points[None], axis=-1)))


def test_rotations_are_proper_and_spread_over_so3():
    Rs = register.rotations(64)
    assert Rs.shape == (64, 3, 3)
    assert np.allclose(Rs @ Rs.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(Rs), 1.0)
    # every rotation is near one of them: the angle to the nearest, over 2000 random rotations
    rand = quaternion_to_matrix(np.random.default_rng(0).normal(size=(2000, 4)))
    nearest = rotation_angle_deg(rand[:, None].transpose(0, 1, 3, 2) @ Rs[None]).min(1)
    assert nearest.max() < 60  # measured 55 degrees (median 31) for 64
    assert np.median(nearest) < 35


def test_the_view_is_registered_from_a_wrong_start(surface):
    pts, depth = _view()
    d = _diameter(surface.points)
    wrong = synth.rotation(2.5, 0.4, -1.0) @ R_TRUE
    r = register.register(pts, surface, d, K, depth, 0.005, hint=(wrong, T_TRUE + 0.03))
    assert not r.from_hint
    assert metrics.add(r.R, r.t, R_TRUE, T_TRUE, surface.points) < 0.01 * d
    assert r.agreement > 0.99 and r.coverage > 0.9 and r.visible > 0.6  # an arm of the L hides some of it
    # the hint's own refinement from the true pose: nothing beats it by the margin
    h = register.register(pts, surface, d, K, depth, 0.005, hint=(R_TRUE, T_TRUE))
    assert h.from_hint and metrics.add(h.R, h.t, R_TRUE, T_TRUE, surface.points) < 0.005 * d
    # no other pose 0.1 d away explains the L as well (the rival an ok pose is checked for)
    assert h.rival_support < h.support - 0.1  # 0: every refined start came back to this pose
    # without a hint, and without points
    assert metrics.add(*(lambda x: (x.R, x.t))(register.register(pts, surface, d, K, depth, 0.005)),
                       R_TRUE, T_TRUE, surface.points) < 0.01 * d
    assert register.register(pts[:2], surface, d, K, depth, 0.005) is None


def test_a_batch_refines_each_pose_as_alone(surface):
    pts, _ = _view()
    Rs = np.stack([R_TRUE, synth.rotation(0.1, 0.05, 0.0) @ R_TRUE, synth.rotation(0.0, -0.1, 0.08) @ R_TRUE])
    ts = np.stack([T_TRUE, T_TRUE + 0.005, T_TRUE - 0.008])
    b = icp.refine_many(pts, surface, Rs, ts, max_distance=0.02, iterations=8, tolerance=0.0)
    for i in range(3):
        one = icp.refine_many(pts, surface, Rs[i:i + 1], ts[i:i + 1], max_distance=0.02, iterations=8, tolerance=0.0)
        assert np.allclose(b.R[i], one.R[0], atol=1e-9) and np.allclose(b.t[i], one.t[0], atol=1e-9)
    assert b.moving.all() and b.iterations == 8
    # the grid's pairs are those of the tree up to a voxel diagonal (twice a query's distance to its
    # voxel centre)
    g = surface.grid()
    q = (pts - T_TRUE) @ R_TRUE
    ig, inside = g.query(q)
    dg = np.linalg.norm(q - surface.points[ig], axis=1)
    dt, _ = surface.nearest(q, 0.05)
    assert inside.all() and np.all(dg - dt <= np.sqrt(3) * g.voxel + 1e-12)
    assert not g.query(q + 1.0)[1].any()
    # the grid's inliers, as the numpy lookup counts them
    thr = np.full(len(pts), 0.004)
    Rs2 = np.stack([R_TRUE, synth.rotation(0.2, 0.0, 0.0) @ R_TRUE])
    ts2 = np.stack([T_TRUE, T_TRUE + 0.003])
    want = []
    for R, t in zip(Rs2, ts2):
        qm = (pts - t) @ R
        i, ok = g.query(qm)
        want.append(np.mean(ok & (np.linalg.norm(qm - surface.points[i], axis=1) <= thr)))
    assert np.array_equal(icp.grid_inliers(pts, thr, surface, Rs2, ts2), want)


@pytest.mark.parametrize("lookup", ["coarse", "fine"])
def test_the_grid_lookups_refine_as_the_tree(surface, lookup):
    pts, _ = _view()
    Rs = np.stack([synth.rotation(0.1, 0.05, 0.0) @ R_TRUE, synth.rotation(0.0, -0.1, 0.08) @ R_TRUE])
    ts = np.stack([T_TRUE + 0.005, T_TRUE - 0.008])
    tree = icp.refine_many(pts, surface, Rs, ts, max_distance=0.02, iterations=12)
    grid = icp.refine_many(pts, surface, Rs, ts, max_distance=0.02, iterations=12, lookup=lookup)
    assert grid.moving.all()
    # each pose ends where the tree's does: the fine grid (with its neighbour search) within half a mm
    tol = 0.002 if lookup == "coarse" else 0.0005
    for i in range(2):
        assert np.linalg.norm(grid.t[i] - tree.t[i]) < tol and rotation_angle_deg(grid.R[i] @ tree.R[i].T) < 0.5
    assert np.linalg.norm(tree.t[0] - T_TRUE) < 0.0005  # the first start is near enough to reach the truth
    with pytest.raises(ValueError, match="lookup"):
        icp.refine_many(pts, surface, Rs, ts, max_distance=0.02, lookup="octree")


def test_the_estimator_registers_when_the_votes_miss(tmp_path):
    # the nets' radii are those of the box 3 cm aside, their mask is the box's: the voted pose is
    # wrong; the depth shows the box where it is
    box = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
    rgb, depth, _ = synth.render([box])
    d = depth.astype(np.float32) / 1000
    b = load_bundle(synth.make_bundle(tmp_path / "b", [box], kp_pose=(box.R, box.t + np.array([0.03, 0.0, 0.0]))))
    off = Estimator([b], EstimatorConfig(threads=1, register="off", refine=False)).estimate(rgb, d, K)[0]
    est = Estimator([b], EstimatorConfig(threads=1))
    est.warm_up()
    on = est.estimate(rgb, d, K)[0]
    assert not off.registered and metrics.adi(off.R, off.t, box.R, box.t, b.model_points) > 0.1 * b.diameter
    assert on.registered and on.status == "ok" and on.confidence > off.confidence
    assert metrics.adi(on.R, on.t, box.R, box.t, b.model_points) < 0.02 * b.diameter
    assert on.coverage is not None and on.visible is not None
    assert "register" in STAGES and on.timings["register"] > 0
    # auto leaves ok poses alone (but for the rival check of ok_unique, which keeps the pose); always
    # registers them too (and keeps the voted one: nothing beats it)
    right = load_bundle(synth.make_bundle(tmp_path / "r", [box]))
    auto = Estimator([right], EstimatorConfig(threads=1, ok_unique=False)).estimate(rgb, d, K)[0]
    assert auto.status == "ok" and not auto.registered and auto.timings["register"] == 0
    unique = Estimator([right], EstimatorConfig(threads=1)).estimate(rgb, d, K)[0]
    assert unique.status == "ok" and not unique.registered and unique.timings["register"] > 0
    assert np.allclose(unique.R, auto.R) and np.allclose(unique.t, auto.t)
    always = Estimator([right], EstimatorConfig(threads=1, register="always")).estimate(rgb, d, K)[0]
    assert always.timings["register"] > 0
    assert metrics.adi(always.R, always.t, box.R, box.t, b.model_points) < 0.02 * b.diameter
    with pytest.raises(ValueError, match="register must be one of off, auto, always"):
        Estimator([right], EstimatorConfig(register="sometimes"))


def test_support_of_the_pose_against_the_scene(surface):
    pts, depth = _view()
    a = candidates.agreement_many(pts, surface, np.stack([R_TRUE, R_TRUE]),
                                  np.stack([T_TRUE, T_TRUE + np.array([0.0, 0.0, 0.05])]), 0.005)
    assert a[0] > 0.99 and a[1] < 0.2
    coarse = candidates.agreement_many(pts, surface, R_TRUE[None], T_TRUE[None], 0.005, coarse=True)
    assert coarse[0] == pytest.approx(a[0], abs=0.05)


def test_an_instance_whose_radii_miss_is_registered(tmp_path):
    from tests.edge.test_instances import BOX, COPY

    boxes = [BOX, COPY]
    # the copy's radii point at keypoints of another orientation: its voted pose is wrong
    b = load_bundle(synth.make_bundle(tmp_path / "b", boxes, decoys={1: (synth.rotation(1.2, -0.5, 0.4), COPY.t)}))
    rgb, depth, _ = synth.render(boxes)
    d = depth.astype(np.float32) / 1000
    off = Estimator([b], EstimatorConfig(threads=1, max_instances=2, register="off")).estimate(rgb, d, K)
    on = Estimator([b], EstimatorConfig(threads=1, max_instances=2)).estimate(rgb, d, K)
    assert len(off) == 1  # the copy's own pose is not supported: no second instance
    assert len(on) == 2 and on[1].registered and on[1].instance == 1
    assert metrics.adi(on[1].R, on[1].t, COPY.R, COPY.t, b.model_points) < 0.02 * b.diameter
    assert metrics.adi(on[0].R, on[0].t, BOX.R, BOX.t, b.model_points) < 0.02 * b.diameter


def test_refine_brings_a_pose_a_few_millimetres_off_home(surface):
    pts, _ = _view()
    R0 = synth.rotation(0.03, -0.02, 0.02) @ R_TRUE  # about 2 degrees and 6 mm off
    t0 = T_TRUE + np.array([0.004, -0.003, 0.003])
    R, t = register.refine(pts, surface, _diameter(_model()), np.stack([R0, R_TRUE]), np.stack([t0, T_TRUE]))
    assert R.shape == (2, 3, 3) and t.shape == (2, 3)
    for k in range(2):  # the far pose comes home, the right one stays
        assert rotation_angle_deg(R[k] @ R_TRUE.T) < 0.5 and np.linalg.norm(t[k] - T_TRUE) < 0.001



def _cylinder(n: int = 4000) -> np.ndarray:
    """Points (N,3) of a closed cylinder, radius 5 cm, height 12 cm, axis z."""
    rng = np.random.default_rng(3)
    a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.06, 0.06, n)
    r, b = 0.05 * np.sqrt(rng.uniform(0, 1, n // 4)), rng.uniform(0, 2 * np.pi, n // 4)
    caps = np.stack([r * np.cos(b), r * np.sin(b), np.where(np.arange(n // 4) % 2, 0.06, -0.06)], 1)
    return np.concatenate([np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), z], 1), caps])


def _seen(points: np.ndarray, K: np.ndarray, shape=(120, 160)) -> tuple[np.ndarray, np.ndarray]:
    """The camera-frame points (N,3) a camera at the origin sees (a z-buffer on K's grid), and that depth (h,w)."""
    px = np.round((points @ K.T)[:, :2] / points[:, 2:]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < shape[0])
    depth = np.full(shape, np.inf)
    np.minimum.at(depth, (px[inside, 1], px[inside, 0]), points[inside, 2])
    front = np.zeros(len(points), bool)
    front[inside] = points[inside, 2] <= depth[px[inside, 1], px[inside, 0]] + 0.002
    return points[front], np.where(np.isfinite(depth), depth, 0.0)


def test_the_turns_keep_the_centre_where_the_pose_puts_it(surface):
    Rs, ts = register.turns(surface, R_TRUE, T_TRUE)
    centre = surface.points.mean(0)
    assert Rs.shape == (3 * len(register.TURNS), 3, 3) and ts.shape == (3 * len(register.TURNS), 3)
    assert np.allclose(Rs @ centre + ts, R_TRUE @ centre + T_TRUE)
    angles = rotation_angle_deg(Rs @ R_TRUE.T)
    assert np.allclose(np.sort(angles), np.sort(np.tile(np.degrees(np.minimum(register.TURNS,
                                                                              2 * np.pi - register.TURNS)), 3)))


def test_a_turned_pose_is_a_rival_only_where_the_scene_cannot_tell_it_apart(surface):
    # a cylinder seen from its side: turned about its axis, it explains the view as well (a mug
    # whose handle is hidden); not symmetric by its flag, so the turn is another answer (ADD)
    cyl = icp.model_surface(_cylinder())
    d = _diameter(cyl.points[::8])
    Kg = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
    R, t = synth.rotation(-1.2, 0.0, 0.3), np.array([0.0, 0.0, 0.45])
    pts, depth = _seen(cyl.points @ R.T + t, Kg)
    own = candidates.agreement_many(pts, cyl, R[None], t[None], 0.004)[0] * \
        candidates.coverage_many(pts, cyl, R[None], t[None], Kg, depth, 0.004)[0][0]
    rival, gap = register.turned_rival(pts, cyl, d, R, t, Kg, depth, 0.004)
    margin = EstimatorConfig().ok_rival_margin  # within it, the estimator's ok rule calls it a rival
    assert own > 0.95 and rival >= own - margin and gap > register.RIVAL_DISTANCE * d
    # the L: no turn of it fits its view
    pts, depth = _view()
    d = _diameter(surface.points)
    own = candidates.agreement_many(pts, surface, R_TRUE[None], T_TRUE[None], 0.005)[0] * \
        candidates.coverage_many(pts, surface, R_TRUE[None], T_TRUE[None], K, depth, 0.005)[0][0]
    rival, gap = register.turned_rival(pts, surface, d, R_TRUE, T_TRUE, K, depth, 0.005)
    assert own > 0.9 and rival < own - 0.1
    assert register.turned_rival(pts[:2], surface, d, R_TRUE, T_TRUE, K, depth, 0.005) == (0.0, 0.0)


def _mug(n: int = 4000) -> np.ndarray:
    """The cylinder with a handle: a block 5-8 cm out from its axis along +x (model frame)."""
    rng = np.random.default_rng(4)
    block = synth.box_points(np.array([0.03, 0.02, 0.08]), 10) + [0.065, 0.0, 0.0]
    return np.concatenate([_cylinder(n), block[rng.permutation(len(block))[:700]]])


def test_the_rival_is_the_best_supported_turn_that_ends_far_from_the_pose():
    # the mug seen from the side, its handle straight behind the body, posed 30 degrees round its
    # axis: the true pose fits as well and is the rival to find, not a near turn that slides back
    mug = icp.model_surface(_mug())
    d = _diameter(mug.points[::8])
    Kg = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # model x (the handle) away from the camera
    t = np.array([0.0, 0.0, 0.45])
    pts, depth = _seen(mug.points @ R.T + t, Kg)

    def support(R, t):
        return (candidates.agreement_many(pts, mug, R[None], t[None], 0.004)[0]
                * candidates.coverage_many(pts, mug, R[None], t[None], Kg, depth, 0.004)[0][0])

    off = R @ geometry.rotation_vectors(np.deg2rad([[0.0, 0.0, 30.0]]))[0]
    rival, gap = register.turned_rival(pts, mug, d, off, t, Kg, depth, 0.004)
    assert gap > register.RIVAL_DISTANCE * d and rival >= support(R, t) - 0.005 > support(off, t)
