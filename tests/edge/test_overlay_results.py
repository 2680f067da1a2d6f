import numpy as np

from edge import geometry, overlay
from tests.support import synthetic as synth
from edge.results import HEADER, ResultsWriter, format_row, read_results

BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)


def test_overlay_draws_estimate_and_gt_where_the_object_projects(tmp_path):
    rgb, _, masks = synth.render([BOX])
    pts = synth.box_points()
    t_off = BOX.t + np.array([0.03, 0.0, 0.0])
    img = overlay.draw(rgb, synth.K_DEFAULT, [
        {"R": BOX.R, "t": BOX.t, "model_points": pts, "kind": "gt", "label": "gt"},
        {"R": BOX.R, "t": t_off, "model_points": pts, "kind": "est", "label": "est"}])
    assert img.shape == rgb.shape and img.dtype == np.uint8
    green = np.all(img == overlay.EST_COLOUR, axis=-1)
    blue = np.all(img == overlay.GT_COLOUR, axis=-1)
    assert green.sum() > 200 and blue.sum() > 100
    # GT box lines lie on the projected GT box: near its projected corners' hull
    uv = geometry.project(geometry.transform(overlay.box_corners(pts), BOX.R, BOX.t), synth.K_DEFAULT)
    v, u = np.nonzero(blue[45:])  # skip the label text rows
    assert u.min() >= uv[:, 0].min() - 3 and u.max() <= uv[:, 0].max() + 3
    # the estimate is shifted right by 3 cm: its lines reach further right than the GT's
    vg, ug = np.nonzero(green[45:])
    assert ug.max() > u.max() + 10
    p = overlay.write(tmp_path / "o.png", rgb, synth.K_DEFAULT, [])
    assert p.stat().st_size > 0


def test_results_rows_round_trip_in_bop_units(tmp_path):
    R = synth.rotation(0.1, 0.2, 0.3)
    t = np.array([0.01, -0.02, 0.75])
    row = format_row(2, 7, 5, 0.875, R, t, 0.0312)
    assert row[5].split() == ["10.0000", "-20.0000", "750.0000"]  # millimetres
    with ResultsWriter(tmp_path / "r.csv") as w:
        w.add(2, 7, 5, 0.875, R, t, 0.0312)
        w.add(2, 8, 5, 0.5, np.eye(3), t, 0.03)
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0] == ",".join(HEADER) and len(lines) == 3
    rows = read_results(tmp_path / "r.csv")
    np.testing.assert_allclose(rows[0]["R"], R, atol=1e-8)
    np.testing.assert_allclose(rows[0]["t"], t, atol=1e-7)
    assert (rows[1]["im_id"], rows[1]["obj_id"], rows[1]["score"]) == (8, 5, 0.5)
