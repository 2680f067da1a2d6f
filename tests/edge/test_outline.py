"""The outline flush figure (edge.outline) and the ok rule's use of it: a pose whose visible face lies in
a larger surface has no depth edge around it, and the surface fits as well as the object."""
import numpy as np
import pytest

from edge import geometry, icp, outline
from edge.bundle import load_bundle
from edge.estimator import Estimator, EstimatorConfig
from tests.support import synthetic as synth

K = synth.K_DEFAULT
# face-on: only the box's front face (z = 0.475 m) is in view
FACE_ON = synth.Box(synth.EXTENT, np.eye(3), np.array([0.01, -0.005, 0.5]))
FRONT_Z = 0.5 - synth.EXTENT[2] / 2


def _depth(boxes) -> np.ndarray:
    return synth.render(boxes)[1].astype(np.float64) / 1000


def _flush(box: synth.Box, depth: np.ndarray, distance: float = 0.01) -> float:
    pts = synth.box_points(box.extent)
    surface = icp.model_surface(pts)
    return outline.flush(pts, outline.point_spacing(surface.points, surface.tree), float(np.linalg.norm(box.extent)),
                         box.R, box.t, K, depth, distance)


def _board() -> synth.Box:
    """A board whose front face is the box's front face, wider than the box all round."""
    return synth.Box(np.array([0.3, 0.3, 0.01]), np.eye(3), np.array([0.0, 0.0, FRONT_Z + 0.005]))


def test_a_box_in_front_of_the_background_has_a_depth_edge_all_round():
    for box in (synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT), FACE_ON):
        assert _flush(box, _depth([box])) < 0.05


def test_a_face_laid_in_a_larger_surface_is_flush_all_round():
    depth = _depth([_board()])  # the box is not there: only the board's plane
    assert _flush(FACE_ON, depth) > 0.95
    # the box itself, flush with the board, looks the same to depth
    assert _flush(FACE_ON, _depth([FACE_ON, _board()])) > 0.95


def test_the_figure_widens_with_the_inlier_distance():
    # the box 3 cm proud of the board: flush within 2 x 2 cm, not within 2 x 1 cm
    proud = synth.Box(np.array([0.3, 0.3, 0.01]), np.eye(3), np.array([0.0, 0.0, FRONT_Z + 0.035]))
    depth = _depth([FACE_ON, proud])
    assert _flush(FACE_ON, depth, 0.01) < 0.05 and _flush(FACE_ON, depth, 0.02) > 0.95


def test_no_ring_pixel_with_depth_gives_zero():
    assert _flush(FACE_ON, np.zeros((480, 640))) == 0.0
    far_off = synth.Box(synth.EXTENT, np.eye(3), np.array([5.0, 0.0, 0.5]))  # projects outside the frame
    assert _flush(far_off, _depth([FACE_ON])) == 0.0


def test_the_thinnest_principal_extent_is_the_least_side():
    pts = synth.box_points(np.array([0.2, 0.1, 0.02]))
    turned = geometry.transform(pts, synth.R_DEFAULT, np.zeros(3))
    assert geometry.principal_extents(turned)[-1] == pytest.approx(0.02, abs=1e-6)


def test_a_pose_flush_with_a_surface_is_not_ok(tmp_path):
    b = load_bundle(synth.make_bundle(tmp_path / "b", [FACE_ON]))
    alone = _depth([FACE_ON]).astype(np.float32)
    flush = _depth([FACE_ON, _board()]).astype(np.float32)
    rgb = synth.render([FACE_ON])[0]
    est = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9))
    r = est.estimate(rgb, alone, K)[0]
    assert r.status == "ok" and r.flush < 0.1
    r = est.estimate(rgb, flush, K)[0]
    assert np.linalg.norm(r.t - FACE_ON.t) < 0.005  # right, but depth cannot tell it from the board
    assert r.status == "low_confidence" and "of its outline" in r.reason and r.flush > 0.6
    off = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9, ok_max_flush=1.0)).estimate(rgb, flush, K)[0]
    assert off.status == "ok" and off.flush is None


def test_a_thin_part_is_not_checked(tmp_path):
    plate = synth.Box(np.array([0.08, 0.06, 0.02]), np.eye(3), np.array([0.01, -0.005, 0.5]))
    board = synth.Box(np.array([0.3, 0.3, 0.01]), np.eye(3), np.array([0.0, 0.0, 0.49 + 0.005]))
    b = load_bundle(synth.make_bundle(tmp_path / "b", [plate]))
    est = Estimator([b], EstimatorConfig(threads=1, min_confidence=0.9))
    assert not est.objects[0].stands_off  # 2 cm < 2 x the 2 x 1 cm tolerance
    r = est.estimate(synth.render([plate])[0], _depth([plate, board]).astype(np.float32), K)[0]
    assert r.status == "ok" and r.flush is None
