"""What `run` (live OAK-D) and `replay` (recorded scenes) share around the frame loop.

- start-up: bundles, extrinsic, output paths and serial port, each refused
  before the first frame with one line naming the file and the field;
- the options both commands take (estimator settings, outputs, --max-failed);
- the sinks built from those options, and the end: summary, exit code.
The loop itself is edge.loop.run_frames; the outputs are edge.sinks.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.bundle import Bundle
from edge.estimator import EstimatorConfig
from edge.exitcodes import ExitCode, run_exit_code
from edge.loop import LoopOutcome, Sink
from edge.outputs import OutputError, check_output_dir, check_output_file, check_serial_port
from edge import logs
from edge.sinks import FailureLog, FrameLog, OverlaySink, ResultsSink, SerialSink, StatusSink, Summary
from edge.startup import load_startup, open_oak
from edge.stop import StopFlag
from edge.register import MODES as REGISTER_MODES
from edge.zoom import MODES as ZOOM_MODES
from edge.zoom import SEARCH_SCALES


class StartupError(ValueError):
    """Something refused before the first frame; the message is the one line to print."""


def add_estimator_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads per session")
    p.add_argument("--icp", action="store_true", help="refine each pose by point-to-plane ICP")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false",
                   help="Horn on the voted keypoints only (skip edge.radial_fit)")
    p.add_argument("--max-points", type=int, default=EstimatorConfig.max_points, help="voters per keypoint")
    p.add_argument("--candidates", type=int, default=EstimatorConfig.candidates,
                   help="pose up to this many mask blobs and keep the one the scene supports best (0: one pose)")
    p.add_argument("--max-side", type=int, default=EstimatorConfig.max_side,
                   help="frames wider or taller than this (px) are refused, frame by frame")
    p.add_argument("--max-instances", type=int, default=EstimatorConfig.max_instances,
                   help="poses per object and frame: one per blob the scene supports (1: the best only)")
    add_search_options(p)


def add_search_options(p: argparse.ArgumentParser) -> None:
    """The options that choose how a pose is searched for and trusted: --search-scale, --zoom, --register,
    --no-refine and --ok-unique."""
    lo, hi = SEARCH_SCALES
    p.add_argument("--search-scale", type=float, default=EstimatorConfig.search_scale,
                   help=f"first pass on this fraction ({lo:g}-{hi:g}) of the bundle's grid, to find the object; "
                        "the zoom pass poses it (networks of any grid with a zoom pass)")
    p.add_argument("--zoom", choices=ZOOM_MODES, default=EstimatorConfig.zoom,
                   help="the bundle's magnified second pass for small objects: auto = only when the first pass's "
                        "pose is not ok")
    p.add_argument("--register", choices=REGISTER_MODES, default=EstimatorConfig.register,
                   help="register the model on the posed pixels from rotations over SO(3) and keep it when the "
                        "scene supports it more: auto = for poses that are not ok (edge.register)")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="skip refining each pose on its own segmented points (edge.register.refine)")
    p.add_argument("--ok-unique", action=argparse.BooleanOptionalAction, default=EstimatorConfig.ok_unique,
                   help="an ok pose must be the only pose the scene supports: the registration runs on ok poses "
                        "too, and an equally supported pose 0.1 d away makes the pose low_confidence")


def check_search_scale(value: float) -> None:
    """StartupError unless --search-scale is in edge.zoom.SEARCH_SCALES."""
    lo, hi = SEARCH_SCALES
    if not lo <= value <= hi:
        raise StartupError(f"--search-scale must be in {lo:g}..{hi:g}, got {value}")


def estimator_config(a: argparse.Namespace, **extra) -> EstimatorConfig:
    if a.threads < 1 or a.max_points < 3 or a.max_side < 1 or not 1 <= a.max_instances <= 255:
        raise StartupError("--threads must be >= 1, --max-points >= 3, --max-side >= 1 and --max-instances "
                           "in 1..255 (the wire's instance field)")
    check_search_scale(a.search_scale)
    return EstimatorConfig(threads=a.threads, icp=a.icp, radial_fit=a.radial_fit, max_points=a.max_points,
                           max_side=a.max_side, candidates=a.candidates, max_instances=a.max_instances,
                           search_scale=a.search_scale, zoom=a.zoom, register=a.register, refine=a.refine,
                           ok_unique=a.ok_unique, **extra)


def add_output_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", help="write the BOP results CSV here")
    p.add_argument("--overlays", help="write overlay PNGs into this folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --results file / "
                   "write into a non-empty --overlays folder (never into an input)")
    p.add_argument("--serial", help="stream poses to this serial port, e.g. /dev/ttyACM0")
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--extrinsic", help="JSON camera_to_base 4x4 (metres) for the poses sent over serial")
    p.add_argument("--per-frame", action="store_true", help="print one line per frame")
    p.add_argument("--max-failed", type=float, default=0.0, metavar="FRACTION",
                   help="exit 0 while at most this fraction of frames failed (default 0: any failure gives 4)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


@dataclass
class Outputs:
    """The sinks of a run, in the order the loop feeds them (serial first: latency)."""
    summary: Summary
    serial: SerialSink | None = None
    sinks: list[Sink] = field(default_factory=list)

    def close(self) -> None:
        """Close every sink without a run (start-up failed after they were opened)."""
        for s in self.sinks:
            s.close(LoopOutcome())


def build_outputs(prog: str, bundles: list[Bundle], extrinsic: np.ndarray | None, inputs: list[str | Path],
                  results: str | None = None, overlays: str | None = None, overwrite: bool = False,
                  serial: str | None = None, baudrate: int = 115200, rate_hz: float | None = None,
                  extrinsic_path: str | None = None, per_frame: bool = False, max_failed: float = 0.0,
                  status_every_s: float = 0.0, extra: list[Sink] = ()) -> Outputs:
    """Check every output against the inputs, then open them; StartupError (one line) when refused."""
    if not 0.0 <= max_failed <= 1.0:
        raise StartupError(f"--max-failed must be a fraction in [0, 1], got {max_failed}")
    inputs = list(inputs) + [b.root for b in bundles] + ([extrinsic_path] if extrinsic_path else [])
    try:
        if results:
            check_output_file("--results", results, inputs, overwrite)
        if overlays:
            check_output_dir("--overlays", overlays, inputs, overwrite)
        if serial:
            check_serial_port("--serial", serial)
    except OutputError as e:
        raise StartupError(str(e)) from None
    summary = Summary(bundles)
    sinks: list[Sink] = [summary]
    try:
        if results:
            sinks.append(ResultsSink(results, overwrite))
        if overlays:
            sinks.append(OverlaySink(overlays, bundles))
    except OSError as e:
        Outputs(summary, None, sinks).close()
        raise StartupError(f"cannot open an output: {e}") from None
    log = logs.get(prog.split()[-1])
    link = SerialSink(serial, baudrate, extrinsic, rate_hz or None) if serial else None
    sinks += list(extra)
    sinks.append(FailureLog(log))
    if status_every_s > 0:
        sinks.append(StatusSink(log, status_every_s, link))
    if per_frame:
        sinks.append(FrameLog())
    if link is not None:
        sinks.insert(0, link)
    return Outputs(summary, link, sinks)


def finish(prog: str, outputs: Outputs, outcome: LoopOutcome, max_failed: float) -> int:
    """Log what the serial side did, print the summary (last line JSON); return the exit code."""
    log = logs.get(prog.split()[-1])
    delivered = None
    if outputs.serial is not None:
        outputs.serial.close(outcome)
        delivered = outputs.serial.delivered()
        outputs.summary.serial = outputs.serial.figures()
        log.info("%s", outputs.serial.report())
    code = run_exit_code(outcome, delivered, max_failed)
    if code == ExitCode.SERIAL_UNDELIVERED:
        log.error("nothing was delivered to the serial port %s", outputs.serial.port)
    elif code == ExitCode.FRAMES_FAILED:
        log.error("%d of %d frames failed (more than --max-failed %g)", outcome.failed, outcome.frames, max_failed)
    outputs.summary.exit_code = code
    outputs.summary.print()
    return code


class CameraHealth(Sink):
    """Says when the camera is gone: a warning in the log, and DEGRADED with the CAMERA flag in the
    HEARTBEAT the controller keeps receiving; RUNNING again with the first frame after it is back."""

    name = "camera health"

    def __init__(self, source, serial: SerialSink | None, logger):
        self.source, self.serial, self.log = source, serial, logger
        self.degraded = False

    def _set(self, degraded: bool) -> None:
        if degraded == self.degraded:
            return
        self.degraded = degraded
        if degraded:
            self.log.warning("camera lost (%s); reconnecting", getattr(self.source, "last_error", None) or "no frames")
        else:
            self.log.info("camera back (%s)", self.source.report() if hasattr(self.source, "report") else "")
        if self.serial is not None:
            from firmware_bridge import protocol as P

            self.serial.streamer.set_state(P.LinkState.DEGRADED if degraded else P.LinkState.RUNNING,
                                           int(P.ErrorFlag.CAMERA) if degraded else 0)

    def tick(self) -> None:
        self._set(getattr(self.source, "state", "streaming") == "reconnecting")

    def frame(self, rec) -> None:
        self._set(False)


def run_main(argv: list[str]) -> int:
    """`rcvpose-edge run`: live OAK-D -> estimator -> serial, configured by --config and flags."""
    from edge import config as C
    from edge.estimator import Estimator
    from edge.loop import run_frames
    from edge.service import WatchdogSink, notify

    prog = "rcvpose-edge run"
    p = argparse.ArgumentParser(prog=prog, description="live pose estimation on an OAK-D; settings from "
                                "--config (TOML, see docs/cell.example.toml), flags override the file")
    p.add_argument("--config", help="run configuration (TOML)")
    C.add_flags(p)
    a = p.parse_args(argv)
    try:
        st = C.resolve(a.config, C.overrides(a))
    except C.ConfigError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    log = logs.setup(st["log.level"])
    loaded = load_startup(prog, st["run.bundles"], st["serial.extrinsic"] or None)
    if loaded is None:
        return int(ExitCode.REFUSED)
    bundles, extrinsic = loaded
    for b in bundles:
        log.info("%s", b.summary())
    cfg = EstimatorConfig(threads=st["estimator.threads"], icp=st["estimator.icp"],
                          radial_fit=st["estimator.radial_fit"], zoom=st["estimator.zoom"],
                          min_confidence=None if st["estimator.min_confidence"] == "bundle"
                          else st["estimator.min_confidence"], max_points=st["estimator.max_points"],
                          max_side=st["estimator.max_side"], sensor=st["estimator.sensor"],
                          candidates=st["estimator.candidates"], max_instances=st["estimator.max_instances"],
                          search_scale=st["estimator.search_scale"], register=st["estimator.register"],
                          min_voted_support=st["estimator.min_voted_support"],
                          refine=st["estimator.refine"], ok_min_coverage=st["estimator.ok_min_coverage"],
                          ok_min_visible=st["estimator.ok_min_visible"], ok_unique=st["estimator.ok_unique"],
                          ok_rival_margin=st["estimator.ok_rival_margin"], ok_blob_margin=st["estimator.ok_blob_margin"],
                          ok_max_flush=st["estimator.ok_max_flush"], ok_max_colour=st["estimator.ok_max_colour"],
                          object_threads=st["estimator.object_threads"])
    try:
        outputs = build_outputs(prog, bundles, extrinsic, [], serial=st["serial.port"] or None,
                                baudrate=st["serial.baudrate"], rate_hz=st["serial.rate_hz"],
                                extrinsic_path=st["serial.extrinsic"] or None, per_frame=st["log.per_frame"],
                                max_failed=st["run.max_failed"], status_every_s=st["log.status_every_s"],
                                extra=[WatchdogSink()])
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    stop = StopFlag().install()
    source = open_oak(prog, st["camera.width"], st["camera.height"], st["camera.fps"], st["camera.device"],
                      st["camera.reconnect"], st["camera.ir_dots"])
    if source is None:
        outputs.close()
        return int(ExitCode.NO_FRAMES)
    from edge.sources.oak import OakError

    outputs.sinks.append(CameraHealth(source, outputs.serial, log))
    estimator = Estimator(bundles, cfg)
    try:
        with source:
            outcome = run_frames(source.frames(stop), estimator, outputs.sinks, stop, limit=st["run.frames"],
                                 score=False)
    except OakError as e:  # the pipeline did not start: nothing ran
        print(f"{prog}: {e}", file=sys.stderr)
        notify("STOPPING=1")
        outputs.close()
        return int(ExitCode.NO_FRAMES)
    if hasattr(source, "report"):
        log.info("camera: %s", source.report())
    return finish(prog, outputs, outcome, st["run.max_failed"])
