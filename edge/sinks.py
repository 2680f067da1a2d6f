"""Outputs of the frame loop (edge.loop): summary, serial, BOP CSV, overlays, progress, logs.

Each sink is built before the first frame, so an output it cannot write is
refused at start (edge.outputs checks the paths); during the run a sink that
fails ends the loop with the reason (LoopOutcome.sink_error).
"""
from __future__ import annotations

import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from edge import metrics
from edge.bundle import Bundle
from edge.estimator import ERROR, LOW_CONFIDENCE, NOT_FOUND, OK, STAGES, PoseResult
from edge.loop import FrameFailure, FrameRecord, LoopOutcome, Sink
from edge.scoring import Target

STATUSES = (OK, NOT_FOUND, LOW_CONFIDENCE, ERROR)
MAX_REASONS = 20  # distinct failure reasons kept in the summary (each is also logged as it happens)


class LatencyHistogram:
    """Latencies in 1 ms bins up to max_ms (the last bin holds the rest): percentiles to 1 ms in
    constant memory, however long a live run lasts."""

    def __init__(self, max_ms: int = 5000):
        self.bins = np.zeros(max_ms + 1, np.int64)
        self.n = 0

    def add(self, seconds: float) -> None:
        self.bins[min(int(seconds * 1000.0), len(self.bins) - 1)] += 1
        self.n += 1

    def percentile(self, q: float) -> float | None:
        """The upper edge (ms) of the bin holding the q-th percentile; None when empty."""
        if not self.n:
            return None
        k = int(np.searchsorted(np.cumsum(self.bins), q / 100.0 * self.n))
        return float(k + 1)

    def as_dict(self) -> dict | None:
        return {f"p{q}": self.percentile(q) for q in (50, 95, 99)} if self.n else None


@dataclass
class Summary(Sink):
    """Running totals: statuses, failures, per-stage ms, fps and, with ground truth, ADD(-S)
    accuracy at 10% of the diameter, AUC over 0-10 cm, keypoint error and the ok poses that
    are wrong (status ok, error above the threshold: what a controller would act on)."""
    bundles: list[Bundle]
    name: str = "summary"
    frames: int = 0
    frame_errors: int = 0
    statuses: dict[str, int] = field(default_factory=lambda: {s: 0 for s in STATUSES})
    stage_s: dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in ("read",) + STAGES})
    frame_s: float = 0.0  # estimator time over all frames
    estimated: int = 0  # frames that reached the estimator
    targets: list[Target] = field(default_factory=list)
    false_positives: int = 0
    error_reasons: dict[str, int] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    wall_s: float | None = None
    outcome: LoopOutcome | None = None
    exit_code: int | None = None
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    serial: dict | None = None  # what the serial link did (set after it closed): written, latency to the wire

    def _reason(self, reason: str) -> None:
        self.frame_errors += 1
        if reason in self.error_reasons or len(self.error_reasons) < MAX_REASONS:
            self.error_reasons[reason] = self.error_reasons.get(reason, 0) + 1
        else:
            self.error_reasons["(other reasons)"] = self.error_reasons.get("(other reasons)", 0) + 1

    def failure(self, f: FrameFailure) -> None:
        self.frames += 1
        self._reason(f.reason)

    def frame(self, rec: FrameRecord) -> None:
        self.frames += 1
        self.estimated += 1
        self.stage_s["read"] += rec.read_s
        self.frame_s += rec.estimate_s
        self.latency.add(rec.latency_s)
        if rec.failed:
            self._reason(rec.failure_reason())
        for r in rec.results:
            self.statuses[r.status] = self.statuses.get(r.status, 0) + 1
            for s, v in r.timings.items():
                self.stage_s[s] = self.stage_s.get(s, 0.0) + v
        if rec.score is not None:
            self.targets += rec.score.targets
            self.false_positives += rec.score.false_positives

    def close(self, outcome: LoopOutcome) -> None:
        self.finish()
        self.outcome = outcome

    def finish(self) -> None:
        if self.wall_s is None:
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
        ok = [t for t in self.targets if t.status == OK]
        d = {
            "frames": self.frames,
            "errors": self.frame_errors,
            "statuses": dict(self.statuses),
            "targets": len(self.targets),
            "add_accuracy": (round(sum(t.correct for t in self.targets) / len(self.targets), 4)
                             if self.targets else None),
            "auc": round(metrics.add_auc(np.array(errs)), 4) if errs else None,
            "keypoint_error_mm": round(float(np.mean(kps)) * 1000, 2) if kps else None,
            "ok_right": sum(t.correct for t in ok),
            "ok_wrong": sum(t.wrong_but_ok for t in ok),
            "false_positives": self.false_positives,
            "fps": round(self.frames / wall, 2) if wall > 0 else None,
            "estimator_fps": round(self.frames / self.frame_s, 2) if self.frame_s > 0 else None,
            "ms": ms,
            "latency_ms": self.latency.as_dict(),
        }
        if self.error_reasons:
            d["error_reasons"] = dict(self.error_reasons)
        if self.serial is not None:
            d["serial"] = dict(self.serial)
        o = self.outcome
        if o is not None:
            for k in ("interrupted", "source_error", "sink_error"):
                if getattr(o, k):
                    d[k] = getattr(o, k)
            if o.close_errors:
                d["close_errors"] = list(o.close_errors)
        if self.exit_code is not None:
            d["exit_code"] = self.exit_code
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
                  f"AUC {d['auc']:.3f}, keypoint error {d['keypoint_error_mm']} mm; "
                  f"ok poses right {d['ok_right']}, wrong {d['ok_wrong']}", file=file)
        for k in ("interrupted", "source_error", "sink_error"):
            if k in d:
                print(f"{k.replace('_', ' ')}: {d[k]}", file=file)
        ms = d["ms"]
        stages = "  ".join(f"{k} {v:.1f}" for k, v in ms.items())
        print(f"fps {d['fps']} (estimator alone {d['estimator_fps']})  ms/frame: {stages}", file=file)
        if d["latency_ms"]:
            lat = d["latency_ms"]
            wire = (d.get("serial") or {}).get("latency_ms")
            print(f"latency capture -> poses p50 {lat['p50']:.0f} p95 {lat['p95']:.0f} p99 {lat['p99']:.0f} ms"
                  + (f"; capture -> bytes on the serial line p50 {wire['p50']:.0f} p95 {wire['p95']:.0f} "
                     f"p99 {wire['p99']:.0f} ms" if wire else ""), file=file)
        print(json.dumps(d, sort_keys=True), file=file, flush=True)


class SerialSink(Sink):
    """Poses to the controller over a serial port (firmware_bridge.streamer).

    Objects with a pose go out as POSE (status OK or LOW_CONFIDENCE); the
    others as STATUS (NOT_FOUND / ERROR), so the controller knows the object
    was looked for. Never blocks the loop (the streamer drops the oldest when
    its queue is full). A pose the codec refuses is counted in ``refused``.
    """

    name = "serial"

    def __init__(self, port: str, baudrate: int = 115200, camera_to_base: np.ndarray | None = None,
                 rate_hz: float | None = None):
        from firmware_bridge.streamer import PoseStreamer

        self.port = port
        self.streamer = PoseStreamer(port, baudrate=baudrate, rate_hz=rate_hz, camera_to_base=camera_to_base)
        self.streamer.start()
        self.sent = 0
        self.refused = 0
        self.last_error: str | None = None
        self._closed = False

    def frame(self, rec: FrameRecord) -> None:
        self.submit(rec.results, rec.seq, rec.capture_s)

    def submit(self, results: list[PoseResult], frame_seq: int, capture_s: float | None = None) -> None:
        """capture_s: time.monotonic() at capture (latency = now - capture)."""
        from firmware_bridge.transform import message_from_result

        now = time.monotonic()
        cap_us = int((capture_s if capture_s is not None else now) * 1e6)
        lat_us = max(0, int((now - capture_s) * 1e6)) if capture_s is not None else 0
        for r in results:
            try:
                if self.streamer.submit(message_from_result(r, frame_seq & 0xFFFFFFFF, cap_us, lat_us)):
                    self.sent += 1
            except ValueError as e:  # a pose the codec refuses must not stop the loop
                self.refused += 1
                self.last_error = f"obj {r.obj_id}: {e}"

    def stats(self) -> dict:
        return self.streamer.stats()

    def delivered(self) -> int:
        """POSE/STATUS frames written to the port (not just queued)."""
        st = self.stats()
        return int(st.get("poses_written", 0))

    def figures(self) -> dict:
        """For the summary: frames written, dropped, refused, and capture-to-wire latency percentiles."""
        st = self.stats()
        return {"written": self.delivered(), "submitted": self.sent, "refused": self.refused,
                "dropped": int(st.get("dropped", 0)), "latency_ms": st.get("latency_ms")}

    def report(self) -> str:
        st = self.stats()
        line = (f"serial {self.port}: {self.sent} pose/status messages submitted, {self.delivered()} written, "
                f"{self.refused} refused by the codec, {st.get('dropped', 0)} dropped")
        if self.last_error:
            line += f"; last refusal: {self.last_error}"
        if st.get("last_error"):
            line += f"; port: {st['last_error']}"
        return line

    def close(self, outcome: LoopOutcome | None = None) -> None:
        if self._closed:
            return
        self._closed = True
        # an interrupted run must end within 2 s: flush less
        timeout = 0.5 if outcome is not None and outcome.interrupted else 2.0
        self.streamer.close(timeout=timeout)


class ResultsSink(Sink):
    """The BOP results CSV (edge.results): one row per estimate with a pose, flushed per row."""

    name = "results"

    def __init__(self, path: str | Path, overwrite: bool = False):
        from edge.results import ResultsWriter

        self.writer = ResultsWriter(path, overwrite=overwrite)

    def frame(self, rec: FrameRecord) -> None:
        for r in rec.results:
            if r.has_pose:
                self.writer.add(rec.scene_id, rec.im_id, r.obj_id, r.confidence, r.R, r.t, rec.estimate_s)

    def close(self, outcome: LoopOutcome | None = None) -> None:
        self.writer.close()


class OverlaySink(Sink):
    """One PNG per frame: the estimates' boxes (green) and the ground truth's (blue)."""

    name = "overlays"

    def __init__(self, folder: str | Path, bundles: list[Bundle]):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.by_id = {b.obj_id: b for b in bundles}

    def frame(self, rec: FrameRecord) -> None:
        from edge import overlay

        f = rec.frame
        poses = []
        for g in getattr(f, "gt", None) or []:
            if g.obj_id in self.by_id:
                poses.append({"R": g.R, "t": g.t, "model_points": self.by_id[g.obj_id].model_points,
                              "kind": "gt", "label": f"GT obj {g.obj_id}"})
        for r in rec.results:
            if r.has_pose:
                poses.append({"R": r.R, "t": r.t, "model_points": self.by_id[r.obj_id].model_points, "kind": "est",
                              "label": f"obj {r.obj_id} {r.status} conf {r.confidence:.2f}"})
        overlay.write(self.folder / f"{rec.scene_id:06d}_{rec.im_id:06d}.png", f.rgb, f.K, poses)


class ProgressSink(Sink):
    """A tqdm bar on stderr (ok count and failures in its postfix)."""

    name = "progress"

    def __init__(self, total: int | None = None, file: IO | None = None):
        from tqdm import tqdm

        self.bar = tqdm(total=total or None, unit="frame", file=file or sys.stderr, dynamic_ncols=True, leave=False)
        self.ok = 0
        self.failed = 0

    def frame(self, rec: FrameRecord) -> None:
        self.ok += sum(r.status == OK for r in rec.results)
        self.failed += rec.failed
        self.bar.update(1)
        self.bar.set_postfix(ok=self.ok, err=self.failed, refresh=False)

    def failure(self, f: FrameFailure) -> None:
        self.failed += 1
        self.bar.update(1)

    def close(self, outcome: LoopOutcome | None = None) -> None:
        self.bar.close()


class FailureLog(Sink):
    """Each failed frame as one warning in the log, as it happens (the loop goes on)."""

    name = "failure log"

    def __init__(self, logger: logging.Logger, max_lines: int = 100):
        self.log, self.max_lines, self.lines = logger, max_lines, 0

    def _line(self, text: str) -> None:
        self.lines += 1
        if self.lines <= self.max_lines:
            self.log.warning("frame failed: %s", text)
        elif self.lines == self.max_lines + 1:
            self.log.warning("more failed frames; the summary counts them")

    def failure(self, f: FrameFailure) -> None:
        self._line(f.reason)

    def frame(self, rec: FrameRecord) -> None:
        if rec.failed:
            self._line(rec.failure_reason())


class StatusSink(Sink):
    """One status line every `every_s` seconds (fps, latency percentiles, statuses, failures,
    serial counters) instead of a line per frame; a live service's heartbeat in the log."""

    name = "status"

    def __init__(self, logger: logging.Logger, every_s: float, serial: "SerialSink | None" = None,
                 clock=time.monotonic):
        self.log, self.every_s, self.serial, self.clock = logger, every_s, serial, clock
        self._reset(clock())

    def _reset(self, now: float) -> None:
        self.t0, self.frames, self.failed = now, 0, 0
        self.statuses = {s: 0 for s in STATUSES}
        self.latency = LatencyHistogram()

    def frame(self, rec: FrameRecord) -> None:
        self.frames += 1
        self.failed += rec.failed
        self.latency.add(rec.latency_s)
        for r in rec.results:
            self.statuses[r.status] = self.statuses.get(r.status, 0) + 1
        self._maybe_log()

    def failure(self, f: FrameFailure) -> None:
        self.frames += 1
        self.failed += 1
        self._maybe_log()

    def tick(self) -> None:
        self._maybe_log()

    def line(self, now: float) -> str:
        dt = max(now - self.t0, 1e-9)
        lat = self.latency.as_dict()
        parts = [f"{self.frames / dt:.1f} fps"]
        if lat:
            parts.append(f"latency p50/p95/p99 {lat['p50']:.0f}/{lat['p95']:.0f}/{lat['p99']:.0f} ms")
        parts.append(" ".join(f"{k} {v}" for k, v in self.statuses.items()))
        parts.append(f"failed {self.failed}")
        if self.serial is not None:
            st = self.serial.stats()
            wire = st.get("latency_ms")
            parts.append(f"serial written {self.serial.delivered()} dropped {st.get('dropped', 0)}"
                         + (f" wire p95 {wire['p95']:.0f} ms" if wire else "")
                         + ("" if st.get("connected", True) else " (port closed)"))
        return ", ".join(parts)

    def _maybe_log(self) -> None:
        now = self.clock()
        if self.every_s > 0 and now - self.t0 >= self.every_s:
            self.log.info("status: %s", self.line(now))
            self._reset(now)


class FrameLog(Sink):
    """One line per frame on stdout: each object's status and position, and its ADD(-S) when scored."""

    name = "frame log"

    def __init__(self, file: IO | None = None):
        self.file = file

    def frame(self, rec: FrameRecord) -> None:
        line = format_results(rec.im_id, rec.results)
        if rec.targets:
            line += "  | ADD(-S) " + ", ".join(
                "miss" if math.isinf(t.error) else f"{t.error * 1000:.1f} mm{' ok' if t.correct else ''}"
                for t in rec.targets)
        print(line, file=self.file or sys.stdout, flush=True)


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
