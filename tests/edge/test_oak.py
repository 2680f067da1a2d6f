"""The live path without a camera: host-only DepthAI pipeline (Sync on host)
fed with synthetic ImgFrames (BGR888i colour + RAW16 depth) into the estimator."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.support import synthetic as synth
from edge import metrics
from edge.sinks import format_results
from edge.bundle import load_bundle
from edge.estimator import OK, Estimator, EstimatorConfig

oak = pytest.importorskip("edge.sources.oak")

BOX = synth.Box(synth.EXTENT, synth.R_DEFAULT, synth.T_DEFAULT)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(synth.make_bundle(tmp_path_factory.mktemp("oak") / "box"))


def test_synthetic_imgframes_through_sync_give_poses(bundle):
    rgb, depth, _ = synth.render([BOX])
    est = Estimator([bundle], EstimatorConfig(threads=1))
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=1.0)
    poses = []
    with src:
        for seq in range(3):
            src.send(seq, 10.0 + seq / 15, rgb, depth)
            f = src.next_frame(timeout_s=3.0)
            assert f is not None and f.seq == seq
            np.testing.assert_array_equal(f.rgb, rgb)  # BGR888i round trip back to RGB
            np.testing.assert_array_equal(f.depth_raw, depth)
            (r,) = est.estimate(f.rgb, f.depth_m(), f.K)
            assert r.status == OK, r.reason
            poses.append(metrics.add(r.R, r.t, BOX.R, BOX.t, bundle.model_points))
            assert f"frame {seq}: obj 1 ok" in format_results(f.seq, [r])
    assert max(poses) < 0.02 * bundle.diameter


def test_latest_frame_wins(bundle):
    rgb, depth, _ = synth.render([BOX])
    src = oak.OakSource.host_only(synth.K_DEFAULT)
    with src:
        for seq in range(5):
            src.send(seq, 20.0 + seq / 15, rgb, depth)
        time.sleep(0.5)
        f = src.next_frame(timeout_s=3.0)
        assert f is not None and f.seq == 4  # the queue keeps only the newest group
        assert src.next_frame(timeout_s=0.3) is None


def test_stream_that_stops_raises_within_the_timeout():
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=0.5)
    t0 = time.perf_counter()
    with src, pytest.raises(oak.OakError, match="no synchronised frame"):
        for _ in src.frames():
            pass
    assert time.perf_counter() - t0 < 5


def test_mismatched_depth_is_a_clear_error(bundle):
    rgb, depth, _ = synth.render([BOX])
    src = oak.OakSource.host_only(synth.K_DEFAULT)
    with src:
        src.send(0, 30.0, rgb, depth[:240])
        with pytest.raises(oak.OakError, match="not aligned"):
            src.next_frame(timeout_s=3.0)


def test_record_writes_live_frames_as_a_bop_scene(tmp_path, bundle):
    bop = pytest.importorskip("edge.sources.bop_scene")
    from edge.record import record

    rgb, depth, _ = synth.render([BOX])
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=1.0)
    writer = bop.SceneWriter(tmp_path / "rec", 1)

    def frames():
        for seq in range(3):
            src.send(seq, 40.0 + seq / 15, rgb, depth)
            yield src.next_frame(timeout_s=3.0)

    with src:
        assert record(frames(), writer) == 3
    writer.close()
    got = list(bop.read_scene(tmp_path / "rec"))
    assert len(got) == 3 and all(isinstance(f, bop.Frame) for f in got)
    np.testing.assert_array_equal(got[0].depth_raw, depth)
    np.testing.assert_array_equal(got[2].rgb, rgb)
    np.testing.assert_allclose(got[0].K, synth.K_DEFAULT)


def test_run_without_a_camera_fails_clearly_and_fast(tmp_path, bundle):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "edge.cli", "run", "--bundle", str(bundle.root)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 3, p.stderr
    assert "no OAK camera found" in p.stderr
    assert time.perf_counter() - t0 < 20


def test_live_loop_streams_poses_to_the_controller(bundle):
    """Host-only pipeline -> estimator -> PoseStreamer -> pty -> C decoder, as `run` does."""
    pty_link = pytest.importorskip("firmware_bridge.pty_link")
    if not pty_link.DECODER_PATH.exists():
        pytest.skip("C pose_decoder not built (make c)")
    import threading

    from edge.loop import run_frames
    from edge.sinks import SerialSink, Summary

    rgb, depth, _ = synth.render([BOX])
    est = Estimator([bundle], EstimatorConfig(threads=1))
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=1.0)
    stop = threading.Event()

    def camera():  # a 15 fps camera in its own thread
        for seq in range(4):
            src.send(seq, 50.0 + seq / 15, rgb, depth)
            time.sleep(1 / 15)

    with pty_link.PtyLink() as link, src:
        serial = SerialSink(link.port)
        cam = threading.Thread(target=camera)
        cam.start()
        s = Summary([bundle])
        run_frames(src.frames(stop), est, [serial, s], stop, limit=3, score=False)
        cam.join()
        serial.close()
        got = link.wait_for(lambda m: m["type"] == "POSE", 3, timeout=5)
    assert s.frames == 3 and s.statuses["ok"] == 3
    assert len(got) == 3 and all(m["obj_id"] == 1 and m["status"] == 0 for m in got)
    np.testing.assert_allclose(got[0]["t"], BOX.t, atol=0.003)
    assert [m["frame_seq"] for m in got] == sorted(m["frame_seq"] for m in got)


def test_aligned_but_smaller_depth_is_scaled_to_the_colour_size(bundle):
    rgb, depth, _ = synth.render([BOX])
    src = oak.OakSource.host_only(synth.K_DEFAULT)
    with src:
        src.send(0, 60.0, rgb, depth[::2, ::2].copy())
        f = src.next_frame(timeout_s=3.0)
    assert f.depth_raw.shape == (480, 640)
    np.testing.assert_array_equal(f.depth_raw[::2, ::2], depth[::2, ::2])
    (r,) = Estimator([bundle], EstimatorConfig(threads=1)).estimate(f.rgb, f.depth_m(), f.K)
    assert r.status == OK and metrics.add(r.R, r.t, BOX.R, BOX.t, bundle.model_points) < 0.02 * bundle.diameter


def test_record_without_a_camera_fails_clearly(tmp_path):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    p = subprocess.run([sys.executable, "-m", "edge.cli", "record", str(tmp_path / "rec")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 3 and "no OAK camera found" in p.stderr
    assert not (tmp_path / "rec").exists()  # nothing half-written
