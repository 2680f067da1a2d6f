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

    every: keep one frame in `every` (the camera runs faster than disks like).
    """
    n = 0
    for i, f in enumerate(frames):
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
    a = p.parse_args(argv)
    out = Path(a.out)
    if out.exists() and any(out.iterdir()):
        print(f"rcvpose-edge record: {out} exists and is not empty", file=sys.stderr)
        return 2
    from edge.app import StopFlag, open_oak
    from edge.sources import oak
    from edge.sources.bop_scene import SceneWriter

    stop = StopFlag().install()
    source = open_oak("rcvpose-edge record", a.width, a.height, a.fps)
    if source is None:
        return 3
    writer = SceneWriter(out, a.scene_id)
    n = 0
    try:
        with source:
            n = record(source.frames(stop), writer, a.frames, a.every)
    except oak.OakError as e:
        print(f"rcvpose-edge record: {e}", file=sys.stderr)
    finally:
        writer.close()  # the JSON files: whatever was recorded stays readable
    print(f"recorded {n} frames into {out}")
    return 0 if n else 3
