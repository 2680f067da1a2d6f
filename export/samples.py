"""Render the training set of an object into WORK/cache (export.sim's training-sample API).

Frames are rendered at the camera's size (640x480 by default, like the
recorded frames) and resized to the network's resize size (320x240), as the
edge resizes frames, so the network trains on what it will see. The seed
fixes every frame; the sim_inputs scenes are never part of it.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from export.dataset import write_cache


def render_cache(work: str | Path, count: int, seed: int = 0, width: int = 640, height: int = 480,
                 resize_width: int = 320, resize_height: int = 240, clutter: bool = True, start: int = 0,
                 progress: bool = True, **sim_options) -> dict:
    """Render count training frames of WORK's object into WORK/cache; returns cache.json's content."""
    from export.sim.camera import default_K
    from export.sim.training import iter_training_samples
    from export.workdir import load_object_mesh, read_object

    work = Path(work)
    obj = load_object_mesh(read_object(work))
    K = default_K(width, height)
    samples = iter_training_samples(obj, count, seed=seed, width=width, height=height, K=K, clutter=clutter,
                                    start=start, progress=False, **sim_options)
    meta = {"seed": seed, "render_width": width, "render_height": height, "clutter": clutter,
            "sim_options": {k: repr(v) for k, v in sim_options.items()}}
    return write_cache(samples, work / "cache", resize_width, resize_height, count, meta=meta, progress=progress,
                       part=start)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export samples", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True)
    p.add_argument("--count", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0, help="first sample index (parallel writers use disjoint ranges)")
    p.add_argument("--no-clutter", action="store_true")
    a = p.parse_args(argv)
    info = render_cache(a.work, a.count, a.seed, clutter=not a.no_clutter, start=a.start)
    print(json.dumps(info))
    return 0
