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

from edge.bundle import Bundle, BundleError, load_bundle
from edge.estimator import EstimatorConfig
from edge.exitcodes import ExitCode, run_exit_code
from edge.loop import LoopOutcome, Sink
from edge.outputs import OutputError, check_output_dir, check_output_file, check_serial_port
from edge.sinks import FailureLog, FrameLog, OverlaySink, ResultsSink, SerialSink, Summary
from edge.stop import StopFlag, stopped  # noqa: F401 - re-exported for callers


class StartupError(ValueError):
    """Something refused before the first frame; the message is the one line to print."""


def load_bundles(dirs: list[str]) -> list[Bundle]:
    """Load and verify every bundle; BundleError (with the folder) on the first bad one."""
    out = []
    for d in dirs:
        try:
            out.append(load_bundle(d))
        except BundleError as e:  # the message starts with "bundle DIR:"
            raise BundleError(f"refusing {e}" if str(e).startswith("bundle ") else f"refusing bundle {d}: {e}") from None
    ids = [b.obj_id for b in out]
    if len(set(ids)) != len(ids):
        raise BundleError(f"two bundles for the same obj_id: {ids}")
    return out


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


def add_estimator_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads per session")
    p.add_argument("--icp", action="store_true", help="refine each pose by point-to-plane ICP")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false",
                   help="Horn on the voted keypoints only (skip edge.radial_fit)")
    p.add_argument("--max-points", type=int, default=EstimatorConfig.max_points, help="voters per keypoint")
    p.add_argument("--max-side", type=int, default=EstimatorConfig.max_side,
                   help="frames wider or taller than this (px) are refused, frame by frame")


def estimator_config(a: argparse.Namespace, **extra) -> EstimatorConfig:
    if a.threads < 1 or a.max_points < 3 or a.max_side < 1:
        raise StartupError("--threads must be >= 1, --max-points >= 3 and --max-side >= 1")
    return EstimatorConfig(threads=a.threads, icp=a.icp, radial_fit=a.radial_fit, max_points=a.max_points,
                           max_side=a.max_side, **extra)


def add_output_options(p: argparse.ArgumentParser, results: bool = True) -> None:
    if results:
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


@dataclass
class Outputs:
    """The sinks of a run, in the order the loop feeds them (serial first: latency)."""
    summary: Summary
    serial: SerialSink | None = None
    sinks: list[Sink] = field(default_factory=list)


def build_outputs(prog: str, a: argparse.Namespace, bundles: list[Bundle], extrinsic: np.ndarray | None,
                  inputs: list[str | Path], extra: list[Sink] = ()) -> Outputs:
    """Check every output against the inputs, then open them; StartupError (one line) when refused."""
    if not 0.0 <= a.max_failed <= 1.0:
        raise StartupError(f"--max-failed must be a fraction in [0, 1], got {a.max_failed}")
    inputs = list(inputs) + [b.root for b in bundles] + ([a.extrinsic] if a.extrinsic else [])
    results = getattr(a, "results", None)
    overlays = getattr(a, "overlays", None)
    overwrite = getattr(a, "overwrite", False)
    try:
        if results:
            check_output_file("--results", results, inputs, overwrite)
        if overlays:
            check_output_dir("--overlays", overlays, inputs, overwrite)
        if a.serial:
            check_serial_port("--serial", a.serial)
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
        for s in sinks:
            s.close(LoopOutcome())
        raise StartupError(f"cannot open an output: {e}") from None
    sinks += list(extra)
    sinks.append(FailureLog(prog))
    if a.per_frame:
        sinks.append(FrameLog())
    serial = None
    if a.serial:
        serial = SerialSink(a.serial, a.baudrate, extrinsic)
        sinks.insert(0, serial)
    return Outputs(summary, serial, sinks)


def finish(prog: str, outputs: Outputs, outcome: LoopOutcome, max_failed: float) -> int:
    """Print what the serial side did and the summary (last line JSON); return the exit code."""
    delivered = None
    if outputs.serial is not None:
        outputs.serial.close(outcome)
        delivered = outputs.serial.delivered()
        print(outputs.serial.report(), file=sys.stderr)
    code = run_exit_code(outcome, delivered, max_failed)
    if code == ExitCode.SERIAL_UNDELIVERED:
        print(f"{prog}: nothing was delivered to the serial port {outputs.serial.port}", file=sys.stderr)
    elif code == ExitCode.FRAMES_FAILED:
        print(f"{prog}: {outcome.failed} of {outcome.frames} frames failed (more than --max-failed "
              f"{max_failed:g})", file=sys.stderr)
    outputs.summary.exit_code = code
    outputs.summary.print()
    return code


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
    from edge.estimator import Estimator
    from edge.loop import run_frames

    prog = "rcvpose-edge run"
    p = argparse.ArgumentParser(prog=prog, description="live pose estimation on an OAK-D")
    p.add_argument("--bundle", action="append", required=True, help="object bundle folder (repeatable)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0, help="camera frame rate (newest frame wins)")
    p.add_argument("--frames", type=int, default=0, help="stop after this many frames (0 = until Ctrl-C)")
    add_estimator_options(p)
    add_output_options(p, results=False)
    a = p.parse_args(argv)
    loaded = load_startup(prog, a.bundle, a.extrinsic)
    if loaded is None:
        return int(ExitCode.REFUSED)
    bundles, extrinsic = loaded
    try:
        cfg = estimator_config(a)
        outputs = build_outputs(prog, a, bundles, extrinsic, [])
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    stop = StopFlag().install()
    source = open_oak(prog, a.width, a.height, a.fps)
    if source is None:
        for s in outputs.sinks:
            s.close(LoopOutcome())
        return int(ExitCode.NO_FRAMES)
    from edge.sources.oak import OakError

    estimator = Estimator(bundles, cfg)
    try:
        with source:
            outcome = run_frames(source.frames(stop), estimator, outputs.sinks, stop, limit=a.frames, score=False)
    except OakError as e:  # the pipeline did not start: nothing ran
        print(f"{prog}: {e}", file=sys.stderr)
        for s in outputs.sinks:
            s.close(LoopOutcome())
        return int(ExitCode.NO_FRAMES)
    return finish(prog, outputs, outcome, a.max_failed)
