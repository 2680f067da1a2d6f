"""`make demo`: replay sim_inputs/duck through the shipped bundle, stream the
poses through a pty pair into the controller-side C decoder, print what the
controller received, then the replay summary (its last line is JSON).

When the shipped bundle (sim_inputs/duck/bundle) or the recorded scenes are
absent or refused, the demo says why and exits with status 2.

    python -m edge.demo [--icp] [--limit N] [--show N]
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

from edge.startup import load_bundles
from edge.bundle import BundleError
from edge.estimator import Estimator, EstimatorConfig
from edge.sinks import SerialSink
from edge.stop import StopFlag
from edge.replay import DEMO_BUNDLE, DEMO_SCENES, replay, scene_dirs


def _inputs() -> tuple[list[Path], Path] | str:
    """The recorded scenes and the shipped bundle, or why they cannot be used."""
    scenes = scene_dirs(DEMO_SCENES) if DEMO_SCENES.is_dir() else []
    scenes = [s for s in scenes if (s / "scene_camera.json").is_file()]
    if not scenes:
        return f"no recorded scenes under {DEMO_SCENES}"
    if not (DEMO_BUNDLE / "manifest.json").is_file():
        return f"the shipped bundle {DEMO_BUNDLE} is absent (rcvpose-export builds it)"
    try:
        load_bundles([str(DEMO_BUNDLE)])
    except BundleError as e:
        return str(e)
    return scenes, DEMO_BUNDLE


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m edge.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--icp", action="store_true", help="refine poses by ICP")
    p.add_argument("--limit", type=int, default=0, help="stop after this many frames")
    p.add_argument("--show", type=int, default=5, help="print this many received POSE messages")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(sys.argv[1:] if argv is None else argv)

    from firmware_bridge.pty_link import PtyLink

    found = _inputs()
    if isinstance(found, str):
        print(f"demo: {found}", file=sys.stderr)
        return 2
    scenes, bundle_dir = found
    bundles = load_bundles([str(bundle_dir)])
    print(bundles[0].summary(), flush=True)
    print(f"replaying {', '.join(str(s) for s in scenes)}", flush=True)
    estimator = Estimator(bundles, EstimatorConfig(threads=a.threads, icp=a.icp))
    with PtyLink() as link:
        serial = SerialSink(link.port)
        try:
            summary = replay(scenes, estimator, [serial], progress=True, limit=a.limit, stop=StopFlag().install())
        finally:
            serial.close()
        summary.serial = serial.figures()
        sent = serial.sent
        stats = serial.stats()
        link.wait_for(lambda m: m.get("type") in ("POSE", "STATUS"), sent, timeout=5.0)
        counters = link.close()
    got = link.messages
    kinds = Counter(m.get("type") for m in got)
    brief = {k: stats.get(k) for k in ("submitted", "sent", "dropped", "heartbeats", "bytes_written")}
    print(f"\ncontroller (C pose_decoder on a pty) received {dict(kinds)}; "
          f"host submitted {sent} pose/status messages; streamer {brief}")
    for m in [m for m in got if m.get("type") == "POSE"][:a.show]:
        t = [round(x * 1000, 1) for x in m["t"]]
        print(f"  POSE obj {m['obj_id']} frame {m['frame_seq']} status {m['status']} "
              f"conf {m['confidence']:.2f} t {t} mm q {[round(x, 4) for x in m['q']]}")
    if counters:
        print(f"  decoder counters: {json.dumps(counters)}")
    print()
    summary.print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
