"""Live RGB-D frames from a Luxonis OAK-D (DepthAI v3).

Pipeline (device): Camera CAM_A -> colour output (undistorted, BGR888i, at the
requested size); Cameras CAM_B / CAM_C -> StereoDepth, depth aligned to the
colour output (StereoDepth.inputAlignTo on RVC2, an ImageAlign node on RVC4);
both into a host Sync node; its groups go to one output queue of size 1,
non-blocking, so the host always takes the newest frame (bounded latency).
The estimator runs in the host thread that iterates OakSource.frames().

Tests build the same Sync stage host-only (host_only()) and feed synthetic
ImgFrames into it; no device is searched for.
"""
from __future__ import annotations

import os

# Before depthai is imported: no UDP device search on the network, no telemetry.
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import datetime  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from edge import geometry  # noqa: E402
from edge.stop import stopped  # noqa: E402

RGB_STREAM, DEPTH_STREAM = "rgb", "depth"
STEREO_SIZE = (640, 400)
NO_FRAME_TIMEOUT_S = 5.0


class OakError(RuntimeError):
    """No camera, a pipeline that cannot start, or a stream that stopped."""


@dataclass
class LiveFrame:
    """One synchronised colour + depth frame from the camera.

    rgb (H,W,3) uint8 RGB; depth_raw (H,W) uint16 mm (0 = none); K (3,3) at
    this size; timestamp_s device time; read_s: host time spent waiting and
    converting.
    """
    seq: int
    timestamp_s: float
    rgb: np.ndarray
    depth_raw: np.ndarray
    K: np.ndarray
    depth_scale: float = 1.0
    read_s: float = 0.0
    capture_s: float = 0.0  # host time.monotonic() of the capture

    def depth_m(self) -> np.ndarray:
        return geometry.depth_to_metres(self.depth_raw, self.depth_scale)


def _dai():
    import depthai as dai

    return dai


def intrinsics_from_frame(img) -> np.ndarray | None:
    """K from the frame's ImgTransformation when it describes this frame, else None."""
    try:
        tr = img.getTransformation()
    except Exception:  # noqa: BLE001 - older firmware: no transformation
        return None
    if tr is None:
        return None
    try:
        w, h = tr.getSize()
    except Exception:  # noqa: BLE001
        return None
    if (w, h) != (img.getWidth(), img.getHeight()) or w == 0:
        return None
    K = np.asarray(tr.getIntrinsicMatrix(), np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 1.0:
        return None
    return K


def frame_from_group(group, K_fallback: np.ndarray | None = None) -> LiveFrame:
    """MessageGroup {rgb: BGR888i ImgFrame, depth: RAW16 ImgFrame} -> LiveFrame.

    Raises OakError when a stream is missing, sizes differ, or no intrinsics are known.
    """
    try:
        colour = group[RGB_STREAM]
        depth = group[DEPTH_STREAM]
    except Exception as e:  # noqa: BLE001
        raise OakError(f"sync group lacks {RGB_STREAM!r} or {DEPTH_STREAM!r}: {e}") from None
    bgr = colour.getCvFrame()
    d = depth.getFrame()
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise OakError(f"colour frame has shape {bgr.shape}, expected (H,W,3) BGR")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise OakError(f"depth frame is {d.dtype} {d.shape}, expected uint16 (H,W)")
    if d.shape != bgr.shape[:2]:
        (h, w), (H, W) = d.shape, bgr.shape[:2]
        if abs(w * H - h * W) > 0.01 * w * H:
            raise OakError(f"depth {d.shape} not aligned to colour {bgr.shape[:2]}")
        # aligned but scaled (StereoDepth output size): nearest keeps depths unmixed
        d = cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST)
    K = intrinsics_from_frame(colour)
    if K is None:
        K = K_fallback
    if K is None:
        raise OakError("no intrinsics: the frame carries none and no calibration was read")
    ts = colour.getTimestamp().total_seconds()
    # getTimestamp() is host-synchronised steady clock (== time.monotonic() on Linux);
    # synthetic frames carry arbitrary times, then the arrival time stands in
    now = time.monotonic()
    capture = ts if abs(now - ts) < 10.0 else now
    return LiveFrame(int(colour.getSequenceNum()), ts, np.ascontiguousarray(bgr[:, :, ::-1]),
                     np.ascontiguousarray(d), np.asarray(K, np.float64), capture_s=capture)


def _sync(pipeline, threshold_ms: float):
    dai = _dai()
    sync = pipeline.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(datetime.timedelta(milliseconds=threshold_ms))
    return sync


class OakSource:
    """Synchronised frames from a pipeline's Sync output; a context manager.

    Use OakSource.open(...) for the camera, OakSource.host_only() for tests.
    """

    def __init__(self, pipeline, out_queue, K_fallback: np.ndarray | None = None, inputs: dict | None = None,
                 no_frame_timeout_s: float = NO_FRAME_TIMEOUT_S):
        self.pipeline = pipeline
        self.queue = out_queue
        self.K_fallback = K_fallback
        self.inputs = inputs or {}  # host-only: stream name -> InputQueue
        self.no_frame_timeout_s = no_frame_timeout_s
        self.bad_groups = 0

    @classmethod
    def open(cls, size: tuple[int, int] = (640, 480), fps: float = 15.0,
             no_frame_timeout_s: float = NO_FRAME_TIMEOUT_S) -> "OakSource":
        """Build the device pipeline on the first OAK found over USB; OakError within seconds if none."""
        dai = _dai()
        try:
            devices = dai.Device.getAllAvailableDevices()
        except Exception as e:  # noqa: BLE001 - no USB access at all lands here
            raise OakError(f"no OAK camera found over USB (depthai: {e})") from None
        if not devices:
            raise OakError("no OAK camera found over USB (is it plugged in, and do udev rules allow access?)")
        try:
            pipeline = dai.Pipeline()
            device = pipeline.getDefaultDevice()
            platform = device.getPlatform()
            W, H = size
            cam = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
            colour = cam.requestOutput((W, H), dai.ImgFrame.Type.BGR888i, fps=fps, enableUndistortion=True)
            left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
            right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
            stereo = pipeline.create(dai.node.StereoDepth).build(
                left.requestOutput(STEREO_SIZE, fps=fps), right.requestOutput(STEREO_SIZE, fps=fps),
                presetMode=dai.node.StereoDepth.PresetMode.DEFAULT)
            stereo.setLeftRightCheck(True)
            stereo.setSubpixel(True)
            sync = _sync(pipeline, threshold_ms=0.5 * 1000.0 / fps)
            if platform == dai.Platform.RVC4:
                align = pipeline.create(dai.node.ImageAlign)
                stereo.depth.link(align.input)
                colour.link(align.inputAlignTo)
                align.outputAligned.link(sync.inputs[DEPTH_STREAM])
            else:
                stereo.setOutputSize(W, H)  # RVC2 scales the aligned depth to the colour size
                colour.link(stereo.inputAlignTo)
                stereo.depth.link(sync.inputs[DEPTH_STREAM])
            colour.link(sync.inputs[RGB_STREAM])
            queue = sync.out.createOutputQueue(maxSize=1, blocking=False)
            calib = device.readCalibration()
            K = np.asarray(calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, W, H), np.float64)
        except OakError:
            raise
        except Exception as e:  # noqa: BLE001 - depthai raises RuntimeError for everything
            raise OakError(f"cannot set up the OAK pipeline: {e}") from None
        return cls(pipeline, queue, K, no_frame_timeout_s=no_frame_timeout_s)

    @classmethod
    def host_only(cls, K: np.ndarray, threshold_ms: float = 20.0, no_frame_timeout_s: float = 2.0) -> "OakSource":
        """The host half of the pipeline (Sync -> latest-frame queue) with input queues
        for synthetic ImgFrames; see send()."""
        dai = _dai()
        pipeline = dai.Pipeline(createImplicitDevice=False)
        sync = _sync(pipeline, threshold_ms)
        inputs = {name: sync.inputs[name].createInputQueue() for name in (RGB_STREAM, DEPTH_STREAM)}
        queue = sync.out.createOutputQueue(maxSize=1, blocking=False)
        return cls(pipeline, queue, K, inputs, no_frame_timeout_s)

    def send(self, seq: int, timestamp_s: float, rgb: np.ndarray, depth_raw: np.ndarray) -> None:
        """Host-only: feed one colour (RGB uint8) + depth (uint16 mm) pair as ImgFrames."""
        dai = _dai()
        ts = datetime.timedelta(seconds=timestamp_s)
        c = dai.ImgFrame()
        c.setCvFrame(np.ascontiguousarray(rgb[:, :, ::-1]), dai.ImgFrame.Type.BGR888i)
        d = dai.ImgFrame()
        d.setCvFrame(np.ascontiguousarray(depth_raw, dtype=np.uint16), dai.ImgFrame.Type.RAW16)
        for f in (c, d):
            f.setTimestamp(ts)
            f.setSequenceNum(seq)
        self.inputs[RGB_STREAM].send(c)
        self.inputs[DEPTH_STREAM].send(d)

    def __enter__(self) -> "OakSource":
        try:
            self.pipeline.start()
        except Exception as e:  # noqa: BLE001
            raise OakError(f"cannot start the pipeline: {e}") from None
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the pipeline; a stop that hangs (device gone mid-transfer) is abandoned after timeout_s."""
        import threading

        def stop():
            try:
                if self.pipeline.isRunning():
                    self.pipeline.stop()
            except Exception:  # noqa: BLE001 - closing must not mask the real error
                pass

        t = threading.Thread(target=stop, name="oak-stop", daemon=True)
        t.start()
        t.join(timeout_s)

    def next_frame(self, timeout_s: float = 0.5) -> LiveFrame | None:
        """The newest synchronised frame, or None after timeout_s without one.

        Polls tryGet() (1 ms steps) so the timeout never depends on a native blocking wait.
        """
        t0 = time.perf_counter()
        deadline = t0 + timeout_s
        group = self.queue.tryGet()
        while group is None:
            if time.perf_counter() >= deadline:
                return None
            time.sleep(0.001)
            group = self.queue.tryGet()
        f = frame_from_group(group, self.K_fallback)
        f.read_s = time.perf_counter() - t0
        return f

    def frames(self, stop=None):
        """Yield LiveFrames until stop is set; OakError when no frame came for no_frame_timeout_s.

        A group that cannot be converted is counted in bad_groups and skipped.
        """
        last = time.perf_counter()
        while not stopped(stop):
            if not self.pipeline.isRunning():
                raise OakError("the pipeline stopped (device disconnected?)")
            try:
                f = self.next_frame(0.2)
            except OakError:
                self.bad_groups += 1
                f = None
            if f is None:
                if time.perf_counter() - last > self.no_frame_timeout_s:
                    raise OakError(f"no synchronised frame for {self.no_frame_timeout_s:.0f} s")
                continue
            last = time.perf_counter()
            yield f
