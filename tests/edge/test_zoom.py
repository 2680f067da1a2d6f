import json

import numpy as np
import pytest

from edge import metrics, register
from tests.support import synthetic as synth
from edge.bundle import BundleError, InputSpec, ZoomSpec, load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig
from edge.geometry import backproject
from edge.infer import output_to_frame_pixels, scale_intrinsics
from edge.zoom import Window, object_side, preprocess_window, zoom_window

SPEC = InputSpec(320, 256, 320, 240, "RGB", (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
ZOOM = ZoomSpec(52.0, 2.0)
K = synth.K_DEFAULT


def _mask(x0, y0, side):
    m = np.zeros((240, 320), bool)
    m[y0:y0 + side, x0:x0 + side // 2] = True
    return m


def test_object_side():
    assert object_side(np.zeros((4, 4), bool)) == 0
    assert object_side(_mask(10, 20, 30)) == 30


def test_zoom_factor_and_when_there_is_none():
    w = zoom_window(_mask(100, 100, 26), (480, 640), SPEC, ZOOM)
    assert w.zoom == pytest.approx(2.0) and w.sx == pytest.approx(1.0)
    assert zoom_window(_mask(100, 100, 13), (480, 640), SPEC, ZOOM).zoom == 2.0  # clamped to max_zoom
    assert zoom_window(_mask(100, 100, 40), (480, 640), SPEC, ZOOM).zoom == pytest.approx(1.3)
    assert zoom_window(_mask(100, 100, 50), (480, 640), SPEC, ZOOM) is None  # 1.04 < 1.1: not worth a pass
    assert zoom_window(np.zeros((240, 320), bool), (480, 640), SPEC, ZOOM) is None


def test_window_is_centred_on_the_object():
    m = _mask(40, 60, 20)
    w = zoom_window(m, (480, 640), SPEC, ZOOM)
    ys, xs = np.nonzero(m)
    # the box centre, in frame pixels, lands on the grid centre
    cx = ((xs.min() + xs.max()) / 2 + 0.5) * 2 - 0.5
    cy = ((ys.min() + ys.max()) / 2 + 0.5) * 2 - 0.5
    u, v = w.affine @ np.array([cx, cy, 1.0])
    assert u == pytest.approx((320 - 1) / 2) and v == pytest.approx((240 - 1) / 2)


def test_whole_frame_window_matches_the_first_pass_grid():
    sx = 320 / 640
    w = Window(sx, sx, sx / 2 - 0.5, sx / 2 - 0.5, 240, 320)
    rows, cols, inside = w.frame_pixels((480, 640))
    r0, c0 = output_to_frame_pixels((240, 320), (480, 640))
    assert np.array_equal(rows, r0) and np.array_equal(cols, c0) and inside.all()
    assert np.allclose(w.intrinsics(K), scale_intrinsics(K, (240, 320), (480, 640)))


def test_grid_pixels_back_project_like_their_frame_pixels():
    w = zoom_window(_mask(30, 40, 18), (480, 640), SPEC, ZOOM)
    rows, cols, inside = w.frame_pixels((480, 640))
    depth = np.full((480, 640), 0.7, np.float32)
    Kw = w.intrinsics(K)
    m = np.zeros((240, 320), bool)
    m[::37, ::41] = True
    m &= inside
    pts_grid, pix = backproject(np.where(inside, depth[rows][:, cols], 0), Kw, m)
    # the same rays from the frame pixels' exact (fractional) positions
    u = (pix[:, 0] - w.bx) / w.sx
    v = (pix[:, 1] - w.by) / w.sy
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1) * 0.7
    assert np.abs(pts_grid - ray).max() < 1e-6


def test_preprocess_window_magnifies_and_pads_with_zero():
    img = np.zeros((480, 640, 3), np.uint8)
    img[200:220, 300:310] = 255  # a 10x20 px white patch
    m = np.zeros((240, 320), bool)
    m[100:110, 150:155] = True  # where the first pass saw it
    w = zoom_window(m, (480, 640), SPEC, ZoomSpec(20.0, 2.0))
    x = preprocess_window(img, SPEC, w)
    assert x.shape == (1, 3, 256, 320) and np.all(x[:, :, 240:] == 0)
    white = x[0, 0] > 1.0
    ys, xs = np.nonzero(white)
    assert 19 <= ys.max() - ys.min() + 1 <= 21 and 9 <= xs.max() - xs.min() + 1 <= 11  # 2x the 1st grid
    # grid pixels beyond the frame are the mean colour, 0 after normalisation
    corner = zoom_window(_mask(0, 0, 10), (480, 640), SPEC, ZOOM)
    xc = preprocess_window(img, SPEC, corner)
    assert np.abs(xc[0, :, 0, 0]).max() < 1e-6


def _far_box():
    return synth.Box(synth.EXTENT * 0.6, synth.R_DEFAULT, np.array([0.03, -0.02, 0.85]))  # ~20 px at 320x240


@pytest.fixture(scope="module")
def coded(tmp_path_factory):
    box = _far_box()
    rgb, depth = synth.radius_coded_frame([box], 0, K, synth.keypoints_of(box.extent))
    return box, rgb, depth.astype(np.float32) / 1000


def test_decoder_bundle_recovers_the_pose_with_and_without_zoom(tmp_path, coded):
    box, rgb, depth = coded
    zoomed = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    plain = load_bundle(synth.make_decoder_bundle(tmp_path / "p", box))
    rz = Estimator([zoomed], EstimatorConfig(threads=1)).estimate(rgb, depth, K)[0]
    rp = Estimator([plain], EstimatorConfig(threads=1)).estimate(rgb, depth, K)[0]
    # the 20 px first-pass view mixes edge pixels with the background: pose, but under 98% agreement
    assert rz.status == OK and rp.has_pose
    assert rz.zoom > 1.5 and rp.zoom == 1.0
    assert rz.n_points > 3 * rp.n_points  # the magnified grid sees the far box with ~z^2 the pixels
    add_z = metrics.add(rz.R, rz.t, box.R, box.t, zoomed.model_points)
    add_p = metrics.add(rp.R, rp.t, box.R, box.t, plain.model_points)
    # measured: 0.03 mm zoomed, 1.1 mm on the 20 px first-pass view
    assert add_z < 0.005 * zoomed.diameter and add_z < add_p
    # without the first-pass pose to compare with, the zoomed one is taken as it is
    only = Estimator([zoomed], EstimatorConfig(threads=1, zoom_keep_best=False)).estimate(rgb, depth, K)[0]
    assert only.zoom == rz.zoom and np.allclose(only.t, rz.t)
    # and the config can switch it off
    off = Estimator([zoomed], EstimatorConfig(threads=1, zoom="off")).estimate(rgb, depth, K)[0]
    assert off.zoom == 1.0 and off.n_points == rp.n_points


def test_auto_zoom_looks_closer_only_at_a_pose_that_is_not_ok(tmp_path, coded):
    box, rgb, depth = coded
    zoomed = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    plain = Estimator([zoomed], EstimatorConfig(threads=1, zoom="off")).estimate(rgb, depth, K)[0]
    # with an ok threshold the first pass's refined pose passes, auto keeps it and runs no zoom pass
    trusting = dict(threads=1, min_confidence=0.5, ok_min_coverage=0.0, ok_min_visible=0.0)
    auto = Estimator([zoomed], EstimatorConfig(zoom="auto", **trusting)).estimate(rgb, depth, K)[0]
    always = Estimator([zoomed], EstimatorConfig(zoom="always", **trusting)).estimate(rgb, depth, K)[0]
    assert auto.status == OK and auto.zoom == 1.0 and auto.n_points == plain.n_points
    assert always.zoom > 1.5 and always.n_points > 3 * plain.n_points
    assert metrics.add(auto.R, auto.t, box.R, box.t, zoomed.model_points) < 0.05 * zoomed.diameter
    # at the bundle's threshold the first pass is not ok (20 px of edge pixels), so auto zooms
    strict = Estimator([zoomed], EstimatorConfig(threads=1, zoom="auto")).estimate(rgb, depth, K)[0]
    assert strict.zoom > 1.5
    with pytest.raises(ValueError, match="zoom must be one of auto, always, off"):
        Estimator([zoomed], EstimatorConfig(zoom=True))


def test_auto_zoom_registers_nothing_to_check_an_object_with_no_threshold(tmp_path, coded, monkeypatch):
    # the bundle's ok threshold was not reached (inf): no pose can be ok, so auto zooms without
    # registering the first pass's pose for the ok check, and returns the same pose
    box, rgb, depth = coded
    zoomed = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    calls = []
    real = register.register
    monkeypatch.setattr(register, "register", lambda *a, **k: calls.append(1) or real(*a, **k))
    strict = Estimator([zoomed], EstimatorConfig(threads=1, min_confidence=1.0)).estimate(rgb, depth, K)[0]
    n_strict = len(calls)
    calls.clear()
    none = Estimator([zoomed], EstimatorConfig(threads=1, min_confidence=float("inf"))).estimate(rgb, depth, K)[0]
    assert none.status == "low_confidence" and "not reached" in none.reason
    assert none.zoom == strict.zoom > 1.5 and np.allclose(none.t, strict.t) and np.allclose(none.R, strict.R)
    assert len(calls) == n_strict - 1 >= 1


def test_zoomed_pose_goes_through_icp(tmp_path, coded):
    box, rgb, depth = coded
    b = load_bundle(synth.make_decoder_bundle(tmp_path / "z", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    r = Estimator([b], EstimatorConfig(threads=1, icp=True)).estimate(rgb, depth, K)[0]
    assert r.status == OK and r.zoom > 1.5
    assert metrics.add(r.R, r.t, box.R, box.t, b.model_points) < 0.02 * b.diameter


@pytest.mark.parametrize("zoom, why", [({"object_px": -1, "max_zoom": 2}, "object_px"),
                                       ({"object_px": 50, "max_zoom": 0.5}, "max_zoom"),
                                       ({"object_px": 50}, "max_zoom"), ([50, 2], "zoom must be")])
def test_bad_zoom_section_is_refused(tmp_path, zoom, why):
    d = synth.make_decoder_bundle(tmp_path / "b", _far_box())
    m = json.loads((d / "manifest.json").read_text())
    m["zoom"] = zoom
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=why):
        load_bundle(d)


def test_preprocess_window_adds_the_windows_normals_for_rgbn():
    from dataclasses import replace

    from edge.geometry import depth_normals

    spec = replace(SPEC, channels="rgbn")
    img = np.zeros((480, 640, 3), np.uint8)
    v, u = np.mgrid[0:480, 0:640]
    depth = (0.6 + 0.0004 * u).astype(np.float32)  # a plane tilted about the y axis
    w = zoom_window(_mask(2, 100, 20), (480, 640), spec, ZOOM)  # reaches past the left border
    x = preprocess_window(img, spec, w, depth_m=depth, K=K)
    assert x.shape == (1, 6, 256, 320)
    np.testing.assert_array_equal(x[:, :3], preprocess_window(img, SPEC, w))
    rows, cols, inside = w.frame_pixels(depth.shape)
    want = depth_normals(np.where(inside, depth[rows][:, cols], 0), w.intrinsics(K))
    np.testing.assert_array_equal(x[0, 3:, :240], want.transpose(2, 0, 1))
    assert not inside.all() and not x[0, 3:, :240][:, ~inside].any()  # 0 outside the frame, like the padding
    assert np.all(x[0, 3:, 240:] == 0)
    inner = np.zeros_like(inside)  # grid pixels whose 4 neighbours are in the frame too
    inner[1:-1, 1:-1] = inside[1:-1, 1:-1] & inside[:-2, 1:-1] & inside[2:, 1:-1] & inside[1:-1, :-2] & inside[1:-1, 2:]
    assert inner.sum() > 0.9 * inside.sum() and np.all(x[0, 5, :240][inner] < -0.5)
    with pytest.raises(ValueError, match="depth_m and K"):
        preprocess_window(img, spec, w)


def test_grid_side_is_twice_the_zoomed_object_in_multiples_of_32():
    from edge.zoom import grid_side

    assert grid_side(ZoomSpec(52.0, 2.0), SPEC) == 128
    assert grid_side(ZoomSpec(64.0, 2.0), SPEC) == 128
    assert grid_side(ZoomSpec(65.0, 2.0), SPEC) == 160
    assert grid_side(ZoomSpec(200.0, 2.0), SPEC) == 224  # never beyond the first pass's 240 rows
    w = zoom_window(_mask(40, 60, 20), (480, 640), SPEC, ZOOM, grid=128)
    assert (w.h, w.w) == (128, 128)
    full = zoom_window(_mask(40, 60, 20), (480, 640), SPEC, ZOOM)
    # the same magnification and the same frame pixel at the grid centre
    assert (w.sx, w.sy, w.zoom) == (full.sx, full.sy, full.zoom)
    c = np.linalg.solve(np.vstack([full.affine, [0, 0, 1]]), [159.5, 119.5, 1])
    assert np.allclose(w.affine @ c, [63.5, 63.5])
    x = preprocess_window(np.zeros((480, 640, 3), np.uint8), SPEC, w)
    assert x.shape == (1, 3, 128, 128)


def test_a_network_of_any_grid_zooms_through_a_small_grid(tmp_path, coded, monkeypatch):
    """Same pose as the whole-grid zoom of the same network, from a 128x128 second pass."""
    from edge import infer

    box, rgb, depth = coded
    zoom = {"object_px": 52, "max_zoom": 2.0}
    static = load_bundle(synth.make_decoder_bundle(tmp_path / "s", box, zoom=zoom))
    dynamic = load_bundle(synth.make_decoder_bundle(tmp_path / "d", box, zoom=zoom, dynamic=True))
    shapes = []
    run = infer.NetworkSession.run
    monkeypatch.setattr(infer.NetworkSession, "run", lambda self, x, *a, **k: shapes.append(x.shape[2:]) or
                        run(self, x, *a, **k))
    rs = Estimator([static], EstimatorConfig(threads=1)).estimate(rgb, depth, K)[0]
    assert shapes == [(256, 320), (256, 320)]
    shapes.clear()
    est = Estimator([dynamic], EstimatorConfig(threads=1))
    assert est.objects[0].networks.dynamic
    rd = est.estimate(rgb, depth, K)[0]
    assert shapes == [(256, 320), (128, 128)]
    assert rd.status == OK and rd.zoom == rs.zoom > 1.5
    # the far box fits the small grid whole: the same pixels, the same pose
    assert rd.n_points == rs.n_points
    assert np.allclose(rd.t, rs.t, atol=1e-4) and metrics.add(rd.R, rd.t, box.R, box.t, dynamic.model_points) < \
        0.005 * dynamic.diameter


def test_search_spec_and_the_window_after_a_smaller_first_pass():
    from edge.zoom import search_spec

    s = search_spec(SPEC, 0.5)
    assert (s.resize_width, s.resize_height, s.width, s.height) == (160, 120, 160, 128)
    assert search_spec(SPEC, 1.0) is SPEC
    with pytest.raises(ValueError, match="search scale"):
        search_spec(SPEC, 0.0)
    # the same object seen on the half grid: the same window as on the whole one
    m_full = _mask(100, 100, 26)
    m_half = np.zeros((120, 160), bool)
    m_half[50:63, 50:56] = True  # 13 px tall: 26 on the bundle's grid
    full = zoom_window(m_full, (480, 640), SPEC, ZOOM, grid=128)
    half = zoom_window(m_half, (480, 640), s, ZOOM, grid=128, scale=0.5)
    assert half.zoom == pytest.approx(full.zoom) == pytest.approx(2.0)
    assert half.sx == pytest.approx(full.sx) and (half.h, half.w) == (128, 128)
    # a large object: never skipped after a search pass, looked at below x1
    big = np.zeros((120, 160), bool)
    big[10:50, 10:50] = True  # 80 px on the bundle's grid
    w = zoom_window(big, (480, 640), s, ZOOM, grid=128, scale=0.5)
    assert w is not None and w.zoom == pytest.approx(52 / 80)
    assert zoom_window(_mask(100, 100, 80), (480, 640), SPEC, ZOOM, grid=128) is None


def test_a_half_grid_first_pass_finds_the_object_and_the_zoom_poses_it(tmp_path, coded, monkeypatch):
    from edge import infer

    box, rgb, depth = coded
    b = load_bundle(synth.make_decoder_bundle(tmp_path / "d", box, zoom={"object_px": 52, "max_zoom": 2.0},
                                              dynamic=True))
    shapes = []
    run = infer.NetworkSession.run
    monkeypatch.setattr(infer.NetworkSession, "run", lambda self, x, *a, **k: shapes.append(x.shape[2:]) or
                        run(self, x, *a, **k))
    full = Estimator([b], EstimatorConfig(threads=1)).estimate(rgb, depth, K)[0]
    shapes.clear()
    half = Estimator([b], EstimatorConfig(threads=1, search_scale=0.5)).estimate(rgb, depth, K)[0]
    assert shapes == [(128, 160), (128, 128)]
    assert half.status == OK and half.zoom == pytest.approx(full.zoom, rel=0.1)
    assert metrics.add(half.R, half.t, box.R, box.t, b.model_points) < 0.005 * b.diameter
    with pytest.raises(ValueError, match="search_scale"):
        Estimator([b], EstimatorConfig(search_scale=1.5))
    # a network of one grid size ignores it
    static = load_bundle(synth.make_decoder_bundle(tmp_path / "s", box, zoom={"object_px": 52, "max_zoom": 2.0}))
    shapes.clear()
    Estimator([static], EstimatorConfig(threads=1, search_scale=0.5)).estimate(rgb, depth, K)
    assert shapes == [(256, 320), (256, 320)]


def test_preprocess_window_adds_the_windows_scale_for_rgbns():
    from dataclasses import replace

    from edge.geometry import depth_scale

    img = np.zeros((480, 640, 3), np.uint8)
    depth = np.full((480, 640), 0.6, np.float32)
    w = zoom_window(_mask(2, 100, 20), (480, 640), SPEC, ZOOM)
    x = preprocess_window(img, replace(SPEC, channels="rgbns"), w, depth_m=depth, K=K)
    assert x.shape == (1, 7, 256, 320)
    np.testing.assert_array_equal(x[:, :6], preprocess_window(img, replace(SPEC, channels="rgbn"), w,
                                                              depth_m=depth, K=K))
    rows, cols, inside = w.frame_pixels(depth.shape)
    np.testing.assert_array_equal(x[0, 6, :240], depth_scale(np.where(inside, 0.6, 0).astype(np.float32),
                                                             w.intrinsics(K))[..., 0])
    # the zoom magnifies: a grid pixel spans fewer millimetres than on the first pass's grid
    first = depth_scale(depth[::2, ::2], K / np.array([[2], [2], [1]]))[0, 0, 0]
    assert x[0, 6, 120, 160] < first - 0.5


def test_the_whole_frame_at_a_windows_scale():
    from edge.zoom import whole_frame

    w = zoom_window(_mask(100, 100, 26), (480, 640), SPEC, ZOOM)  # sx = 1: the frame's own pixels
    f = whole_frame(w, (480, 640))
    assert (f.h, f.w, f.sx, f.sy, f.zoom) == (480, 640, w.sx, w.sy, w.zoom)
    rows, cols, inside = f.frame_pixels((480, 640))
    assert inside.all() and np.array_equal(rows, np.arange(480)) and np.array_equal(cols, np.arange(640))
    np.testing.assert_allclose(f.intrinsics(K), K)
    half = Window(0.5, 0.5, 0.0, 0.0, 10, 10, 1.0)  # the first pass's convention at half scale
    np.testing.assert_allclose(whole_frame(half, (480, 640)).intrinsics(K), scale_intrinsics(K, (240, 320), (480, 640)))
    # sampled: the frame itself at scale 1 (no copy), its nearest pixels at another
    img = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    assert f.sample(img) is img
    small = whole_frame(Window(0.5, 0.5, 0.0, 0.0, 10, 10, 1.0), (480, 640))
    rows, cols = output_to_frame_pixels((240, 320), (480, 640))
    assert np.array_equal(small.sample(img), img[rows][:, cols])


def test_a_pose_reaching_out_of_the_window_is_judged_on_the_whole_frame():
    """The blob's points lie in the window only; the pose's surface goes on beyond it. On the
    window's grid the pose looks fully explained; on the whole frame (what the zoom pass's poses
    are judged on) the part out of the window is seen and unexplained."""
    from edge import candidates, icp
    from edge.zoom import whole_frame

    box = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)
    rgb, depth_mm, masks = synth.render([box])
    depth = depth_mm.astype(np.float32) / 1000
    surface = icp.model_surface(synth.box_points(synth.EXTENT))
    ys, xs = np.nonzero(masks[0])
    x_mid = int(np.median(xs))
    w = Window(1.0, 1.0, -(x_mid - 128.0), -(int(ys.mean()) - 64.0), 128, 128, 2.0)  # its right edge halves the box
    rows, cols, inside = w.frame_pixels(depth.shape)
    d_win = np.where(inside, depth[rows][:, cols], 0)
    seg = masks[0][rows][:, cols] & inside
    points, _ = backproject(d_win, w.intrinsics(K), seg)
    c_win, v_win = candidates.coverage(points, surface, box.R, box.t, w.intrinsics(K), d_win, 0.01)
    f = whole_frame(w, depth.shape)
    fr, fc, _ = f.frame_pixels(depth.shape)
    c_all, v_all = candidates.coverage(points, surface, box.R, box.t, f.intrinsics(K), depth[fr][:, fc], 0.01)
    assert c_win > 0.95 and v_win > 0.95  # inside the window: all explained and in view
    assert v_all > 0.95 and c_all < 0.75  # the whole frame: in view, but half of it not explained by the blob
