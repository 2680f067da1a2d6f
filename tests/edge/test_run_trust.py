"""The replay CLI as a careless or hostile user drives it: outputs that would overwrite inputs,
outputs that cannot be written, a serial port that never opens, frames that all fail, frames
that block, signals. Each gets a one-line refusal before start or a distinct exit code
(edge.exitcodes), and an interrupted run still leaves a valid CSV and summary."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edge.exitcodes import ExitCode, run_exit_code
from edge.loop import LoopOutcome
from edge.results import read_results
from tests.support import synthetic as synth
from tests.support.scenes import write_box_scene

bop = pytest.importorskip("edge.sources.bop_scene")
ROOT = Path(__file__).resolve().parents[2]


def write_scene(root: Path, n: int = 3) -> Path:
    return write_box_scene(root, n)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return synth.make_bundle(tmp_path_factory.mktemp("tb") / "box")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("ts") / "000001")


def _env():
    return dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "edge.cli", *map(str, args)], capture_output=True, text=True,
                          env=_env(), timeout=timeout, cwd=ROOT)


def _replay(scene, bundle_dir, *args):
    return _cli("replay", scene, "--bundle", bundle_dir, "--threads", "1", "--no-progress", *args)


def _summary(p) -> dict:
    return json.loads(p.stdout.strip().splitlines()[-1])


def _refused(p, *words):
    assert p.returncode == ExitCode.REFUSED, (p.returncode, p.stderr)
    err = [x for x in p.stderr.strip().splitlines() if x.startswith("rcvpose-edge")]
    assert len(err) == 1, p.stderr  # one line
    for w in words:
        assert w in err[0], err[0]
    assert p.stdout.strip() == ""  # refused before the first frame


# -- outputs never overwrite an input -------------------------------------------------------

def test_results_onto_the_bundle_manifest_is_refused(scene, bundle_dir):
    before = (bundle_dir / "manifest.json").read_bytes()
    p = _replay(scene, bundle_dir, "--results", bundle_dir / "manifest.json", "--overwrite")
    _refused(p, "--results", "input folder")
    assert (bundle_dir / "manifest.json").read_bytes() == before


def test_results_onto_the_scene_gt_is_refused(scene, bundle_dir):
    before = (scene / "scene_gt.json").read_bytes()
    p = _replay(scene, bundle_dir, "--results", scene / "scene_gt.json", "--overwrite")
    _refused(p, "--results", str(scene.resolve()))
    assert (scene / "scene_gt.json").read_bytes() == before


def test_an_existing_results_file_needs_overwrite(scene, bundle_dir, tmp_path):
    out = tmp_path / "r.csv"
    out.write_text("precious\n")
    _refused(_replay(scene, bundle_dir, "--results", out), "exists", "--overwrite")
    assert out.read_text() == "precious\n"
    p = _replay(scene, bundle_dir, "--results", out, "--overwrite")
    assert p.returncode == 0, p.stderr
    assert len(read_results(out)) == 3


def test_results_that_is_a_folder_is_refused(scene, bundle_dir, tmp_path):
    _refused(_replay(scene, bundle_dir, "--results", tmp_path), "is a folder")


def test_overlays_that_cannot_be_written_are_refused(scene, bundle_dir, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _refused(_replay(scene, bundle_dir, "--overlays", f / "ov"), "--overlays", "not a folder")
    _refused(_replay(scene, bundle_dir, "--overlays", "/proc/rcvpose-overlays"), "--overlays")
    _refused(_replay(scene, bundle_dir, "--overlays", scene / "ov"), "input folder")


# -- serial ---------------------------------------------------------------------------------

def test_a_serial_port_that_does_not_exist_is_refused(scene, bundle_dir, tmp_path):
    _refused(_replay(scene, bundle_dir, "--serial", tmp_path / "ttyACM9"), "--serial", "no such device")


def test_a_serial_port_that_never_opens_exits_5(scene, bundle_dir):
    # /dev/null is a character device, but not a tty: pyserial never opens it
    p = _replay(scene, bundle_dir, "--serial", "/dev/null")
    assert p.returncode == ExitCode.SERIAL_UNDELIVERED, p.stderr
    assert "nothing was delivered to the serial port /dev/null" in p.stderr
    assert _summary(p)["exit_code"] == 5 and _summary(p)["frames"] == 3


# -- frames ---------------------------------------------------------------------------------

def test_every_frame_unreadable_exits_3(tmp_path, bundle_dir):
    s = write_scene(tmp_path / "000001")
    for f in (s / "depth").iterdir():
        f.unlink()
    p = _replay(s, bundle_dir)
    assert p.returncode == ExitCode.NO_FRAMES, p.stderr
    d = _summary(p)
    assert d["frames"] == 3 and d["errors"] == 3 and d["exit_code"] == 3
    assert p.stderr.count("frame failed:") == 3  # each reported as it happened


def test_some_frames_failed_exits_4_unless_allowed(tmp_path, bundle_dir):
    s = write_scene(tmp_path / "000001")
    sorted((s / "depth").iterdir())[1].unlink()
    p = _replay(s, bundle_dir)
    assert p.returncode == ExitCode.FRAMES_FAILED, p.stderr
    assert "1 of 3 frames failed" in p.stderr
    assert _replay(s, bundle_dir, "--max-failed", "0.5").returncode == 0


def test_a_blocking_frame_file_does_not_hang_and_sigint_stops(tmp_path, bundle_dir):
    s = write_scene(tmp_path / "000001", n=3)
    rgb = sorted((s / "rgb").iterdir())[1]
    rgb.unlink()
    os.mkfifo(rgb)  # opening it for reading would block forever
    p = subprocess.Popen([sys.executable, "-m", "edge.cli", "replay", str(s), "--bundle", str(bundle_dir),
                          "--threads", "1", "--no-progress", "--results", str(tmp_path / "r.csv")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:  # the reader blocked: Ctrl-C must still end the run
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=10)
        assert p.returncode == 130, err
    d = json.loads(out.strip().splitlines()[-1])
    assert d["frames"] >= 1 and len(read_results(tmp_path / "r.csv")) == d["statuses"]["ok"]


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signals_end_a_run_promptly_with_a_valid_csv(tmp_path, bundle_dir, sig, code):
    scene = write_scene(tmp_path / "000003", n=3)
    split = tmp_path / "split"
    split.mkdir()
    for i in range(60):
        (split / f"{i:06d}").symlink_to(scene, target_is_directory=True)
    p = subprocess.Popen([sys.executable, "-m", "edge.cli", "replay", str(split), "--bundle", str(bundle_dir),
                          "--threads", "1", "--no-progress", "--per-frame", "--icp",
                          "--results", str(tmp_path / "r.csv")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    first = p.stdout.readline()
    assert first.startswith("frame "), first + p.stderr.read()
    t0 = time.monotonic()
    p.send_signal(sig)
    out, err = p.communicate(timeout=30)
    waited = time.monotonic() - t0
    assert p.returncode == code, err
    d = json.loads(out.strip().splitlines()[-1])
    assert d["interrupted"] == signal.Signals(sig).name and d["exit_code"] == code
    assert 1 <= d["frames"] < 180
    assert len(read_results(tmp_path / "r.csv")) == d["statuses"]["ok"]
    print(f"stopped {waited:.2f} s after {signal.Signals(sig).name}")  # the 2 s goal is measured in the note


# -- the exit-code rule itself --------------------------------------------------------------

def test_exit_code_precedence():
    o = LoopOutcome(frames=4, estimated=4)
    assert run_exit_code(o) == 0
    assert run_exit_code(o, serial_delivered=0) == ExitCode.SERIAL_UNDELIVERED
    assert run_exit_code(LoopOutcome(frames=4, estimated=4, failed=1)) == ExitCode.FRAMES_FAILED
    assert run_exit_code(LoopOutcome(frames=4, estimated=4, failed=1), max_failed=0.25) == 0
    assert run_exit_code(LoopOutcome(frames=2, estimated=0, failed=2)) == ExitCode.NO_FRAMES
    assert run_exit_code(LoopOutcome(frames=2, estimated=2, sink_error="results: disk full")) == ExitCode.OUTPUT_FAILED
    assert run_exit_code(LoopOutcome(frames=2, estimated=2, source_error="camera lost")) == ExitCode.SOURCE_FAILED
    assert run_exit_code(LoopOutcome(frames=0, interrupted="SIGINT"), serial_delivered=0) == 130
    assert run_exit_code(LoopOutcome(frames=0, interrupted="SIGTERM")) == 143


def test_a_sink_that_fails_mid_run_ends_the_loop_with_its_reason(scene, bundle_dir):
    from edge.bundle import load_bundle
    from edge.estimator import Estimator, EstimatorConfig
    from edge.loop import Sink
    from edge.replay import replay

    class DiskFull(Sink):
        name = "results"

        def frame(self, rec):
            if rec.seq == 1:
                raise OSError(28, "No space left on device")

    s = replay([scene], Estimator([load_bundle(bundle_dir)], EstimatorConfig(threads=1)), [DiskFull()])
    assert s.outcome.sink_error == "results: OSError: [Errno 28] No space left on device"
    assert s.outcome.frames == 2 and run_exit_code(s.outcome) == ExitCode.OUTPUT_FAILED
    assert s.as_dict()["sink_error"].startswith("results:")


def test_a_second_signal_stops_at_once():
    from edge.stop import StopFlag

    flag = StopFlag().install()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert flag and flag.signal_name == "SIGINT"
        with pytest.raises(KeyboardInterrupt, match="second SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def test_frames_over_the_size_cap_are_refused_one_by_one(tmp_path, bundle_dir):
    s = write_scene(tmp_path / "000001")
    p = _replay(s, bundle_dir, "--max-side", "320")
    assert p.returncode == ExitCode.NO_FRAMES, p.stderr
    d = _summary(p)
    assert d["errors"] == 3 and d["frames"] == 3
    assert "640x480 px, outside the 1..320 px cap per side (max_side)" in p.stderr


def test_the_estimator_refuses_a_frame_over_its_size_cap():
    from edge.estimator import FrameInputError, check_frame

    rgb, depth = np.zeros((480, 640, 3), np.uint8), np.ones((480, 640), np.float32)
    with pytest.raises(FrameInputError, match="640x480 px is over the 600 px cap per side"):
        check_frame(rgb, depth, synth.K_DEFAULT, max_side=600)
    check_frame(rgb, depth, synth.K_DEFAULT, max_side=640)


def test_poses_reach_a_controller_on_a_pty_with_their_wire_latency(scene, bundle_dir):
    pty_link = pytest.importorskip("firmware_bridge.pty_link")
    if not pty_link.DECODER_PATH.exists():
        pytest.skip("C pose_decoder not built (make c)")
    with pty_link.PtyLink() as link:
        p = _replay(scene, bundle_dir, "--serial", link.port)
        got = link.wait_for(lambda m: m["type"] == "POSE", 3, timeout=5)
    assert p.returncode == 0, p.stderr
    d = _summary(p)
    assert d["serial"]["written"] == 3 and len(got) == 3 and all(m["frame"] == "CAMERA" or m["frame"] == 0
                                                                    for m in got)
    lat = d["serial"]["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"]  # capture -> bytes written, 1 ms bins


def test_a_lost_camera_shows_in_the_heartbeat_and_the_log(caplog):
    """run's CameraHealth sink: DEGRADED + CAMERA in the HEARTBEAT while the source reconnects."""
    pty_link = pytest.importorskip("firmware_bridge.pty_link")
    if not pty_link.DECODER_PATH.exists():
        pytest.skip("C pose_decoder not built (make c)")
    import logging

    from edge.app import CameraHealth
    from edge.sinks import SerialSink

    class Source:
        state, last_error = "streaming", None

        def report(self):
            return "1 reopen"

    src = Source()
    with pty_link.PtyLink() as link:
        serial = SerialSink(link.port)
        health = CameraHealth(src, serial, logging.getLogger("rcvpose.test-health"))
        src.state, src.last_error = "reconnecting", "device gone"
        with caplog.at_level(logging.INFO, logger="rcvpose.test-health"):
            health.tick()
            hb = link.wait_for(lambda m: m["type"] == "HEARTBEAT" and m["state"] == 3, 1, timeout=5)
            src.state = "streaming"
            health.tick()
            back = link.wait_for(lambda m: m["type"] == "HEARTBEAT" and m["state"] == 1, 1, timeout=5)
        serial.close()
    assert hb and hb[0]["error_flags"] & 8  # ErrorFlag.CAMERA
    assert back and not back[0]["error_flags"] & 8
    assert "camera lost (device gone); reconnecting" in caplog.text and "camera back (1 reopen)" in caplog.text
