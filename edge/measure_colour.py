"""`rcvpose-edge colour`: the part's colour as the cell's camera sees it, from recorded frames.

The ok rule's colour check (edge.colour) compares the chromaticity of the pixels a pose shows
with the part's colour in the bundle: the sRGB triple the integrator gave to `new-object --colour`,
or none. Under the cell's light and the camera's white balance the part looks another colour
than that triple, and beyond the tolerance (`estimator.ok_max_colour`, 0.1) every right pose
would be low_confidence. This command measures it instead:

    rcvpose-edge record --out cell_frames ...           # the parts in the cell, under its light
    rcvpose-edge colour --bundle B cell_frames --out B_cell

1. The frames are estimated with the colour check off, every other ok rule on.
2. For each ok pose, the median chromaticity c = (R, G) / (R + G + B) of the bright pixels it
   shows (edge.colour.seen_chromaticity, on the full frame).
3. Per object: the median over its ok poses, m, and the spread |c - m| over them (median, 95th
   percentile), and how far the bundle's own colour is from m.
4. With --out: a copy of the bundle whose manifest carries, for every object with at least
   --min-poses ok poses, an sRGB colour of chromaticity m (edge.colour.colour_of); the copy is
   loaded and checked like any bundle before the command ends.

A bundle that reached no ok threshold on its held-out frames has no ok pose to measure:
--min-confidence sets one for this measurement (show the part alone, in several poses).

Exit codes: 0 measured (the report names any object with too few ok poses); 2 refused (options,
bundle, scene, --out); 3 no frame estimated, or no object with --min-poses ok poses (nothing
measured); 6 --out could not be written; 130 (Ctrl-C) or 143 (SIGTERM) interrupted, nothing written.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from edge import colour
from edge.app import StartupError, add_estimator_options, estimator_config
from edge.bundle import MANIFEST, BundleError, load_objects, write_manifest
from edge.estimator import OK, Estimator
from edge.exitcodes import ExitCode, interrupted_code
from edge.files import read_json
from edge.loop import FrameRecord, Sink, run_frames
from edge.outputs import OutputError, check_output_dir
from edge.replay import Prefetch, check_scene, scene_items
from edge.startup import load_bundles
from edge.stop import StopFlag, stopped

MIN_POSES = 5


@dataclass
class Reading:
    """Chromaticities (n,2) of one object's ok poses and the frames (scene_id, im_id) they come from."""
    chroma: list = field(default_factory=list)
    frames: list = field(default_factory=list)


class ColourSink(Sink):
    """Reads the chromaticity each ok pose shows (edge.colour.seen_chromaticity), per obj_id."""

    def __init__(self, estimator: Estimator):
        self.objects = {o.bundle.obj_id: o for o in estimator.objects}
        cfg = estimator.config
        self.distance, self.sensor = cfg.inlier_distance, cfg.sensor
        self.readings = {k: Reading() for k in self.objects}
        self.frames = 0

    def frame(self, rec: FrameRecord) -> None:
        self.frames += 1
        depth = None
        for r in rec.results:
            if r.status != OK or r.obj_id not in self.objects:
                continue
            if depth is None:
                depth = rec.frame.depth_m()
            c = colour.seen_chromaticity(self.objects[r.obj_id].surface, r.R, r.t, rec.frame.K, rec.frame.rgb, depth,
                                         self.distance, self.sensor)
            if np.all(np.isfinite(c)):
                self.readings[r.obj_id].chroma.append(c)
                self.readings[r.obj_id].frames.append((rec.scene_id, rec.im_id))


@dataclass
class ObjectColour:
    """What was measured of one object: n ok poses read; median chromaticity (2,) (NaN without poses);
    spread: |c - median| over the poses, (median, 95th percentile); known: the bundle's colour and its
    chromaticity distance from the median (None without one); rgb: an sRGB colour of the median."""
    name: str
    obj_id: int
    n: int
    median: np.ndarray
    spread: tuple[float, float]
    known: tuple[int, int, int] | None
    known_distance: float | None
    rgb: tuple[int, int, int] | None
    farthest: tuple[int, int, float] | None = None  # (scene_id, im_id, |c - median|) of the pose farthest off
    no_threshold: bool = False  # the bundle reached no ok threshold on its held-out frames (none given either)

    def as_dict(self) -> dict:
        return {"name": self.name, "obj_id": self.obj_id, "ok_poses": self.n,
                "chromaticity": [round(float(x), 4) for x in self.median] if self.n else None,
                "spread_median": round(self.spread[0], 4), "spread_p95": round(self.spread[1], 4),
                "bundle_colour": list(self.known) if self.known else None,
                "bundle_colour_distance": None if self.known_distance is None else round(self.known_distance, 4),
                "measured_colour": list(self.rgb) if self.rgb else None,
                "farthest": None if self.farthest is None else
                {"scene_id": self.farthest[0], "im_id": self.farthest[1], "distance": round(self.farthest[2], 4)}}


def summarise(name: str, obj_id: int, reading: Reading, known: tuple[int, int, int] | None) -> ObjectColour:
    """The median chromaticity of an object's readings, their spread about it, and the known colour's distance."""
    c = np.asarray(reading.chroma, np.float64).reshape(-1, 2)
    if len(c) == 0:
        return ObjectColour(name, obj_id, 0, np.full(2, np.nan), (float("nan"),) * 2, known, None, None)
    m = np.median(c, axis=0)
    d = np.linalg.norm(c - m, axis=1)
    far = None if known is None else float(np.linalg.norm(colour.chromaticity(np.asarray(known)) - m))
    i = int(np.argmax(d))
    return ObjectColour(name, obj_id, len(c), m, (float(np.median(d)), float(np.percentile(d, 95))), known, far,
                        colour.colour_of(m), (*reading.frames[i], float(d[i])))


def with_colours(manifest: dict, colours: dict[int, tuple[int, int, int]]) -> dict:
    """The manifest with object.colour (schema 1) or objects[k].colour (schema 2) set for each obj_id given."""
    m = json.loads(json.dumps(manifest))
    for o in m["objects"] if "objects" in m else [m["object"]]:
        if o.get("obj_id") in colours:
            o["colour"] = list(colours[o["obj_id"]])
    return m


def write_bundle(src: Path, out: Path, colours: dict[int, tuple[int, int, int]]) -> None:
    """A copy of bundle src in the (checked, empty or --overwrite) folder out, with the colours in its
    manifest; loaded and verified before it counts (BundleError if it does not load)."""
    shutil.copytree(src, out, dirs_exist_ok=True)
    manifest = read_json(out / MANIFEST, f"{out / MANIFEST}", 1 << 20)
    write_manifest(out, with_colours(manifest, colours))
    load_objects(out)


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=None, help="BOP scene folder (or a folder of scenes), e.g. from "
                                                          "`rcvpose-edge record`")
    p.add_argument("--bundle", action="append", default=None, help="object bundle folder (repeatable)")
    add_estimator_options(p)
    p.add_argument("--min-confidence", type=float, default=None,
                   help="the ok threshold for this measurement (default: each bundle's own)")
    p.add_argument("--min-poses", type=int, default=MIN_POSES,
                   help=f"ok poses an object needs for its colour to be written (default {MIN_POSES})")
    p.add_argument("--limit", type=int, default=0, help="stop after this many frames")
    p.add_argument("--out", help="write a copy of the (one) --bundle with the measured colours here")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    p.add_argument("--json", action="store_true", help="one JSON object per object instead of the table")
    return p


def _checked(prog: str, a) -> tuple[list, list[Path], Path | None] | None:
    """(bundles, scenes, out folder) once every option is accepted; None after printing why not."""
    scenes = check_scene(prog, a.scene)
    if scenes is None:
        return None
    try:
        if not a.bundle:
            raise StartupError("need at least one --bundle DIR")
        if a.min_confidence is not None and not 0 <= a.min_confidence <= 1:
            raise StartupError(f"--min-confidence must be in [0, 1], got {a.min_confidence}")
        if a.min_poses < 1:
            raise StartupError(f"--min-poses must be >= 1, got {a.min_poses}")
        if a.out and len(a.bundle) != 1:
            raise StartupError(f"--out writes one bundle: give one --bundle, not {len(a.bundle)}")
        bundles = load_bundles(a.bundle)
        out = check_output_dir("--out", a.out, [*a.bundle, a.scene], a.overwrite) if a.out else None
    except (StartupError, BundleError, OutputError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    return bundles, scenes, out


def main(argv: list[str]) -> int:
    prog = "rcvpose-edge colour"
    a = _parser(prog).parse_args(argv)
    checked = _checked(prog, a)
    if checked is None:
        return int(ExitCode.REFUSED)
    bundles, scenes, out = checked
    try:
        cfg = estimator_config(a, ok_max_colour=1.0, min_confidence=a.min_confidence)
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    stop = StopFlag().install()
    estimator = Estimator(bundles, cfg)
    sink = ColourSink(estimator)
    outcome = run_frames(Prefetch(scene_items(scenes, a.max_side)), estimator, [sink], stop, limit=a.limit)
    if outcome.interrupted or stopped(stop):
        print(f"{prog}: interrupted after {sink.frames} frames; nothing written", file=sys.stderr)
        return interrupted_code(getattr(stop, "signal_name", None))
    found = [replace(summarise(o.bundle.name, o.bundle.obj_id, sink.readings[o.bundle.obj_id], o.bundle.colour),
                     no_threshold=math.isinf(o.min_confidence)) for o in estimator.objects]
    _report(found, sink.frames, a.json, a.min_poses)
    measured = {f.obj_id: f.rgb for f in found if f.n >= a.min_poses}
    if sink.frames == 0 or not measured:
        print(f"{prog}: nothing measured: no object has {a.min_poses} ok poses in {sink.frames} frames", file=sys.stderr)
        return int(ExitCode.NO_FRAMES)
    if out is not None:
        try:
            write_bundle(Path(a.bundle[0]), out, measured)
        except (OSError, BundleError) as e:
            print(f"{prog}: --out {out}: {e}", file=sys.stderr)
            return int(ExitCode.OUTPUT_FAILED)
        print(f"wrote {out}: " + ", ".join(f"{f.name} colour {','.join(map(str, f.rgb))}" for f in found
                                            if f.obj_id in measured))
    return int(ExitCode.OK)


def _report(found: list[ObjectColour], frames: int, as_json: bool, min_poses: int) -> None:
    if as_json:
        for f in found:
            print(json.dumps(f.as_dict(), sort_keys=True))
        return
    print(f"{frames} frames; chromaticity (R, G) / (R + G + B) of the pixels each ok pose shows")
    for f in found:
        if f.n == 0:
            why = (": its bundle reached no ok threshold (--min-confidence sets one, the part alone in view)"
                   if f.no_threshold else "")
            print(f"  {f.name} (obj_id {f.obj_id}): no ok pose to read{why}")
            continue
        known = ("no colour in the bundle" if f.known is None else
                 f"bundle colour {','.join(map(str, f.known))} is {f.known_distance:.3f} from it")
        few = "" if f.n >= min_poses else f"; fewer than {min_poses} poses: not written"
        print(f"  {f.name} (obj_id {f.obj_id}): {f.n} ok poses, chromaticity {f.median[0]:.3f} {f.median[1]:.3f} "
              f"(sRGB {','.join(map(str, f.rgb))}), spread median {f.spread[0]:.3f} / p95 {f.spread[1]:.3f} "
              f"(farthest {f.farthest[2]:.3f}: scene {f.farthest[0]} frame {f.farthest[1]}); {known}{few}")
