"""The one frame loop: source -> estimator -> sinks, for live, replay, bench and evaluate.

    outcome = run_frames(source, estimator, sinks, stop)

source: an iterable of frames (anything with rgb, K and depth_m(); optionally
gt, scene_id, im_id, seq, capture_s, read_s), of failures (anything with a
``reason`` and no ``rgb``: a frame that could not be read) and of None (no
frame yet: a chance to poll the stop flag). Each frame is estimated, scored
against its ground truth when it has one (edge.scoring), and handed to every
sink in order as a FrameRecord; each failure as a FrameFailure. The loop never
raises for a bad frame; an error of the source or of a sink ends it, and the
outcome says which. Sinks are closed on every way out.

Pipelined: ``run_frames(Prefetch(ahead(source, estimator)), ...)`` runs each frame's
network pass (Estimator.prepare) in the reader's thread as it is read, so the next
frame's network runs while the loop poses this one (Estimator.finish); the poses are the
same, on 2 cores the frames come faster.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

from edge import scoring
from edge.estimator import ERROR, Estimator, PoseResult
from edge.stop import stopped


@dataclass
class FrameRecord:
    """One estimated frame. seq: 0-based index among the frames the loop took.

    read_s: time waiting for and decoding the frame; estimate_s: the estimator's
    call; capture_s: time.monotonic() at capture; latency_s: capture to poses
    ready (the moment the sinks get them). score: None without ground truth.
    """
    seq: int
    scene_id: int
    im_id: int
    frame: Any
    results: list[PoseResult]
    read_s: float
    estimate_s: float
    capture_s: float
    latency_s: float = 0.0
    score: scoring.FrameScore | None = None

    @property
    def targets(self) -> list[scoring.Target]:
        return self.score.targets if self.score is not None else []

    @property
    def failed(self) -> bool:
        """Some object's estimate ended in error (bad input or a failed stage)."""
        return any(r.status == ERROR for r in self.results)

    @property
    def bad_input(self) -> bool:
        """The estimator refused the frame itself (every object: 'bad frame: ...')."""
        return bool(self.results) and all(r.status == ERROR and r.reason.startswith("bad frame")
                                          for r in self.results)

    def failure_reason(self) -> str:
        r = next(x for x in self.results if x.status == ERROR)
        return f"{_where(self.frame, self.scene_id, self.im_id)}: obj {r.obj_id}: {r.reason}"


@dataclass
class FrameFailure:
    """A frame that never reached the estimator; reason names the file and field when known."""
    seq: int
    scene_id: int
    im_id: int
    reason: str


class Sink:
    """An output of the loop. frame() and failure() are called in loop order; tick() on every turn of
    the loop, frames or not (a source waiting for a camera yields None); close() once at the end."""

    name = "sink"

    def tick(self) -> None:
        pass

    def frame(self, rec: FrameRecord) -> None:
        pass

    def failure(self, f: FrameFailure) -> None:
        pass

    def close(self, outcome: "LoopOutcome") -> None:
        pass


@dataclass
class LoopOutcome:
    """How the loop ended. frames: frames taken (estimated + failed)."""
    frames: int = 0
    estimated: int = 0
    failed: int = 0  # unreadable frames + frames with an error status
    interrupted: str | None = None  # the signal name (or "stop") when the stop flag ended it
    source_error: str | None = None
    sink_error: str | None = None
    close_errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def failed_fraction(self) -> float:
        return self.failed / self.frames if self.frames else 0.0


@dataclass
class Ahead:
    """A frame of the source with its network pass already run (ahead): frame, its
    edge.estimator.Prepared, the seconds prepare took, and time.monotonic() when the frame was
    read (its capture time when it has none of its own: the latency counts the network pass)."""
    frame: Any
    prepared: Any
    prepare_s: float
    read_at: float


def ahead(source: Iterable, estimator: Estimator):
    """The items of source, each frame as an Ahead: its network pass (Estimator.prepare) run as it is
    read. None, failures and frames whose depth cannot be read pass as they are (the loop reports them)."""
    for item in source:
        read_at = time.monotonic()
        if item is None or _is_failure(item):
            yield item
            continue
        try:
            depth_m = item.depth_m()
        except (ValueError, TypeError):
            yield item
            continue
        t0 = time.perf_counter()
        prepared = estimator.prepare(item.rgb, depth_m, item.K)
        yield Ahead(item, prepared, time.perf_counter() - t0, read_at)


def _where(frame, scene_id: int, im_id: int) -> str:
    d = getattr(frame, "scene_dir", None)
    return f"{d}/{im_id:06d}" if d is not None else f"scene {scene_id} frame {im_id}"


def _is_failure(item) -> bool:
    return hasattr(item, "reason") and not hasattr(item, "rgb")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_frames(source: Iterable, estimator: Estimator, sinks: Sequence[Sink], stop=None, limit: int = 0,
               score: bool = True, warm_up: bool = True) -> LoopOutcome:
    """Estimate every frame of source, hand each to the sinks; returns the LoopOutcome.

    stop: polled before each frame (edge.stop.StopFlag, threading.Event, None).
    limit: stop after this many frames (0 = until the source ends).
    score: score frames that carry ground truth (frame.gt) with edge.scoring.
    """
    out = LoopOutcome()
    t_start = time.perf_counter()
    if warm_up:
        estimator.warm_up()
    it = iter(source)
    try:
        while True:
            if stopped(stop):
                out.interrupted = getattr(stop, "signal_name", None) or "stop"
                break
            t0 = time.perf_counter()
            captured = time.monotonic()
            try:
                item = next(it)
            except StopIteration:
                break
            except Exception as e:  # noqa: BLE001 - a source that fails ends the run, with the reason
                out.source_error = _one_line(f"{type(e).__name__}: {e}")
                break
            if item is None:
                if not _dispatch(sinks, "tick", None, out):
                    break
                continue
            read_s = time.perf_counter() - t0
            seq = out.frames
            out.frames += 1
            frame = item.frame if isinstance(item, Ahead) else item
            scene_id = int(getattr(frame, "scene_id", 0) or 0)
            im_id = int(getattr(frame, "im_id", getattr(frame, "seq", seq)))
            if _is_failure(item):
                out.failed += 1
                if not _dispatch(sinks, "failure", FrameFailure(seq, scene_id, im_id, _one_line(item.reason)), out):
                    break
            else:
                rec = _estimate(estimator, item, seq, scene_id, im_id, read_s, captured, score)
                if isinstance(rec, FrameFailure):
                    out.failed += 1
                    ok = _dispatch(sinks, "failure", rec, out)
                else:
                    out.estimated += 1
                    out.failed += rec.failed
                    ok = _dispatch(sinks, "frame", rec, out)
                if not ok:
                    break
            if limit and out.frames >= limit:
                break
    finally:
        close = getattr(it, "close", None)
        if callable(close):
            try:
                close()
            except Exception as e:  # noqa: BLE001
                out.close_errors.append(_one_line(f"source: {e}"))
        out.wall_s = time.perf_counter() - t_start
        for s in sinks:
            try:
                s.close(out)
            except Exception as e:  # noqa: BLE001 - every sink gets closed; the error is reported
                out.close_errors.append(_one_line(f"{s.name}: {type(e).__name__}: {e}"))
    return out


def _estimate(estimator: Estimator, item, seq: int, scene_id: int, im_id: int, read_s: float, captured: float,
              score: bool) -> FrameRecord | FrameFailure:
    """item: a frame, or an Ahead (its network pass done: estimate_s counts both parts)."""
    pre = item if isinstance(item, Ahead) else None
    item = pre.frame if pre else item
    read_s = getattr(item, "read_s", None) or read_s
    capture_s = getattr(item, "capture_s", None) or (pre.read_at if pre else captured)
    if pre:
        t0 = time.perf_counter()
        results = estimator.finish(pre.prepared)
        est_s = pre.prepare_s + time.perf_counter() - t0
    else:
        try:
            depth_m = item.depth_m()
        except (ValueError, TypeError) as e:
            return FrameFailure(seq, scene_id, im_id, _one_line(f"{_where(item, scene_id, im_id)}: depth: {e}"))
        t0 = time.perf_counter()
        results = estimator.estimate(item.rgb, depth_m, item.K)
        est_s = time.perf_counter() - t0
    latency = max(0.0, time.monotonic() - capture_s)
    rec = FrameRecord(seq, scene_id, im_id, item, results, read_s, est_s, capture_s, latency)
    gt = getattr(item, "gt", None)
    if score and gt and not rec.bad_input:
        rec.score = scoring.score_frame(results, gt, estimator.bundles)
    return rec


def _dispatch(sinks: Sequence[Sink], method: str, arg, out: LoopOutcome) -> bool:
    """Call method on every sink; False (and out.sink_error) when one fails: the run ends."""
    for s in sinks:
        try:
            getattr(s, method)(*(() if arg is None else (arg,)))
        except Exception as e:  # noqa: BLE001 - an output that fails must not lose the summary
            out.sink_error = _one_line(f"{s.name}: {type(e).__name__}: {e}")
            return False
    return True
