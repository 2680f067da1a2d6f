"""The loop: frames -> estimator -> (serial, CSV, overlays), and its summary.

Replay (edge.replay) and live (`rcvpose-edge run`, OAK-D) share these parts:
- Summary: counts per status, frame errors, per-stage milliseconds, fps and,
  when ground truth is known, ADD(-S) accuracy at 10% of the diameter, AUC
  and keypoint error.
- SerialOut: poses to the controller through firmware_bridge's streamer
  (never blocks the loop; the streamer drops the oldest when its queue is full).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from edge import metrics
from edge.bundle import Bundle, BundleError, load_bundle
from edge.stop import StopFlag, stopped  # noqa: F401 - re-exported for callers
from edge.estimator import ERROR, LOW_CONFIDENCE, NOT_FOUND, OK, STAGES, EstimatorConfig, PoseResult

STATUSES = (OK, NOT_FOUND, LOW_CONFIDENCE, ERROR)


def load_bundles(dirs: list[str]) -> list[Bundle]:
    """Load and verify every bundle; BundleError (with the folder) on the first bad one."""
    out = []
    for d in dirs:
        try:
            out.append(load_bundle(d))
        except BundleError as e:
            raise BundleError(f"refusing bundle {d}: {e}") from None
    ids = [b.obj_id for b in out]
    if len(set(ids)) != len(ids):
        raise BundleError(f"two bundles for the same obj_id: {ids}")
    return out


@dataclass
class Target:
    """One ground-truth object instance the estimate is scored against."""
    error: float  # ADD(-S) metres; inf when missed
    correct: bool
    keypoint_error: float | None  # mean over the 3 keypoints, metres


@dataclass
class Summary:
    """Running totals of a loop over frames."""
    bundles: list[Bundle]
    frames: int = 0
    frame_errors: int = 0
    statuses: dict[str, int] = field(default_factory=lambda: {s: 0 for s in STATUSES})
    stage_s: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in ("read",) + STAGES})
    frame_s: float = 0.0  # estimator time over all frames
    estimated: int = 0  # frames that reached the estimator
    targets: list[Target] = field(default_factory=list)
    error_reasons: dict[str, int] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    wall_s: float | None = None

    def frame_error(self, reason: str) -> None:
        """A frame that never reached the estimator (unreadable, missing files)."""
        self.frames += 1
        self.frame_errors += 1
        key = reason.split(":")[0][:60]
        self.error_reasons[key] = self.error_reasons.get(key, 0) + 1

    def add(self, results: list[PoseResult], read_s: float, est_s: float, gt: list | None = None) -> list[Target]:
        """Count one estimated frame; score against gt (list of GroundTruth) when given."""
        self.frames += 1
        self.estimated += 1
        self.stage_s["read"] += read_s
        self.frame_s += est_s
        bad = bool(results) and all(r.status == ERROR and r.reason.startswith("bad frame") for r in results)
        if bad:
            self.frame_errors += 1
            key = results[0].reason[:60]
            self.error_reasons[key] = self.error_reasons.get(key, 0) + 1
        for r in results:
            self.statuses[r.status] = self.statuses.get(r.status, 0) + 1
            for s, v in r.timings.items():
                self.stage_s[s] = self.stage_s.get(s, 0.0) + v
        # frame errors are counted as such, not as missed objects (like unreadable frames)
        return self._score(results, gt) if gt is not None and not bad else []

    def _score(self, results: list[PoseResult], gt: list) -> list[Target]:
        out = []
        for b in self.bundles:
            insts = [g for g in gt if g.obj_id == b.obj_id and (g.visib_fract is None or g.visib_fract >= 0.1)]
            if not insts:
                continue
            r = next((x for x in results if x.obj_id == b.obj_id), None)
            errs = [math.inf] * len(insts)
            if r is not None and r.has_pose:
                errs = [metrics.add_or_adi(r.R, r.t, g.R, g.t, b.model_points, b.symmetric) for g in insts]
            best = int(np.argmin(errs))
            for i, (g, e) in enumerate(zip(insts, errs)):
                kp = None
                if i == best and math.isfinite(e) and r.keypoints is not None:
                    kp_gt = b.keypoints @ np.asarray(g.R).T + np.asarray(g.t)
                    kp = float(metrics.keypoint_error(r.keypoints, kp_gt).mean())
                e = e if i == best else math.inf  # one estimate per object: other instances are misses
                out.append(Target(e, metrics.is_correct(e, b.diameter), kp))
        self.targets += out
        return out

    def finish(self) -> None:
        self.wall_s = time.perf_counter() - self.started

    def as_dict(self) -> dict:
        """The summary. ms: per estimated frame for the stages (summed over objects) and
        for "estimate" (the estimator's whole call); "total" is wall time per frame read."""
        wall = self.wall_s if self.wall_s is not None else time.perf_counter() - self.started
        n = max(self.estimated, 1)
        ms = {s: round(v / n * 1000, 2) for s, v in self.stage_s.items()}
        ms["estimate"] = round(self.frame_s / n * 1000, 2)
        ms["total"] = round(wall / max(self.frames, 1) * 1000, 2)
        errs = [t.error for t in self.targets]
        kps = [t.keypoint_error for t in self.targets if t.keypoint_error is not None]
        d = {
            "frames": self.frames,
            "errors": self.frame_errors,
            "statuses": dict(self.statuses),
            "targets": len(self.targets),
            "add_accuracy": (round(sum(t.correct for t in self.targets) / len(self.targets), 4)
                             if self.targets else None),
            "auc": round(metrics.add_auc(np.array(errs)), 4) if errs else None,
            "keypoint_error_mm": round(float(np.mean(kps)) * 1000, 2) if kps else None,
            "fps": round(self.frames / wall, 2) if wall > 0 else None,
            "estimator_fps": round(self.frames / self.frame_s, 2) if self.frame_s > 0 else None,
            "ms": ms,
        }
        if self.error_reasons:
            d["error_reasons"] = dict(self.error_reasons)
        return d

    def print(self, file=None) -> None:
        """Human-readable lines, then the summary as one JSON line (the last line printed)."""
        file = file or sys.stdout
        d = self.as_dict()
        print(f"frames {d['frames']}  frame errors {d['errors']}  statuses {d['statuses']}", file=file)
        for reason, n in d.get("error_reasons", {}).items():
            print(f"  error x{n}: {reason}", file=file)
        if d["targets"]:
            print(f"ADD(-S) accuracy @10% diameter {d['add_accuracy']:.3f} over {d['targets']} targets, "
                  f"AUC {d['auc']:.3f}, keypoint error {d['keypoint_error_mm']} mm", file=file)
        ms = d["ms"]
        stages = "  ".join(f"{k} {v:.1f}" for k, v in ms.items())
        print(f"fps {d['fps']} (estimator alone {d['estimator_fps']})  ms/frame: {stages}", file=file)
        print(json.dumps(d, sort_keys=True), file=file, flush=True)


class SerialOut:
    """Poses to the controller over a serial port (firmware_bridge.streamer).

    Objects with a pose go out as POSE (status OK or LOW_CONFIDENCE); the
    others as STATUS (NOT_FOUND / ERROR), so the controller knows the object
    was looked for.
    """

    def __init__(self, port: str, baudrate: int = 115200, camera_to_base: np.ndarray | None = None,
                 rate_hz: float | None = None):
        from firmware_bridge.streamer import PoseStreamer

        self.streamer = PoseStreamer(port, baudrate=baudrate, rate_hz=rate_hz, camera_to_base=camera_to_base)
        self.streamer.start()
        self.sent = 0
        self.refused = 0
        self.last_error: str | None = None

    def submit(self, results: list[PoseResult], frame_seq: int, capture_s: float | None = None) -> None:
        """capture_s: time.monotonic() at capture (latency = now - capture)."""
        from firmware_bridge import protocol as P
        from firmware_bridge.transform import pose_from_rt

        now = time.monotonic()
        cap_us = int((capture_s if capture_s is not None else now) * 1e6)
        lat_us = max(0, int((now - capture_s) * 1e6)) if capture_s is not None else 0
        for r in results:
            status = P.Status[r.status.upper()]
            try:
                if r.has_pose:
                    msg = pose_from_rt(r.obj_id, r.R, r.t, status=status,
                                       confidence=min(max(r.confidence, 0.0), 1.0), frame_seq=frame_seq & 0xFFFFFFFF,
                                       capture_ts_us=cap_us, latency_us=lat_us)
                else:
                    msg = P.ObjectStatus(obj_id=r.obj_id, status=status, confidence=0.0,
                                         frame_seq=frame_seq & 0xFFFFFFFF, capture_ts_us=cap_us)
                if self.streamer.submit(msg):
                    self.sent += 1
            except ValueError as e:  # a pose the codec refuses must not stop the loop
                self.refused += 1
                self.last_error = f"obj {r.obj_id}: {e}"

    def stats(self) -> dict:
        return self.streamer.stats()

    def close(self) -> None:
        self.streamer.close()


def load_extrinsic(path: str | None) -> np.ndarray | None:
    """camera-to-base 4x4 (metres) from .json ({"camera_to_base": 4x4} or a bare 4x4) or .npy.

    Checked as the serial link checks it (firmware_bridge.transform.CameraToBase:
    finite, rigid, orthonormal, det +1), so a bad file is refused before start.
    """
    if not path:
        return None
    from firmware_bridge.transform import CameraToBase

    return CameraToBase.load(path).matrix()


def load_startup(prog: str, bundle_dirs: list[str], extrinsic: str | None
                 ) -> tuple[list[Bundle], np.ndarray | None] | None:
    """What is refused before start (bundles, extrinsic): the pair, or None after printing why."""
    try:
        return load_bundles(bundle_dirs), load_extrinsic(extrinsic)
    except (BundleError, ValueError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def open_oak(prog: str, width: int, height: int, fps: float):
    """The live OAK-D source, or None after printing why (no camera, bad settings)."""
    from edge.sources import oak

    try:
        return oak.OakSource.open(size=(width, height), fps=fps)
    except oak.OakError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def run_main(argv: list[str]) -> int:
    """`rcvpose-edge run`: live OAK-D -> estimator -> serial."""
    p = argparse.ArgumentParser(prog="rcvpose-edge run", description="live pose estimation on an OAK-D")
    p.add_argument("--bundle", action="append", required=True, help="object bundle folder (repeatable)")
    p.add_argument("--serial", help="serial port to the controller, e.g. /dev/ttyACM0")
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--extrinsic", help="JSON with the camera_to_base 4x4 transform (metres)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0, help="camera frame rate (newest frame wins)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--icp", action="store_true")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false",
                   help="Horn on the voted keypoints only (skip edge.radial_fit)")
    p.add_argument("--frames", type=int, default=0, help="stop after this many frames (0 = until Ctrl-C)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    loaded = load_startup("rcvpose-edge run", a.bundle, a.extrinsic)
    if loaded is None:
        return 2
    bundles, extrinsic = loaded
    from edge.estimator import Estimator
    from edge.sources import oak

    estimator = Estimator(bundles, EstimatorConfig(threads=a.threads, icp=a.icp, radial_fit=a.radial_fit))
    stop = StopFlag().install()
    source = open_oak("rcvpose-edge run", a.width, a.height, a.fps)
    if source is None:
        return 3
    serial = SerialOut(a.serial, a.baudrate, extrinsic) if a.serial else None
    summary = Summary(bundles)
    show = None if a.quiet else (lambda f, rs: print(format_results(f.seq, rs), flush=True))
    rc = 0
    try:
        with source:
            live_loop(source.frames(stop), estimator, summary, serial, show, a.frames)
    except oak.OakError as e:
        print(f"rcvpose-edge run: {e}", file=sys.stderr)
        rc = 3
    finally:
        if serial:
            serial.close()
        summary.finish()
    summary.print()
    return rc


def live_loop(frames, estimator, summary: Summary, serial: SerialOut | None = None, on_frame=None,
              limit: int = 0) -> Summary:
    """frames (LiveFrame iterator) -> estimator -> summary, serial, on_frame(frame, results).

    The estimator never raises for a bad frame; the loop ends when frames ends
    (stop flag, OakError from the source) or after limit frames.
    """
    estimator.warm_up()
    for frame in frames:
        t0 = time.perf_counter()
        results = estimator.estimate(frame.rgb, frame.depth_m(), frame.K)
        summary.add(results, frame.read_s, time.perf_counter() - t0)
        if serial:
            serial.submit(results, frame.seq, frame.capture_s)
        if on_frame:
            on_frame(frame, results)
        if limit and summary.frames >= limit:
            break
    return summary


def format_results(seq: int, results: list[PoseResult]) -> str:
    """One line per frame: status and position (mm) of each object."""
    parts = []
    for r in results:
        if r.has_pose:
            x, y, z = (np.asarray(r.t) * 1000).round(1)
            parts.append(f"obj {r.obj_id} {r.status} t=({x},{y},{z}) mm conf {r.confidence:.2f}")
        else:
            parts.append(f"obj {r.obj_id} {r.status}{' (' + r.reason + ')' if r.reason else ''}")
    return f"frame {seq}: " + "; ".join(parts)


os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
