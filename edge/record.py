"""`rcvpose-edge record OUT_DIR`: live OAK-D frames -> a BOP scene folder.

The recording replays with `rcvpose-edge replay OUT_DIR --bundle ...` and in
tests (no ground truth: poses and timings only).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Iterable


def record(frames: Iterable, writer, limit: int = 0, every: int = 1) -> int:
    """Write frames (LiveFrame-like: rgb, depth_raw, K, depth_scale) with writer.add; returns the count.

    every: keep one frame in `every` (the camera runs faster than disks like). None items
    (a live source waiting for its camera) are skipped.
    """
    n = 0
    i = -1
    for f in frames:
        if f is None:  # no frame yet (the live source yields None while it waits)
            continue
        i += 1
        if i % max(every, 1):
            continue
        writer.add(n, f.rgb, f.depth_raw, f.K, f.depth_scale)
        n += 1
        if limit and n >= limit:
            break
    return n


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-edge record", description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="scene folder to create (BOP layout: rgb/, depth/, scene_camera.json)")
    p.add_argument("--scene-id", type=int, default=1)
    p.add_argument("--frames", type=int, default=0, help="stop after this many frames (0 = until Ctrl-C)")
    p.add_argument("--every", type=int, default=1, help="keep one frame in N")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=15.0)
    p.add_argument("--device", default=None,
                   help="camera to record from: device id (MXID), name, USB port path or IP "
                        "(`rcvpose-edge devices` lists them; default: the first found)")
    p.add_argument("--ir-dots", type=float, default=None, metavar="0..1",
                   help="IR dot projector intensity on models that have one (OAK-D Pro); 0 turns it off")
    a = p.parse_args(argv)
    out = Path(a.out)
    if out.exists() and any(out.iterdir()):
        print(f"rcvpose-edge record: {out} exists and is not empty", file=sys.stderr)
        return 2
    from edge.sources import oak
    from edge.sources.bop_scene import SceneWriter
    from edge.startup import open_oak
    from edge.stop import StopFlag

    stop = StopFlag().install()
    source = open_oak("rcvpose-edge record", a.width, a.height, a.fps, a.device, ir_dots=a.ir_dots)
    if source is None:
        return 3
    writer = SceneWriter(out, a.scene_id)
    failed = False
    try:
        with source:
            record(source.frames(stop), writer, a.frames, a.every)
    except oak.OakError as e:
        failed = True
        print(f"rcvpose-edge record: {e}", file=sys.stderr)
    finally:
        writer.close()  # the JSON files: whatever was recorded stays readable
    n = len(writer.camera)  # frames written, also when the camera failed midway
    print(f"recorded {n} frames into {out}; {source.report()}")
    if not n:
        return 3
    return 7 if failed else 0  # 7: the source failed after frames came (README, exit codes)
