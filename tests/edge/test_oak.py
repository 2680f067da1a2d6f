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
    assert "no OAK camera found" in p.stderr and "over USB" not in p.stderr  # users have PoE cameras too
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
    est.warm_up()  # as run does before the camera starts: else a loaded machine compiles while frames drop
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


# --- runtime environment ----------------------------------------------------------------------

def test_the_runtime_does_not_force_the_protocol():
    """Importing the source keeps telemetry off by default but never forces USB (PoE cameras); nor does
    anything else `run` imports (the serial link, the app, the config)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DEPTHAI_PROTOCOL", "DEPTHAI_TELEMETRY")}
    code = ("import os, firmware_bridge, firmware_bridge.streamer, edge.app, edge.config, edge.service, "
            "edge.sinks, edge.startup, edge.sources.oak; "
            "print(os.environ.get('DEPTHAI_PROTOCOL'), os.environ.get('DEPTHAI_TELEMETRY'))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["None", "0"]


def test_search_scope_names_what_was_searched():
    assert oak.search_scope("") == "USB and the network"
    assert "USB only" in oak.search_scope("usb")
    assert "network only" in oak.search_scope("tcpip")


# --- review findings: pure decisions ------------------------------------------------------------

@pytest.mark.parametrize("sensor,w,h,expected", [
    ("OV9282", 1280, 800, (640, 400)),  # OAK-D / Pro: 2x binning, full field
    ("OV7251", 640, 480, (640, 480)),  # OAK-D Lite: full height, not the 400-line crop
    ("OV7251", 0, 0, (640, 480)),  # resolution not reported: known by name
    ("AR0234", 1920, 1200, (640, 400)),
    ("", 0, 0, oak.STEREO_SIZE),
])
def test_stereo_size_per_mono_sensor(sensor, w, h, expected):
    assert oak.stereo_size(sensor, w, h) == expected


def test_usb2_lowers_the_rate_and_says_so():
    fps, why = oak.link_fps("HIGH", 30.0, (640, 480))
    assert fps < 30 and oak.stream_bytes_per_s((640, 480), fps) <= oak.USB2_BUDGET_BYTES_S
    assert "USB2" in why and "46 MB/s" in why and f"{fps:g} fps" in why
    assert oak.link_fps("SUPER", 30.0, (640, 480)) == (30.0, None)
    assert oak.link_fps("UNKNOWN", 30.0, (640, 480)) == (30.0, None)  # PoE reports UNKNOWN
    assert oak.link_fps("HIGH", 15.0, (640, 480)) == (15.0, None)  # 23 MB/s fits
    dai = pytest.importorskip("depthai")
    assert oak.link_fps(dai.UsbSpeed.HIGH, 30.0, (640, 480))[0] < 30  # the enum itself works too


def test_focus_is_held_at_the_calibrated_lens_position():
    assert oak.lens_position(True, 135) == 135
    assert oak.lens_position(True, 0) is None  # not recorded in the calibration
    assert oak.lens_position(False, 135) is None  # fixed-focus camera: nothing to hold
    assert oak.lens_position(True, None) is None


def test_ir_dot_projector_only_where_there_is_one():
    assert oak.ir_intensity(0, 0.5) is None
    assert oak.ir_intensity(1, 0.5) == 0.5
    assert oak.ir_intensity(1, 0.0) == 0.0  # the option that turns it off
    assert oak.ir_intensity(1, 3.0) == 1.0
    with pytest.raises(oak.OakError, match="IR dot intensity"):
        oak.ir_intensity(1, float("nan"))


def test_depthai_versions_that_crash_oak_d_lite_are_warned_about():
    for v in ("3.7.1", "3.8.0", "3.10.0"):
        assert "#1252" in oak.depthai_version_warning(v)
        assert oak.depthai_version_warning(v, "OV7251")
        assert oak.depthai_version_warning(v, "OV9282") is None  # OAK-D Pro is reported fine
    for v in ("3.6.1", "3.11.0", "3.12.0", "2.30.0.0", "", "dev"):
        assert oak.depthai_version_warning(v) is None


def test_plan_for_an_oak_d_lite_on_usb2():
    lite = oak.DeviceFacts(label="OAK-D-LITE", usb_speed="HIGH", sockets=("CAM_A", "CAM_B", "CAM_C"),
                           mono_sensor="OV7251", mono_width=640, mono_height=480, colour_autofocus=True,
                           calibrated_lens_position=120, ir_drivers=0)
    plan = oak.plan_camera(lite, (640, 480), 30.0)
    assert plan.stereo_size == (640, 480) and plan.focus == 120 and plan.ir_dots is None
    assert plan.fps < 30 and any("USB2" in w for w in plan.warnings)


def test_plan_for_an_oak_d_pro_over_poe_with_the_projector_off():
    pro = oak.DeviceFacts(label="OAK-D-PRO-POE", usb_speed="UNKNOWN", mono_sensor="OV9282", mono_width=1280,
                          mono_height=800, colour_autofocus=False, ir_drivers=1)
    plan = oak.plan_camera(pro, (640, 480), 30.0, ir_dots=0.0)
    assert plan.stereo_size == (640, 400) and plan.fps == 30.0 and plan.focus is None
    assert plan.ir_dots == 0.0 and "IR dot projector off" in plan.notes
    assert oak.plan_camera(pro, (640, 480), 30.0).ir_dots == oak.IR_DOTS_DEFAULT


def test_a_camera_without_a_stereo_pair_is_refused():
    with pytest.raises(oak.OakError, match="no stereo pair"):
        oak.plan_camera(oak.DeviceFacts(label="OAK-1", sockets=("CAM_A",)), (640, 480), 15.0)


class _Feature:
    def __init__(self, socket, sensor, w, h, af=False):
        self.socket, self.sensorName, self.width, self.height, self.hasAutofocus = socket, sensor, w, h, af


class _FakeLiteDevice:
    """What read_facts asks of a dai.Device, as an OAK-D Lite AF on a USB2 port answers."""

    def __init__(self):
        dai = pytest.importorskip("depthai")
        S = dai.CameraBoardSocket
        self.features = [_Feature(S.CAM_A, "IMX214", 4208, 3120, True), _Feature(S.CAM_B, "OV7251", 640, 480),
                         _Feature(S.CAM_C, "OV7251", 640, 480)]
        self.ir_calls = []

    def getConnectedCameraFeatures(self): return self.features
    def getProductName(self): return "OAK-D-LITE"
    def getDeviceId(self): return "18443010D1A4F50F00"
    def getPlatform(self): return pytest.importorskip("depthai").Platform.RVC2
    def getUsbSpeed(self): return pytest.importorskip("depthai").UsbSpeed.HIGH
    def getIrDrivers(self): return []
    def setIrLaserDotProjectorIntensity(self, x): self.ir_calls.append(x); return False

    def readCalibration(self):
        class Calib:
            def getLensPosition(self, socket): return 118
        return Calib()


def test_read_facts_from_a_device():
    f = oak.read_facts(_FakeLiteDevice())
    assert f.label == "OAK-D-LITE 18443010D1A4F50F00" and f.platform == "RVC2" and f.usb_speed == "HIGH"
    assert f.sockets == ("CAM_A", "CAM_B", "CAM_C")
    assert (f.mono_sensor, f.mono_width, f.mono_height) == ("OV7251", 640, 480)
    assert f.colour_autofocus and f.calibrated_lens_position == 118 and f.ir_drivers == 0


def test_read_facts_tolerates_what_a_device_cannot_tell():
    class Mute:
        def __getattr__(self, name):
            def fail(*a):
                raise RuntimeError(f"{name} not supported")
            return fail
    f = oak.read_facts(Mute())
    assert f == oak.DeviceFacts(label="OAK")
    assert oak.plan_camera(f, (640, 480), 15.0).stereo_size == oak.STEREO_SIZE


def test_a_refused_ir_projector_is_logged(caplog):
    dev = _FakeLiteDevice()
    with caplog.at_level("WARNING", logger="rcvpose.oak"):
        oak._set_ir(dev, "OAK-D-PRO", 0.5)
        oak._set_ir(dev, "OAK-D-PRO", None)
    assert dev.ir_calls == [0.5] and "IR dot projector" in caplog.text


# --- camera choice ------------------------------------------------------------------------------

def _info(name, device_id, protocol="X_LINK_USB_VSC", state="X_LINK_UNBOOTED", platform="X_LINK_MYRIAD_X"):
    dai = pytest.importorskip("depthai")
    return dai.DeviceInfo(name, device_id, getattr(dai.XLinkDeviceState, state), getattr(dai.XLinkProtocol, protocol),
                          getattr(dai.XLinkPlatform, platform), dai.XLinkError_t.X_LINK_SUCCESS)


def test_select_a_camera_by_id_name_or_ip():
    usb = _info("1.2.4", "14442C10D13EABCE00")
    poe = _info("192.168.1.44", "19443010A1B2C3D400", "X_LINK_TCP_IP", "X_LINK_BOOTLOADER")
    found = [usb, poe]
    assert oak.select_device("14442c10d13eabce00", found) is usb
    assert oak.select_device("1.2.4", found) is usb
    assert oak.select_device("192.168.1.44", found) is poe
    assert oak.select_device("nope", found) is None
    lister = lambda include_in_use: found  # noqa: E731
    assert oak.resolve_device(None, lister) is usb
    assert oak.resolve_device("19443010A1B2C3D400", lister) is poe
    far = oak.resolve_device("10.0.0.7", lister)  # PoE outside the broadcast domain: by address
    assert far.name == "10.0.0.7" and oak.describe_device(far)["protocol"] == "PoE/TCP"
    with pytest.raises(oak.OakError, match=r"no OAK camera 'ABC' found .*seen: 14442C10D13EABCE00 \(USB 1.2.4\)"):
        oak.resolve_device("ABC", lister)
    with pytest.raises(oak.OakError, match="no OAK camera found"):
        oak.resolve_device(None, lambda include_in_use: [])

    def no_search(include_in_use):
        raise oak.OakError("no OAK camera found: searching USB and the network failed: status 12")

    assert oak.resolve_device("192.168.1.44", no_search).name == "192.168.1.44"  # an address needs no search
    with pytest.raises(oak.OakError, match="status 12"):
        oak.resolve_device("14442C10D13EABCE00", no_search)


def test_open_a_named_camera_that_is_not_there_fails_at_once():
    t0 = time.perf_counter()
    with pytest.raises(oak.OakError, match="no OAK camera"):
        oak.OakSource.open(device="14442C10D13EABCE00", reconnect=True)
    assert time.perf_counter() - t0 < 10


# --- review findings: the stream ------------------------------------------------------------------

def test_a_queue_closed_under_a_running_pipeline_is_an_oak_error():
    """depthai raises MessageQueue.QueueException (a plain Exception) once the pipeline stops itself."""
    from edge.loop import run_frames

    src = oak.OakSource.host_only(synth.K_DEFAULT)
    with src:
        src.queue.close()
        assert src.pipeline.isRunning()
        with pytest.raises(oak.PipelineStopped, match="pipeline stopped"):
            src.next_frame(0.1)

        class NoEstimator:
            def warm_up(self):
                pass

        out = run_frames(src.frames(), NoEstimator(), [], warm_up=False)
    assert "pipeline stopped" in out.source_error and out.frames == 0


def test_the_last_bad_group_reason_is_in_the_no_frame_error(bundle):
    rgb, depth, _ = synth.render([BOX])
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=0.6)
    with src, pytest.raises(oak.OakError, match=r"no synchronised frame .*sync groups unusable, last: .*not aligned"):
        for i, f in enumerate(src.frames()):
            assert f is None
            if i < 3:
                src.send(i, 70.0 + i / 15, rgb, depth[:240])
    assert src.bad_groups >= 1 and "not aligned" in src.last_bad_reason and "not aligned" in src.report()


def test_frames_yield_none_while_waiting():
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=0.5)
    with src:
        it = src.frames()
        assert next(it) is None  # the caller gets a chance to poll its stop flag


def test_link_monitor_counts_xlink_reconnects():
    dai = pytest.importorskip("depthai")
    m = oak.LinkMonitor("OAK-D")
    m.update(dai.DeviceState.RUNNING)
    m.update(dai.Device.ReconnectionStatus.RECONNECTING)
    assert m.state == "reconnecting" and m.reconnects == 0
    m.update(dai.Device.ReconnectionStatus.RECONNECTED)
    m.update("RUNNING")  # the polled state repeats it: still one reconnect
    assert m.state == "running" and m.reconnects == 1
    m.update("DISCONNECTED")
    m.update(dai.DeviceState.FAILED)
    assert m.state == "failed" and m.reconnects == 1
    m.update(object())  # junk from a callback never raises


class _StateDevice:
    def __init__(self, state):
        self.state = state

    def getDeviceState(self):
        return self.state

    def close(self):
        pass


def test_a_reconnecting_link_is_reported_and_waited_for(monkeypatch):
    monkeypatch.setattr(oak, "RECONNECT_WAIT_S", 1.0)
    src = oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=0.3)
    src.device = _StateDevice("RECONNECTING")  # pipeline.isRunning() stays true through it
    t0 = time.perf_counter()
    with src, pytest.raises(oak.OakError, match="while XLink reconnects"):
        for f in src.frames():
            assert f is None
    assert time.perf_counter() - t0 > 0.9  # waited RECONNECT_WAIT_S, not no_frame_timeout_s
    assert src.link_state == "reconnecting"


def test_a_failed_link_ends_the_stream():
    src = oak.OakSource.host_only(synth.K_DEFAULT)
    src.device = _StateDevice("FAILED")
    with src, pytest.raises(oak.OakError, match="lost for good"):
        next(src.frames())


# --- reopening with backoff -----------------------------------------------------------------------

class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


class _FakeSource:
    """An OakSource stand-in: yields `frames` items, then fails like a camera unplugged."""

    def __init__(self, frames, error="the pipeline stopped (device disconnected?)"):
        self.items, self.error, self.entered, self.closed, self.reconnects = frames, error, False, False, 1

    def __enter__(self):
        self.entered = True
        return self

    def close(self):
        self.closed = True

    def frames(self, stop=None):
        yield from self.items
        raise oak.OakError(self.error)


def test_reconnecting_source_reopens_with_backoff_after_n_failures():
    clock = _Clock()
    opened, tries = [], []

    def opener():
        tries.append(clock.t)
        if len(tries) <= 3:
            raise oak.OakError("no OAK camera found (searched USB and the network)")
        src = _FakeSource(["f2", "f3"], error="stop here")
        opened.append(src)
        return src

    first = _FakeSource(["f0", "f1"])
    rs = oak.ReconnectingSource(opener, oak.Backoff(first_s=0.5, factor=2.0, max_s=10.0), first=first,
                                clock=clock, sleep=clock.sleep, poll_s=0.1)
    assert rs.state == "idle"
    got, states = [], []
    with rs:
        assert rs.state == "streaming" and first.entered
        for item in rs.frames():
            got.append(item)
            states.append(rs.state)
            if len([g for g in got if g]) == 4:
                break
        assert [g for g in got if g] == ["f0", "f1", "f2", "f3"]
        assert None in got[2:] and "reconnecting" in states  # polling went on while it was away
        # lost at t=0: tries at 0.5, then backoff 1, 2, 4 s after each failure
        assert tries == pytest.approx([0.5, 1.5, 3.5, 7.5])
        assert first.closed and opened[0].entered and rs.state == "streaming"
        assert rs.reopens == 1 and rs.counters.losses == 1 and rs.reconnects == 2
        assert "no OAK camera found" in rs.last_error
    assert rs.state == "closed" and opened[0].closed
    assert "lost 1 times, reopened 1" in rs.report()


def test_reconnecting_source_gives_up_when_told():
    clock = _Clock()

    def opener():
        raise oak.OakError("no OAK camera found")

    rs = oak.ReconnectingSource(opener, oak.Backoff(first_s=1.0), give_up_s=5.0, first=_FakeSource([]),
                                clock=clock, sleep=clock.sleep)
    with rs, pytest.raises(oak.OakError, match=r"camera gone for 5 s \(last error: no OAK camera found\)"):
        for _ in rs.frames():
            pass
    assert clock.t == pytest.approx(5.0, abs=0.2)


def test_reconnecting_source_stops_on_the_stop_flag_while_away():
    import threading

    clock = _Clock()
    stop = threading.Event()

    def opener():
        raise oak.OakError("gone")

    rs = oak.ReconnectingSource(opener, first=_FakeSource([]), clock=clock, sleep=clock.sleep)
    n = 0
    with rs:
        for item in rs.frames(stop):
            assert item is None
            n += 1
            if n == 20:
                stop.set()
    assert n == 20 and rs.state == "closed"


def test_reconnecting_source_first_open_fails_clearly():
    def opener():
        raise oak.OakError("no OAK camera found (searched USB only)")

    with pytest.raises(oak.OakError, match="no OAK camera found"):
        with oak.ReconnectingSource(opener):
            pass


def test_reconnecting_source_reopens_a_real_host_only_pipeline(bundle):
    """A host-only pipeline whose queue dies is replaced by a fresh one; frames flow again."""
    rgb, depth, _ = synth.render([BOX])
    made, fail = [], [2]

    def opener():
        if fail[0]:
            fail[0] -= 1
            raise oak.OakError("no OAK camera found")
        made.append(oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=3.0))
        return made[-1]

    made.append(oak.OakSource.host_only(synth.K_DEFAULT, no_frame_timeout_s=3.0))
    rs = oak.ReconnectingSource(opener, oak.Backoff(first_s=0.05, max_s=0.1), first=made[0])
    seqs = []
    with rs:
        made[0].send(0, 80.0, rgb, depth)
        for f in rs.frames():
            if f is None:
                if len(made) == 2 and not seqs[1:]:
                    made[1].send(1, 81.0, rgb, depth)
                continue
            seqs.append(f.seq)
            if len(seqs) == 1:
                made[0].queue.close()  # the first camera goes away
            else:
                break
    assert seqs == [0, 1] and rs.reopens == 1 and len(made) == 2
    assert "pipeline stopped" in rs.counters.history[0]


def test_open_with_reconnect_returns_a_reconnecting_source(monkeypatch):
    calls = []

    def fake_open(cls=None, **kw):
        calls.append(kw)
        return _FakeSource([])

    monkeypatch.setattr(oak.OakSource, "open", classmethod(lambda cls, **kw: fake_open(**kw)))
    rs = oak.ReconnectingSource.open(size=(320, 240), fps=10.0, device="1.2.4", reconnect=True)
    assert isinstance(rs, oak.ReconnectingSource) and calls == [{"size": (320, 240), "fps": 10.0, "device": "1.2.4"}]
    rs.open_fn()
    assert len(calls) == 2 and calls[1]["device"] == "1.2.4"


# --- record ------------------------------------------------------------------------------------------

def test_record_skips_none_and_keeps_every_nth(tmp_path):
    from edge.record import record

    class W:
        def __init__(self):
            self.ids = []

        def add(self, i, rgb, depth, K, scale):
            self.ids.append((i, rgb))

    class F:
        def __init__(self, k):
            self.rgb, self.depth_raw, self.K, self.depth_scale = k, None, None, 1.0

    w = W()
    items = [None, F("a"), None, F("b"), F("c"), None, F("d"), F("e")]
    assert record(items, w, every=2) == 3
    assert w.ids == [(0, "a"), (1, "c"), (2, "e")]


def test_record_with_a_device_that_is_not_there(tmp_path):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    p = subprocess.run([sys.executable, "-m", "edge.cli", "record", str(tmp_path / "rec"), "--device",
                        "14442C10D13EABCE00", "--ir-dots", "0"], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 3 and "no OAK camera" in p.stderr and "over USB" not in p.stderr
    assert not (tmp_path / "rec").exists()


def test_open_applies_the_plan_to_the_pipeline(monkeypatch, caplog):
    """open() end to end against a mock depthai (no device here): an OAK-D Lite AF on a USB2 port
    under depthai 3.8 -> 640x480 stereo, lens held, rate lowered, reconnect callback, version warning."""
    from unittest import mock

    real = pytest.importorskip("depthai")
    dev = _FakeLiteDevice()
    calib = mock.MagicMock()
    calib.getLensPosition.return_value = 118
    calib.getCameraIntrinsics.return_value = synth.K_DEFAULT.tolist()
    dev.readCalibration = lambda: calib
    dev.setMaxReconnectionAttempts = mock.MagicMock()
    dev.close = mock.MagicMock()
    fake = mock.MagicMock()
    fake.__version__ = "3.8.0"
    fake.CameraBoardSocket, fake.Platform, fake.UsbSpeed = real.CameraBoardSocket, real.Platform, real.UsbSpeed
    fake.Device.return_value = dev
    fake.Device.getAllAvailableDevices.return_value = [_info("1.2.4", "18443010D1A4F50F00")]
    nodes = {}

    def create(kind):
        node = mock.MagicMock(name=str(kind))
        nodes.setdefault(kind, []).append(node)
        return node

    pipeline = fake.Pipeline.return_value
    pipeline.create.side_effect = create
    monkeypatch.setattr(oak, "_dai", lambda: fake)
    monkeypatch.setattr(oak, "_warned_versions", set())
    with caplog.at_level("INFO", logger="rcvpose.oak"):
        src = oak.OakSource.open(size=(640, 480), fps=30.0)
    fake.Device.assert_called_once()
    assert fake.Device.call_args.args[0].deviceId == "18443010D1A4F50F00"
    fake.Pipeline.assert_called_once_with(dev)  # the pipeline runs on the chosen device
    colour_cam, left, right = nodes[fake.node.Camera]
    built = colour_cam.build.return_value
    built.initialControl.setManualFocus.assert_called_once_with(118)
    assert built.requestOutput.call_args.kwargs["fps"] < 30  # USB2
    for mono in (left, right):
        args = mono.build.return_value.requestOutput.call_args
        assert args.args[0] == (640, 480)  # OV7251 full height
    dev.setMaxReconnectionAttempts.assert_called_once()
    assert src.plan.fps < 30 and src.device is dev and src.reconnects == 0
    assert "USB2" in caplog.text and "#1252" in caplog.text and "stereo 640x480 from OV7251" in caplog.text
    assert dev.ir_calls == []  # a Lite has no projector


def test_open_closes_the_device_when_the_setup_fails(monkeypatch):
    from unittest import mock

    dev = mock.MagicMock()
    dev.getConnectedCameraFeatures.return_value = []
    fake = mock.MagicMock()
    fake.__version__ = "3.12.0"
    fake.Device.return_value = dev
    fake.Device.getAllAvailableDevices.return_value = [_info("1.2.4", "14442C10D13EABCE00")]
    fake.Pipeline.side_effect = RuntimeError("boom")
    monkeypatch.setattr(oak, "_dai", lambda: fake)
    with pytest.raises(oak.OakError, match=r"cannot set up the OAK pipeline on 14442C10D13EABCE00 \(USB 1.2.4\): boom"):
        oak.OakSource.open()
    dev.close.assert_called_once()
