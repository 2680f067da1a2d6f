"""Live RGB-D frames from a Luxonis OAK camera (DepthAI v3), over USB or PoE.

Pipeline (device): Camera CAM_A -> colour output (undistorted, BGR888i, at the
requested size); Cameras CAM_B / CAM_C -> StereoDepth, depth aligned to the
colour output (StereoDepth.inputAlignTo on RVC2, an ImageAlign node on RVC4);
both into a host Sync node; its groups go to one output queue of size 1,
non-blocking, so the host always takes the newest frame (bounded latency).
The estimator runs in the host thread that iterates OakSource.frames().

What depends on the camera model is decided by small pure functions fed with
plain values read from the device (read_facts -> plan_camera): the stereo size
per mono sensor (stereo_size), the frame rate a USB2 link carries (link_fps),
the calibrated lens position of autofocus models (lens_position), the IR dot
projector of Pro models (ir_intensity), and the depthai versions known to crash
OAK-D Lite firmware (depthai_version_warning). docs/camera.md says which were
checked on hardware.

Camera choice: OakSource.open(device=...) takes a device id (MXID), a name
(USB port path or IP) or an IP address; `rcvpose-edge devices` lists them.
ReconnectingSource reopens a camera that went away, with backoff.

Tests build the same Sync stage host-only (host_only()) and feed synthetic
ImgFrames into it; no device is searched for.
"""
from __future__ import annotations

import os

# Before depthai is imported: no telemetry (a privacy default; the user may set it).
# DEPTHAI_PROTOCOL is left alone: forcing USB would hide PoE cameras.
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import datetime  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Callable, Iterator  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from edge import geometry, logs  # noqa: E402
from edge.stop import stopped  # noqa: E402

log = logs.get("oak")

RGB_STREAM, DEPTH_STREAM = "rgb", "depth"
STEREO_SIZE = (640, 400)  # when the mono sensor is unknown (OV9282 binned 2x)
STEREO_MAX_WIDTH = 640
NO_FRAME_TIMEOUT_S = 5.0
RECONNECT_WAIT_S = 30.0  # the no-frame limit while XLink re-establishes the link
XLINK_RECONNECT_ATTEMPTS = 3
IR_DOTS_DEFAULT = 0.5  # fraction of the projector's current; 0 turns it off
# Practical USB2 bulk throughput with margin (480 Mbit/s raw, ~35-40 MB/s measured by others).
USB2_BUDGET_BYTES_S = 30e6
USB2_SPEEDS = ("LOW", "FULL", "HIGH")
# Mono sensors by name when the device reports no resolution: full-resolution (w, h).
MONO_SENSORS = {"OV7251": (640, 480), "OV9282": (1280, 800), "OV9782": (1280, 800)}
# luxonis/depthai#1252, depthai-core#1900: OAK-D Lite (OV7251) firmware crashes when a mono
# camera starts; bisected to 3.6.1 (works) .. 3.7.1 (fails); 3.8.0 and 3.10.0 reported failing.
LITE_CRASH_VERSIONS = ((3, 7), (3, 10))


class OakError(RuntimeError):
    """No camera, a pipeline that cannot start, or a stream that stopped."""


class BadGroup(OakError):
    """One Sync group that cannot be turned into a frame (skipped and counted by frames())."""


class PipelineStopped(OakError):
    """The pipeline or its output queue stopped (device lost, a node failed)."""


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


def _name(value) -> str:
    """An enum member's name (UsbSpeed.HIGH -> "HIGH"); plain strings pass through."""
    name = getattr(value, "name", None)
    return name if isinstance(name, str) else str(value).rsplit(".", 1)[-1]


# --- decisions that depend on the camera model: pure, plain values in and out -------------------

def stereo_size(sensor: str = "", width: int = 0, height: int = 0,
                max_width: int = STEREO_MAX_WIDTH) -> tuple[int, int]:
    """The mono output size for StereoDepth: the sensor's full field, binned by an integer
    factor to at most max_width (OV9282 1280x800 -> 640x400; OV7251 640x480 stays 640x480,
    where the 400-line mode would be a crop)."""
    if width <= 0 or height <= 0:
        width, height = MONO_SENSORS.get(sensor.upper(), (0, 0))
    if width <= 0 or height <= 0:
        return STEREO_SIZE
    k = max(1, math.ceil(width / max_width))
    return width // k, height // k


def stream_bytes_per_s(size: tuple[int, int], fps: float) -> float:
    """Host-bound bytes per second: BGR colour (3 B/px) + aligned uint16 depth (2 B/px)."""
    w, h = size
    return w * h * 5 * fps


def link_fps(usb_speed: str, fps: float, size: tuple[int, int],
             budget_bytes_s: float = USB2_BUDGET_BYTES_S) -> tuple[float, str | None]:
    """(fps to use, a note saying why it was lowered or None).

    Only a USB2-or-slower link is limited; USB3, PoE and unknown links keep fps.
    """
    if _name(usb_speed).upper() not in USB2_SPEEDS:
        return fps, None
    need = stream_bytes_per_s(size, fps)
    if need <= budget_bytes_s:
        return fps, None
    lowered = max(1.0, float(math.floor(budget_bytes_s / stream_bytes_per_s(size, 1.0))))
    w, h = size
    return lowered, (f"USB2 link ({_name(usb_speed)} speed): {w}x{h} colour + depth at {fps:g} fps needs "
                     f"{need / 1e6:.0f} MB/s, more than USB2 carries (~{budget_bytes_s / 1e6:.0f} MB/s); "
                     f"lowered to {lowered:g} fps (use a USB3 port and cable; an OAK-D Lite's USB-C "
                     f"plug may need turning over)")


def lens_position(has_autofocus: bool, calibrated: int | None) -> int | None:
    """The manual focus to hold (0..255), or None to leave the lens alone.

    Autofocus models refocus and drift from the calibration; the calibration
    stores the lens position it was taken at (0 = not recorded).
    """
    if not has_autofocus or calibrated is None:
        return None
    pos = int(calibrated)
    return pos if 0 < pos <= 255 else None


def ir_intensity(ir_drivers: int, requested: float) -> float | None:
    """Dot projector intensity to set (0 = off, 1 = full), or None when the camera has none."""
    if ir_drivers <= 0:
        return None
    if not math.isfinite(requested):
        raise OakError(f"IR dot intensity {requested!r} is not a number in [0, 1]")
    return min(1.0, max(0.0, float(requested)))


def depthai_version_warning(version: str, mono_sensor: str | None = None) -> str | None:
    """A one-line warning when this depthai is reported to crash OAK-D Lite firmware.

    mono_sensor: the camera's mono sensor when known; only OV7251 (OAK-D Lite) is affected,
    None warns whatever the camera.
    """
    m = re.match(r"(\d+)\.(\d+)", version or "")
    if not m:
        return None
    v = (int(m.group(1)), int(m.group(2)))
    lo, hi = LITE_CRASH_VERSIONS
    if not lo <= v <= hi:
        return None
    if mono_sensor is not None and mono_sensor.upper() != "OV7251":
        return None
    return (f"depthai {version} is reported to crash OAK-D Lite firmware when its mono cameras start "
            f"(luxonis/depthai#1252; 3.6.1 works): see docs/camera.md")


@dataclass(frozen=True)
class DeviceFacts:
    """What the pipeline depends on, read from a connected device (read_facts) or written by tests."""
    label: str = "OAK"
    platform: str = "RVC2"  # dai.Platform name
    usb_speed: str = "UNKNOWN"  # dai.UsbSpeed name; UNKNOWN over PoE
    sockets: tuple[str, ...] = ()  # connected camera sockets ("CAM_A", ...); () = not known
    mono_sensor: str = ""
    mono_width: int = 0
    mono_height: int = 0
    colour_autofocus: bool = False
    calibrated_lens_position: int | None = None
    ir_drivers: int = 0


@dataclass(frozen=True)
class CameraPlan:
    """The settings open() builds the pipeline with, and the notes that explain them."""
    size: tuple[int, int]
    fps: float
    stereo_size: tuple[int, int]
    focus: int | None
    ir_dots: float | None
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()


def plan_camera(facts: DeviceFacts, size: tuple[int, int], fps: float,
                ir_dots: float = IR_DOTS_DEFAULT) -> CameraPlan:
    """Every device-dependent decision for one open(); raises OakError when depth is impossible."""
    if facts.sockets and not {"CAM_B", "CAM_C"} <= set(facts.sockets):
        raise OakError(f"{facts.label} has no stereo pair on CAM_B/CAM_C (cameras: {', '.join(facts.sockets)}); "
                       "depth needs one")
    notes, warnings = [], []
    stereo = stereo_size(facts.mono_sensor, facts.mono_width, facts.mono_height)
    notes.append(f"stereo {stereo[0]}x{stereo[1]} from {facts.mono_sensor or 'an unknown mono sensor'}")
    rate, why = link_fps(facts.usb_speed, fps, size)
    if why:
        warnings.append(why)
    focus = lens_position(facts.colour_autofocus, facts.calibrated_lens_position)
    if focus is not None:
        notes.append(f"autofocus off, lens held at the calibrated position {focus}")
    elif facts.colour_autofocus:
        warnings.append("autofocus camera without a calibrated lens position: focus is left automatic "
                        "and may drift from the calibration")
    ir = ir_intensity(facts.ir_drivers, ir_dots)
    if ir is not None:
        notes.append(f"IR dot projector {'off' if ir == 0 else f'at {ir:.0%}'}")
    return CameraPlan(tuple(size), rate, stereo, focus, ir, tuple(notes), tuple(warnings))


def _try(fn, default):
    try:
        return fn()
    except Exception:  # noqa: BLE001 - a fact the device cannot report falls back to its default
        return default


def read_facts(device, calib=None) -> DeviceFacts:
    """DeviceFacts from a dai.Device (calib: its CalibrationHandler, read when None).

    Each fact the device or firmware cannot report keeps DeviceFacts' default.
    """
    dai = _dai()
    features = {_name(f.socket): f for f in _try(device.getConnectedCameraFeatures, [])}
    mono = features.get("CAM_B")
    colour = features.get("CAM_A")
    if calib is None:
        calib = _try(device.readCalibration, None)
    lens = _try(lambda: calib.getLensPosition(dai.CameraBoardSocket.CAM_A), None) if calib is not None else None
    product = _try(device.getProductName, "") or _try(device.getDeviceName, "") or "OAK"
    return DeviceFacts(
        label=f"{product} {_try(device.getDeviceId, '')}".strip(),
        platform=_name(_try(device.getPlatform, "RVC2")),
        usb_speed=_name(_try(device.getUsbSpeed, "UNKNOWN")),
        sockets=tuple(sorted(features)),
        mono_sensor=str(getattr(mono, "sensorName", "") or ""),
        mono_width=int(getattr(mono, "width", 0) or 0),
        mono_height=int(getattr(mono, "height", 0) or 0),
        colour_autofocus=bool(getattr(colour, "hasAutofocus", False)),
        calibrated_lens_position=lens,
        ir_drivers=len(_try(device.getIrDrivers, [])),
    )


# --- which camera ------------------------------------------------------------------------------

_PROTOCOLS = {"X_LINK_USB_VSC": "USB", "X_LINK_USB_CDC": "USB", "X_LINK_USB_EP": "USB", "X_LINK_TCP_IP": "PoE/TCP",
              "X_LINK_PCIE": "PCIe", "X_LINK_LOCAL_SHDMEM": "local", "X_LINK_TCP_IP_OR_LOCAL_SHDMEM": "TCP/local",
              "X_LINK_ANY_PROTOCOL": "any"}
_STATES = {"X_LINK_UNBOOTED": "available", "X_LINK_BOOTLOADER": "available (bootloader)",
           "X_LINK_BOOTED": "in use", "X_LINK_FLASH_BOOTED": "booted from flash", "X_LINK_GATE": "available (gate)",
           "X_LINK_GATE_BOOTED": "in use (gate)", "X_LINK_GATE_SETUP": "setup mode", "X_LINK_ANY_STATE": "unknown"}
_PLATFORMS = {"X_LINK_MYRIAD_X": "RVC2", "X_LINK_RVC3": "RVC3", "X_LINK_RVC4": "RVC4", "X_LINK_MYRIAD_2": "Myriad 2",
              "X_LINK_ANY_PLATFORM": "unknown"}


def describe_device(info) -> dict[str, str]:
    """A dai.DeviceInfo as plain words: id, name, protocol, state, platform, status."""
    status = _name(getattr(info, "status", "X_LINK_SUCCESS"))
    return {
        "id": str(getattr(info, "deviceId", "") or ""),
        "name": str(getattr(info, "name", "") or ""),
        "protocol": _PROTOCOLS.get(_name(info.protocol), _name(info.protocol)),
        "state": _STATES.get(_name(info.state), _name(info.state)),
        "platform": _PLATFORMS.get(_name(info.platform), _name(info.platform)),
        "status": "ok" if status == "X_LINK_SUCCESS" else status,
    }


def device_label(info) -> str:
    d = describe_device(info)
    ident = d["id"] or d["name"] or "?"
    return f"{ident} ({d['protocol']} {d['name']})" if d["id"] and d["name"] else ident


def search_scope(protocol_env: str | None = None) -> str:
    """Where depthai searches, in words, from $DEPTHAI_PROTOCOL (read when None)."""
    p = (os.environ.get("DEPTHAI_PROTOCOL", "") if protocol_env is None else protocol_env).strip().lower()
    if p in ("", "any"):
        return "USB and the network"
    if p == "usb":
        return "USB only (DEPTHAI_PROTOCOL=usb)"
    if p in ("tcpip", "tcp_ip", "tcp"):
        return "the network only (DEPTHAI_PROTOCOL=tcpip)"
    return f"DEPTHAI_PROTOCOL={p}"


_XLINK_HINTS = {"X_LINK_INIT_USB_ERROR": "no USB access; in a container pass /dev/bus/usb",
                "X_LINK_INSUFFICIENT_PERMISSIONS": "no permission; install the udev rules",
                "X_LINK_DEVICE_ALREADY_IN_USE": "another program has it"}


def xlink_reason(message: str) -> str:
    """depthai's "... - status 12" with the XLink error's name and a hint (X_LINK_INIT_USB_ERROR: ...)."""
    m = re.search(r"status (\d+)", message)
    if not m:
        return message
    try:
        name = _dai().XLinkError_t(int(m.group(1))).name
    except Exception:  # noqa: BLE001
        return message
    hint = _XLINK_HINTS.get(name)
    return f"{message} ({name}{': ' + hint if hint else ''})"


def is_ipv4(text: str) -> bool:
    parts = text.split(".")
    return len(parts) == 4 and all(p.isdigit() and int(p) < 256 for p in parts)


def select_device(wanted: str, infos: list) -> object | None:
    """The DeviceInfo whose id (case-insensitive), name (USB port path or IP) equals wanted; None if none."""
    w = wanted.strip()
    for info in infos:
        if str(getattr(info, "deviceId", "")).upper() == w.upper() and w:
            return info
    for info in infos:
        if str(getattr(info, "name", "")) == w:
            return info
    return None


def list_devices(include_in_use: bool = True) -> list:
    """The OAK cameras depthai sees (USB, and the network unless DEPTHAI_PROTOCOL says otherwise).

    include_in_use: also those booted by another program. Raises OakError when depthai cannot search.
    """
    dai = _dai()
    try:
        if include_in_use:
            return list(dai.Device.getAllConnectedDevices())
        return list(dai.Device.getAllAvailableDevices())
    except Exception as e:  # noqa: BLE001 - no USB access at all lands here ("status 12")
        raise OakError(f"no OAK camera found: searching {search_scope()} failed: {xlink_reason(str(e))}") from None


def resolve_device(wanted: str | None, lister: Callable[[bool], list] = list_devices):
    """The dai.DeviceInfo to open: the first available camera, or the one named by wanted
    (device id / MXID, USB port path, name or IP address). Raises OakError naming what was seen."""
    if wanted is None or not wanted.strip():
        infos = lister(False)
        if not infos:
            raise OakError(f"no OAK camera found (searched {search_scope()}; is it plugged in or powered, "
                           "and do the udev rules allow access?)")
        return infos[0]
    by_address = is_ipv4(wanted.strip())
    try:
        infos = lister(True)
    except OakError:
        if not by_address:
            raise
        infos = []  # no USB access, say: an address needs no search
    info = select_device(wanted, infos)
    if info is not None:
        return info
    if by_address:
        # a PoE camera outside the broadcast domain is still reachable by its address
        return _dai().DeviceInfo(wanted.strip())
    seen = ", ".join(device_label(i) for i in infos) or "none"
    raise OakError(f"no OAK camera {wanted!r} found (searched {search_scope()}; seen: {seen}; "
                   "`rcvpose-edge devices` lists them)")


# --- the link: XLink reconnects are invisible to pipeline.isRunning() ---------------------------

_LINK_STATES = {  # dai.DeviceState and dai.Device.ReconnectionStatus names -> ours
    "RUNNING": "running", "RECONNECTED": "running",
    "DISCONNECTED": "reconnecting", "RECONNECTING": "reconnecting",
    "FAILED": "failed", "RECONNECT_FAILED": "failed",
}


class LinkMonitor:
    """The camera link's state ("running" | "reconnecting" | "failed") and the number of XLink
    auto-reconnects, fed by depthai's callback or by polling; logs each change.

    pipeline.isRunning() stays true while depthai reconnects, so this is the only
    place a reconnect shows.
    """

    def __init__(self, label: str = "OAK", clock: Callable[[], float] = time.perf_counter):
        self.label = label
        self.clock = clock
        self.state = "running"
        self.reconnects = 0
        self.changed_at = clock()
        self._lock = threading.Lock()

    def update(self, status) -> None:
        """status: a dai.DeviceState / ReconnectionStatus or its name. Never raises (depthai thread)."""
        try:
            new = _LINK_STATES.get(_name(status).upper())
            if new is None:
                return
            with self._lock:
                old, self.state = self.state, new
                if new == old:
                    return
                self.changed_at = self.clock()
                if new == "running" and old == "reconnecting":
                    self.reconnects += 1
            if new == "reconnecting":
                log.warning("%s: link lost, XLink is reconnecting", self.label)
            elif new == "running":
                log.warning("%s: link back after XLink reconnect #%d", self.label, self.reconnects)
            else:
                log.error("%s: link lost for good (XLink reconnection failed)", self.label)
        except Exception:  # noqa: BLE001 - an exception in a depthai callback aborts the process
            pass


def _watch_link(device, monitor: LinkMonitor, attempts: int) -> None:
    """Feed monitor from depthai's reconnection callback (depthai 3.x: setMaxReconnectionAttempts)."""
    try:
        device.setMaxReconnectionAttempts(attempts, monitor.update)
    except Exception as e:  # noqa: BLE001 - older firmware / API: polling getDeviceState() remains
        log.info("%s: no reconnection callback (%s)", monitor.label, e)


# --- the pipeline --------------------------------------------------------------------------------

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

    Raises BadGroup (an OakError) when a stream is missing, sizes differ, or no intrinsics are known.
    """
    try:
        colour = group[RGB_STREAM]
        depth = group[DEPTH_STREAM]
    except Exception as e:  # noqa: BLE001
        raise BadGroup(f"sync group lacks {RGB_STREAM!r} or {DEPTH_STREAM!r}: {e}") from None
    bgr = colour.getCvFrame()
    d = depth.getFrame()
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise BadGroup(f"colour frame has shape {bgr.shape}, expected (H,W,3) BGR")
    if d.dtype != np.uint16 or d.ndim != 2:
        raise BadGroup(f"depth frame is {d.dtype} {d.shape}, expected uint16 (H,W)")
    if d.shape != bgr.shape[:2]:
        (h, w), (H, W) = d.shape, bgr.shape[:2]
        if abs(w * H - h * W) > 0.01 * w * H:
            raise BadGroup(f"depth {d.shape} not aligned to colour {bgr.shape[:2]}")
        # aligned but scaled (StereoDepth output size): nearest keeps depths unmixed
        d = cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST)
    K = intrinsics_from_frame(colour)
    if K is None:
        K = K_fallback
    if K is None:
        raise BadGroup("no intrinsics: the frame carries none and no calibration was read")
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


def _build(pipeline, plan: CameraPlan, platform: str):
    """The device graph for plan; returns the latest-frame output queue."""
    dai = _dai()
    W, H = plan.size
    fps = plan.fps
    cam = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
    if plan.focus is not None:
        cam.initialControl.setManualFocus(plan.focus)  # hold the calibrated lens position
    colour = cam.requestOutput((W, H), dai.ImgFrame.Type.BGR888i, fps=fps, enableUndistortion=True)
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
    stereo = pipeline.create(dai.node.StereoDepth).build(
        left.requestOutput(plan.stereo_size, fps=fps), right.requestOutput(plan.stereo_size, fps=fps),
        presetMode=dai.node.StereoDepth.PresetMode.DEFAULT)
    stereo.setLeftRightCheck(True)
    stereo.setSubpixel(True)
    sync = _sync(pipeline, threshold_ms=0.5 * 1000.0 / fps)
    if platform == "RVC4":
        align = pipeline.create(dai.node.ImageAlign)
        stereo.depth.link(align.input)
        colour.link(align.inputAlignTo)
        align.outputAligned.link(sync.inputs[DEPTH_STREAM])
    else:
        stereo.setOutputSize(W, H)  # RVC2 scales the aligned depth to the colour size
        colour.link(stereo.inputAlignTo)
        stereo.depth.link(sync.inputs[DEPTH_STREAM])
    colour.link(sync.inputs[RGB_STREAM])
    return sync.out.createOutputQueue(maxSize=1, blocking=False)


def _set_ir(device, label: str, intensity: float | None) -> None:
    if intensity is None:
        return
    try:
        ok = device.setIrLaserDotProjectorIntensity(intensity)
    except Exception as e:  # noqa: BLE001
        ok, why = False, str(e)
    else:
        why = "the driver refused"
    if not ok and intensity > 0:
        log.warning("%s: cannot turn the IR dot projector on (%s): textureless parts may get no depth", label, why)


_warned_versions: set[str] = set()


def _warn_version_once(version: str, mono_sensor: str | None) -> None:
    msg = depthai_version_warning(version, mono_sensor)
    if msg and version not in _warned_versions:
        _warned_versions.add(version)
        log.warning("%s", msg)


def _close_device(device) -> None:
    try:
        device.close()
    except Exception:  # noqa: BLE001 - closing must not mask the real error
        pass


class OakSource:
    """Synchronised frames from a pipeline's Sync output; a context manager.

    Use OakSource.open(...) for the camera, OakSource.host_only() for tests.
    bad_groups / last_bad_reason: Sync groups that could not be used; reconnects /
    link_state: the XLink link (LinkMonitor); plan: the settings open() chose.
    """

    def __init__(self, pipeline, out_queue, K_fallback: np.ndarray | None = None, inputs: dict | None = None,
                 no_frame_timeout_s: float = NO_FRAME_TIMEOUT_S, device=None, monitor: LinkMonitor | None = None,
                 plan: CameraPlan | None = None):
        self.pipeline = pipeline
        self.queue = out_queue
        self.K_fallback = K_fallback
        self.inputs = inputs or {}  # host-only: stream name -> InputQueue
        self.no_frame_timeout_s = no_frame_timeout_s
        self.device = device
        self.monitor = monitor or LinkMonitor()
        self.plan = plan
        self.bad_groups = 0
        self.last_bad_reason: str | None = None

    @classmethod
    def open(cls, size: tuple[int, int] = (640, 480), fps: float = 15.0,
             no_frame_timeout_s: float = NO_FRAME_TIMEOUT_S, *, device: str | None = None,
             ir_dots: float = IR_DOTS_DEFAULT, reconnect: bool = False, backoff: "Backoff | None" = None,
             give_up_s: float | None = None,
             xlink_attempts: int = XLINK_RECONNECT_ATTEMPTS) -> "OakSource | ReconnectingSource":
        """Build the device pipeline on one OAK (USB or PoE); OakError within seconds if none.

        device: device id (MXID), name (USB port path, IP) or IP address; None = the first available.
        ir_dots: IR dot projector intensity 0..1 on models that have one (0 = off).
        reconnect: return a ReconnectingSource that reopens the camera with backoff when it goes
        away (the first open still raises); backoff / give_up_s configure it.
        xlink_attempts: depthai's own transparent reconnection attempts before the link counts as lost.
        """
        if reconnect:
            return ReconnectingSource.open(backoff=backoff, give_up_s=give_up_s, size=size, fps=fps,
                                           no_frame_timeout_s=no_frame_timeout_s, device=device,
                                           ir_dots=ir_dots, xlink_attempts=xlink_attempts)
        dai = _dai()
        info = resolve_device(device)
        label = device_label(info)
        try:
            dev = dai.Device(info)
        except Exception as e:  # noqa: BLE001 - depthai raises RuntimeError for everything
            raise OakError(f"cannot open OAK camera {label}: {xlink_reason(str(e))}") from None
        try:
            calib = dev.readCalibration()
            facts = read_facts(dev, calib)
            _warn_version_once(dai.__version__, facts.mono_sensor or None)
            plan = plan_camera(facts, size, fps, ir_dots)
            for w in plan.warnings:
                log.warning("%s: %s", facts.label, w)
            log.info("%s: %s", facts.label, "; ".join(plan.notes))
            monitor = LinkMonitor(facts.label)
            _watch_link(dev, monitor, xlink_attempts)
            pipeline = dai.Pipeline(dev)
            queue = _build(pipeline, plan, facts.platform)
            W, H = size
            K = np.asarray(calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, W, H), np.float64)
            _set_ir(dev, facts.label, plan.ir_dots)
        except OakError:
            _close_device(dev)
            raise
        except Exception as e:  # noqa: BLE001
            _close_device(dev)
            raise OakError(f"cannot set up the OAK pipeline on {label}: {e}") from None
        return cls(pipeline, queue, K, no_frame_timeout_s=no_frame_timeout_s, device=dev, monitor=monitor,
                   plan=plan)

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

    @property
    def reconnects(self) -> int:
        """XLink auto-reconnects since open (the pipeline kept running through them)."""
        return self.monitor.reconnects

    @property
    def link_state(self) -> str:
        """"running" | "reconnecting" | "failed", polled from the device when it can tell."""
        get = getattr(self.device, "getDeviceState", None)
        if callable(get):
            try:
                self.monitor.update(get())
            except Exception:  # noqa: BLE001 - a device that cannot answer: the callback's word stands
                pass
        return self.monitor.state

    def report(self) -> str:
        """One line on the camera's health for the run's summary."""
        return (f"camera: {self.reconnects} XLink reconnects, {self.bad_groups} unusable sync groups"
                + (f" (last: {self.last_bad_reason})" if self.last_bad_reason else ""))

    def __enter__(self) -> "OakSource":
        try:
            self.pipeline.start()
        except Exception as e:  # noqa: BLE001
            self.close()
            raise OakError(f"cannot start the pipeline: {xlink_reason(str(e))}") from None
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the pipeline and release the device; a stop that hangs (device gone
        mid-transfer) is abandoned after timeout_s."""

        def stop():
            try:
                if self.pipeline.isRunning():
                    self.pipeline.stop()
            except Exception:  # noqa: BLE001 - closing must not mask the real error
                pass
            if self.device is not None:
                _close_device(self.device)  # free it for a reopen (ReconnectingSource)

        t = threading.Thread(target=stop, name="oak-stop", daemon=True)
        t.start()
        t.join(timeout_s)

    def next_frame(self, timeout_s: float = 0.5) -> LiveFrame | None:
        """The newest synchronised frame, or None after timeout_s without one.

        Polls tryGet() (1 ms steps) so the timeout never depends on a native blocking wait.
        Raises PipelineStopped when the queue was closed (the pipeline stopped itself),
        BadGroup when the group cannot be used.
        """
        t0 = time.perf_counter()
        deadline = t0 + timeout_s
        group = self._try_get()
        while group is None:
            if time.perf_counter() >= deadline:
                return None
            time.sleep(0.001)
            group = self._try_get()
        f = frame_from_group(group, self.K_fallback)
        f.read_s = time.perf_counter() - t0
        return f

    def _try_get(self):
        try:
            return self.queue.tryGet()
        except _dai().MessageQueue.QueueException as e:  # a plain Exception: the queue was closed
            raise PipelineStopped(f"the pipeline stopped ({e}): device lost or a node failed") from None

    def frames(self, stop=None) -> Iterator[LiveFrame | None]:
        """Yield LiveFrames until stop is set, and None about every 0.2 s without one (the
        caller's loop polls its stop flag; the serial link keeps its heartbeat).

        OakError when no frame came for no_frame_timeout_s (RECONNECT_WAIT_S while XLink
        reconnects), the link failed for good, or the pipeline stopped. A group that cannot
        be converted is counted in bad_groups, its reason kept in last_bad_reason and named
        in the no-frame error.
        """
        last = time.perf_counter()
        bad_since = 0
        while not stopped(stop):
            link = self.link_state
            if link == "failed":
                raise OakError("the camera link is lost for good (XLink reconnection failed)")
            if not self.pipeline.isRunning():
                raise PipelineStopped("the pipeline stopped (device disconnected?)")
            try:
                f = self.next_frame(0.2)
            except BadGroup as e:
                self.bad_groups += 1
                bad_since += 1
                self.last_bad_reason = str(e)
                f = None
            if f is not None:
                last = time.perf_counter()
                bad_since = 0
                yield f
                continue
            # a reconnect that just ended restarts the wait
            waited = time.perf_counter() - max(last, self.monitor.changed_at)
            limit = RECONNECT_WAIT_S if link == "reconnecting" else self.no_frame_timeout_s
            if waited > limit:
                raise OakError(self._no_frame_message(limit, bad_since, link))
            yield None

    def _no_frame_message(self, limit: float, bad: int, link: str) -> str:
        msg = f"no synchronised frame for {limit:.0f} s"
        if link == "reconnecting":
            msg += " while XLink reconnects"
        if bad:
            msg += f" ({bad} sync groups unusable, last: {self.last_bad_reason})"
        return msg


# --- reopening a camera that went away ------------------------------------------------------------

@dataclass(frozen=True)
class Backoff:
    """Delay before reopen attempt n (0-based): first_s * factor**n, at most max_s."""
    first_s: float = 0.5
    factor: float = 2.0
    max_s: float = 10.0

    def delay(self, attempt: int) -> float:
        return min(self.max_s, self.first_s * self.factor ** max(0, attempt))


@dataclass
class _Counters:
    losses: int = 0  # times the stream was lost
    reopens: int = 0  # times it came back
    attempts: int = 0  # failed reopen attempts since the last loss
    xlink_past: int = 0  # XLink reconnects of the sources already closed
    history: list[str] = field(default_factory=list)  # the last few errors


class ReconnectingSource:
    """A source that reopens its camera with backoff when it goes away.

    open_fn() returns a fresh, not yet entered OakSource-like object (a context manager with
    frames(stop), close(), reconnects). The first open is the caller's: __enter__ raises
    OakError when it fails (no camera at start is an error, not a wait). After that, a lost
    stream sets state "reconnecting", frames() yields None while it retries (so the caller's
    loop keeps polling its stop flag and the serial link keeps its heartbeat) and "streaming"
    again once frames flow. last_error: the latest reason; give_up_s: raise OakError after
    this long without a camera (None = keep trying).
    """

    def __init__(self, open_fn: Callable[[], OakSource], backoff: Backoff | None = None,
                 give_up_s: float | None = None, first: OakSource | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 poll_s: float = 0.1):
        self.open_fn = open_fn
        self.backoff = backoff or Backoff()
        self.give_up_s = give_up_s
        self.clock, self.sleep, self.poll_s = clock, sleep, poll_s
        self.source: OakSource | None = first
        self._entered = False
        self._state = "idle"
        self.last_error: str | None = None
        self.counters = _Counters()
        self._lost_at = 0.0
        self._next_try = 0.0

    @classmethod
    def open(cls, backoff: Backoff | None = None, give_up_s: float | None = None,
             **open_kwargs) -> "ReconnectingSource":
        """Open the camera now (OakError as OakSource.open) and reopen it later with the same arguments."""
        open_kwargs.pop("reconnect", None)
        first = OakSource.open(**open_kwargs)
        return cls(lambda: OakSource.open(**open_kwargs), backoff, give_up_s, first=first)

    @property
    def state(self) -> str:
        """"idle" | "streaming" | "reconnecting" (ours or XLink's) | "closed"."""
        if self._state == "streaming" and getattr(self.source, "link_state", "running") == "reconnecting":
            return "reconnecting"
        return self._state

    @property
    def reconnects(self) -> int:
        """XLink auto-reconnects over every source opened so far."""
        return self.counters.xlink_past + int(getattr(self.source, "reconnects", 0) or 0)

    @property
    def reopens(self) -> int:
        return self.counters.reopens

    def report(self) -> str:
        c = self.counters
        line = f"camera: {self.reconnects} XLink reconnects, lost {c.losses} times, reopened {c.reopens}"
        return line + (f" (last error: {self.last_error})" if self.last_error else "")

    def __enter__(self) -> "ReconnectingSource":
        if self.source is None:
            self.source = self.open_fn()
        self.source.__enter__()  # OakError: the camera never started
        self._entered = True
        self._state = "streaming"
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.source is not None:
            self._retire()
        self._state = "closed"

    def _retire(self) -> None:
        src, self.source = self.source, None
        self.counters.xlink_past += int(getattr(src, "reconnects", 0) or 0)
        try:
            src.close()
        except Exception:  # noqa: BLE001 - closing must not mask the real error
            pass

    def _record(self, e: Exception) -> None:
        self.last_error = str(e)
        self.counters.history = (self.counters.history + [self.last_error])[-5:]

    def _lost(self, e: OakError) -> None:
        self._record(e)
        self._retire()
        self.counters.losses += 1
        self.counters.attempts = 0
        self._state = "reconnecting"
        self._lost_at = self.clock()
        self._next_try = self._lost_at + self.backoff.delay(0)
        log.warning("camera lost: %s; reopening (first try in %.1f s)", e, self.backoff.delay(0))

    def _try_open(self) -> None:
        try:
            src = self.open_fn()
        except OakError as e:
            self._failed(e)
            return
        try:
            src.__enter__()
        except OakError as e:
            try:
                src.close()
            except Exception:  # noqa: BLE001
                pass
            self._failed(e)
            return
        self.source = src
        self.counters.reopens += 1
        self._state = "streaming"
        log.warning("camera back after %d failed attempts (%.1f s without it)",
                    self.counters.attempts, self.clock() - self._lost_at)

    def _failed(self, e: OakError) -> None:
        self._record(e)
        delay = self.backoff.delay(self.counters.attempts + 1)
        self.counters.attempts += 1
        self._next_try = self.clock() + delay
        log.info("camera reopen attempt %d failed: %s; next in %.1f s", self.counters.attempts, e, delay)

    def frames(self, stop=None) -> Iterator[LiveFrame | None]:
        """LiveFrames from whichever camera is open; None while waiting or reconnecting."""
        if not self._entered:
            raise OakError("ReconnectingSource.frames() outside `with source:`")
        while not stopped(stop):
            if self.source is None:
                if self.give_up_s is not None and self.clock() - self._lost_at > self.give_up_s:
                    raise OakError(f"camera gone for {self.give_up_s:.0f} s (last error: {self.last_error})")
                wait = self._next_try - self.clock()
                if wait > 0:
                    self.sleep(min(wait, self.poll_s))
                else:
                    self._try_open()
                if self.source is None:
                    yield None
                    continue
            try:
                for f in self.source.frames(stop):
                    yield f
                return  # stop was set
            except OakError as e:
                self._lost(e)
                yield None
