"""Exit codes of `rcvpose-edge run | replay | bench replay` (README, "Exit codes").

When several apply, the first in this order wins: interrupted, output failed,
no frames, source failed, serial never delivered, frames failed.
"""
from __future__ import annotations

import signal
from enum import IntEnum


class ExitCode(IntEnum):
    OK = 0  # every frame estimated (not_found and low_confidence are estimates)
    REFUSED = 2  # configuration refused before start: bundle, extrinsic, output path, serial port, options
    NO_FRAMES = 3  # no frame reached the estimator: no camera, empty or unreadable scene, source failed first
    FRAMES_FAILED = 4  # more frames failed (unreadable or error status) than --max-failed allows
    SERIAL_UNDELIVERED = 5  # --serial given, but no POSE/STATUS frame was ever written to the port
    OUTPUT_FAILED = 6  # an output (CSV, overlays, serial) failed during the run
    SOURCE_FAILED = 7  # the source failed after frames came (camera lost for good, reader crashed)
    INTERRUPTED = 130  # SIGINT (Ctrl-C); SIGTERM gives 143 (128 + signal number)


def interrupted_code(signal_name: str | None) -> int:
    """128 + the signal's number (130 SIGINT, 143 SIGTERM); 130 for a stop without a signal."""
    try:
        return 128 + int(signal.Signals[signal_name]) if signal_name else int(ExitCode.INTERRUPTED)
    except KeyError:
        return int(ExitCode.INTERRUPTED)


def run_exit_code(outcome, serial_delivered: int | None = None, max_failed: float = 0.0) -> int:
    """The code of a finished loop (edge.loop.LoopOutcome).

    serial_delivered: frames written to the serial port (None: no --serial).
    max_failed: fraction of frames allowed to fail before FRAMES_FAILED.
    """
    if outcome.interrupted:
        return interrupted_code(outcome.interrupted if outcome.interrupted != "stop" else None)
    if outcome.sink_error or outcome.close_errors:
        return int(ExitCode.OUTPUT_FAILED)
    if outcome.estimated == 0:
        return int(ExitCode.NO_FRAMES)
    if outcome.source_error:
        return int(ExitCode.SOURCE_FAILED)
    if serial_delivered is not None and serial_delivered == 0:
        return int(ExitCode.SERIAL_UNDELIVERED)
    if outcome.failed_fraction > max_failed:
        return int(ExitCode.FRAMES_FAILED)
    return int(ExitCode.OK)
