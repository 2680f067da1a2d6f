"""`rcvpose-edge replay`: recorded BOP frames -> estimator -> metrics, CSV, overlays, serial.

    rcvpose-edge replay SCENE_DIR --bundle DIR [--bundle DIR ...]
        [--results out.csv] [--overlays DIR] [--serial PORT] [--icp] [--overwrite] [--max-failed F]

Reads any BOP scene folder (sim_inputs, LM / LM-O / YCB-V test scenes). Bad
frames are reported one line each and the loop goes on; a bad bundle, output
path or serial port is refused before the first frame. The summary's last
line is one JSON object; the exit code says how the run went (README).
"""
from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
from dataclasses import replace
from pathlib import Path

from edge.app import (StartupError, add_estimator_options, add_output_options, add_search_options, build_outputs,
                      check_search_scale, estimator_config, finish)
from edge.startup import load_bundles, load_startup
from edge import logs
from edge.bundle import Bundle, BundleError
from edge.estimator import Estimator, EstimatorConfig
from edge.exitcodes import ExitCode
from edge.loop import Sink, ahead, run_frames
from edge.sinks import ProgressSink, Summary
from edge.stop import StopFlag, stopped

DEMO_SCENES = Path(__file__).resolve().parent.parent / "sim_inputs" / "duck"
DEMO_BUNDLE = DEMO_SCENES / "bundle"


def scene_dirs(path: str | Path) -> list[Path]:
    """A BOP scene folder, or a folder of scene folders (e.g. a split like test/)."""
    p = Path(path)
    if (p / "scene_camera.json").is_file() or (p / "rgb").is_dir():
        return [p]
    subs = sorted(d for d in p.iterdir() if d.is_dir() and (d / "scene_camera.json").is_file()) if p.is_dir() else []
    return subs or [p]


def _count_frames(scenes: list[Path]) -> int:
    n = 0
    for s in scenes:
        try:
            n += len(json.loads((Path(s) / "scene_camera.json").read_text()))
        except (OSError, ValueError, RecursionError):
            pass
    return n


class ReaderFailure:
    """A scene the reader refused as a whole (one failure in the loop, then the next scene)."""

    def __init__(self, scene: Path, reason: str):
        self.scene_id = int(scene.name) if scene.name.isdigit() else 0
        self.im_id = -1
        self.reason = reason


def scene_items(scenes: list[Path], max_side: int | None = None, obj_map: dict[int, int] | None = None):
    """Frames and FrameErrors of every scene; a scene the reader refuses becomes one ReaderFailure.
    obj_map: bundle obj_id -> dataset obj_id (edge.objmap); the ground truth comes renumbered."""
    from edge.objmap import to_bundle_ids
    from edge.sources.bop_scene import read_scene

    kw = {} if max_side is None else {"max_side": max_side}
    for scene in scenes:
        try:
            yield from to_bundle_ids(read_scene(scene, **kw), obj_map or {})
        except Exception as e:  # noqa: BLE001 - a reader bug must not lose the run
            yield ReaderFailure(Path(scene), f"{scene}: {type(e).__name__}: {e}")


class Prefetch:
    """Iterate `items` in a daemon thread, up to `depth` ahead.

    next() returns an item, or None every `poll_s` while the reader is busy
    (so the loop can see its stop flag even if a read blocks), and stops at the end.
    """

    _END = object()

    def __init__(self, items, depth: int = 2, poll_s: float = 0.1):
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._poll_s = poll_s
        self._thread = threading.Thread(target=self._run, args=(items,), name="replay-reader", daemon=True)
        self._thread.start()

    def _put(self, it) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(it, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, items) -> None:
        try:
            for it in items:
                if not self._put(it):
                    return
        except Exception as e:  # noqa: BLE001 - the loop reports it as the source's error
            self._put(e)
        finally:
            self._put(self._END)

    def __iter__(self):
        return self

    def __next__(self):
        try:
            it = self._q.get(timeout=self._poll_s)
        except queue.Empty:
            return None
        if it is self._END:
            raise StopIteration
        if isinstance(it, Exception):
            raise it
        return it

    def close(self) -> None:
        """Stop the reader; a read that blocks (a FIFO, a hung mount) is abandoned, not waited for."""
        self._stop.set()
        self._thread.join(timeout=0.3)


def replay(scenes: list[Path], estimator: Estimator, sinks: list[Sink] = (), progress: bool = False,
           limit: int = 0, stop=None, prefetch: int = 2, max_side: int | None = None,
           obj_map: dict[int, int] | None = None, pipeline: bool = False) -> Summary:
    """Run the estimator over every frame of the scenes through edge.loop; returns the Summary
    (its ``outcome`` says how the loop ended). sinks: more outputs, after the summary.
    pipeline: the reader thread also runs each frame's network pass (edge.loop.ahead)."""
    summary = Summary(estimator.bundles)
    all_sinks: list[Sink] = [summary, *sinks]
    if progress:
        all_sinks.append(ProgressSink(_count_frames(scenes)))
    items = scene_items(scenes, max_side, obj_map)
    if pipeline:
        source = Prefetch(ahead(items, estimator), max(1, prefetch))
    else:
        source = Prefetch(items, prefetch) if prefetch else items
    run_frames(source, estimator, all_sinks, stop, limit=limit)
    return summary


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=None, help="BOP scene folder (or a folder of scenes)")
    p.add_argument("--bundle", action="append", default=None, help="object bundle folder (repeatable)")
    add_estimator_options(p)
    add_output_options(p)
    p.add_argument("--limit", type=int, default=0, help="stop after this many frames")
    p.add_argument("--no-progress", action="store_true")
    add_obj_map_options(p)
    return p


def add_obj_map_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--obj-map", action="append", metavar="BUNDLE_ID=DATASET_ID",
                   help="score bundle object BUNDLE_ID against the dataset's DATASET_ID (repeatable)")
    p.add_argument("--no-model-check", action="store_true",
                   help="do not check the bundles' diameters against the dataset's models_info.json")


def check_objects(prog: str, a, bundles, scenes: list[Path]) -> dict[int, int] | None:
    """The --obj-map, after the diameter check (edge.objmap); None after printing why not."""
    from edge.objmap import check_diameters, parse_obj_map

    try:
        obj_map = parse_obj_map(a.obj_map)
        unknown = sorted(set(obj_map) - {b.obj_id for b in bundles})
        if unknown:
            raise ValueError(f"--obj-map names bundle obj_id {unknown[0]}, which no --bundle has")
        if not a.no_model_check:
            for note in check_diameters(bundles, scenes, obj_map):
                logs.get("replay").info("%s", note)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    return obj_map


def check_scene(prog: str, scene: str | None) -> list[Path] | None:
    """The scene folders of SCENE_DIR, or None after printing why not."""
    if scene is None:
        print(f"{prog}: need SCENE_DIR and at least one --bundle DIR", file=sys.stderr)
        return None
    if not Path(scene).is_dir():
        print(f"{prog}: scene folder {scene} does not exist", file=sys.stderr)
        return None
    scenes = scene_dirs(scene)
    if not any((s / "scene_camera.json").is_file() for s in scenes):
        print(f"{prog}: {scene} is not a BOP scene (no scene_camera.json) nor a folder of scenes", file=sys.stderr)
        return None
    return scenes


def main(argv: list[str]) -> int:
    prog = "rcvpose-edge replay"
    a = _parser(prog).parse_args(argv)
    scenes = check_scene(prog, a.scene)
    if scenes is None or not a.bundle:
        if scenes is not None:
            print(f"{prog}: need at least one --bundle DIR", file=sys.stderr)
        return int(ExitCode.REFUSED)
    loaded = load_startup(prog, a.bundle, a.extrinsic)
    if loaded is None:
        return int(ExitCode.REFUSED)
    bundles, extrinsic = loaded
    log = logs.setup(a.log_level)
    obj_map = check_objects(prog, a, bundles, scenes)
    if obj_map is None:
        return int(ExitCode.REFUSED)
    try:
        cfg = estimator_config(a)
        progress = [] if a.no_progress else [ProgressSink(_count_frames(scenes))]
        outputs = build_outputs(prog, bundles, extrinsic, [str(s) for s in scenes], results=a.results,
                                overlays=a.overlays, overwrite=a.overwrite, serial=a.serial, baudrate=a.baudrate,
                                extrinsic_path=a.extrinsic, per_frame=a.per_frame, max_failed=a.max_failed,
                                extra=progress)
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    for b in bundles:
        log.info("%s", b.summary())
    stop = StopFlag().install()
    estimator = Estimator(bundles, cfg)
    outcome = run_frames(Prefetch(scene_items(scenes, a.max_side, obj_map)), estimator, outputs.sinks, stop,
                         limit=a.limit)
    return finish(prog, outputs, outcome, a.max_failed)


def bench(argv: list[str]) -> int:
    """`rcvpose-edge bench replay`: fps and ms per stage over recorded frames.

    The first --warmup frames (JIT, session start-up, caches) are replayed
    and discarded; then --repeat passes over the scene are timed.
    """
    p = argparse.ArgumentParser(prog="rcvpose-edge bench replay", description=bench.__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=str(DEMO_SCENES / "000001"))
    p.add_argument("--bundle", action="append", default=None)
    p.add_argument("--icp", action="store_true")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-points", type=int, default=EstimatorConfig.max_points)
    p.add_argument("--vote-threads", type=int, default=EstimatorConfig.vote_threads)
    p.add_argument("--prefetch", type=int, default=2, help="frames decoded ahead in a reader thread (0 = inline)")
    p.add_argument("--spin", action="store_true", help="let onnxruntime threads spin (single session only)")
    p.add_argument("--object-threads", type=int, default=EstimatorConfig.object_threads,
                   help="objects of a frame posed at once, one thread each (with --vote-threads 1)")
    p.add_argument("--pipeline", action="store_true",
                   help="run the next frame's network pass in the reader thread while this one is posed")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--limit", type=int, default=0)
    p.add_argument("--max-instances", type=int, default=EstimatorConfig.max_instances,
                   help="poses per object and frame (several copies of one part)")
    p.add_argument("--objects", help="comma-separated object counts, e.g. 1,3,8: fps against the number of "
                                     "objects (copies of the first bundle's object under other obj_ids)")
    add_obj_map_options(p)
    p.add_argument("--separate", action="store_true",
                   help="with --objects: each copy its own network session (one pass per object, as K "
                        "schema-1 bundles), instead of one network for all (a schema-2 bundle)")
    add_search_options(p)
    a = p.parse_args(argv)
    prog = "rcvpose-edge bench replay"
    dirs = a.bundle or [str(DEMO_BUNDLE)]
    try:
        bundles = load_bundles(dirs)
    except BundleError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    scenes = check_scene(prog, a.scene)
    if scenes is None:
        return int(ExitCode.REFUSED)
    for b in bundles:
        print(b.summary())
    obj_map = check_objects(prog, a, bundles, scenes)
    if obj_map is None:
        return int(ExitCode.REFUSED)
    try:
        check_search_scale(a.search_scale)
        if not 1 <= a.max_instances <= 255:
            raise StartupError(f"--max-instances must be in 1..255 (the wire's instance field), got {a.max_instances}")
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    cfg = EstimatorConfig(threads=a.threads, icp=a.icp, max_points=a.max_points, vote_threads=a.vote_threads,
                          radial_fit=a.radial_fit, spinning=a.spin, search_scale=a.search_scale,
                          zoom=a.zoom, register=a.register, refine=a.refine, max_instances=a.max_instances,
                          ok_unique=a.ok_unique, object_threads=a.object_threads)
    if a.object_threads < 1:
        print(f"{prog}: --object-threads must be >= 1, got {a.object_threads}", file=sys.stderr)
        return int(ExitCode.REFUSED)
    stop = StopFlag().install()
    if a.objects:
        try:
            counts = [int(x) for x in a.objects.split(",")]
            if not counts or min(counts) < 1 or max(counts) > 64:
                raise ValueError
        except ValueError:
            print(f"{prog}: --objects must be counts in 1..64 separated by commas, got {a.objects!r}",
                  file=sys.stderr)
            return int(ExitCode.REFUSED)
        return _bench_objects(bundles[0], counts, a.separate, scenes, cfg, a, stop, obj_map)
    estimator = Estimator(bundles, cfg)
    replay(scenes, estimator, limit=a.warmup, stop=stop, obj_map=obj_map)
    shapes: set = set()

    class Shapes(Sink):
        def frame(self, rec):
            shapes.add(rec.frame.rgb.shape[:2])

    sums = []
    for _ in range(a.repeat):
        if stopped(stop):
            break
        s = replay(scenes, estimator, [Shapes()], limit=a.limit, prefetch=a.prefetch, stop=stop, obj_map=obj_map,
                   pipeline=a.pipeline)
        sums.append(s.as_dict())
    if not sums or not sums[0]["frames"]:
        print(f"{prog}: no frames timed", file=sys.stderr)
        return int(ExitCode.INTERRUPTED if stopped(stop) else ExitCode.NO_FRAMES)
    best = max(sums, key=lambda d: d["fps"] or 0)
    print(f"frames {best['frames']} at {sorted(shapes)} (HxW), icp={a.icp}, threads={a.threads}, "
          f"vote_threads={a.vote_threads}, prefetch={a.prefetch}, pipeline={a.pipeline}, spin={a.spin}, "
          f"max_points={a.max_points}, best of {len(sums)}")
    for k, v in best["ms"].items():
        print(f"  {k:<10} {v:8.2f} ms/frame")
    print(f"fps end to end {best['fps']} (estimator alone {best['estimator_fps']}), "
          f"add_accuracy {best['add_accuracy']}")
    lat = best.get("latency_ms")
    if lat:
        print(f"latency frame read -> poses ready: p50 {lat['p50']:.0f} p95 {lat['p95']:.0f} p99 {lat['p99']:.0f} ms")
    print(json.dumps({"bench": "replay", **best}, sort_keys=True))
    return int(ExitCode.OK)


def object_copies(bundle: Bundle, k: int, separate: bool) -> list[Bundle]:
    """k copies of a bundle's object under obj_ids obj_id, obj_id + 1, ...: one network for all
    (the estimator shares a session by network file and runs its pass once per frame, as for
    a schema-2 bundle's objects), or with separate=True each reading its own copy of the
    network file's bytes, so each gets its own session and pass (as k schema-1 bundles)."""
    out = []
    for i in range(k):
        nets = [replace(n, file=n.file.with_name(f"{n.file.stem}.copy{i}{n.file.suffix}")) if separate and i
                else n for n in bundle.networks]
        out.append(replace(bundle, obj_id=bundle.obj_id + i, name=f"{bundle.name}{i}" if i else bundle.name,
                           networks=nets))
    return out


def _bench_objects(bundle: Bundle, counts: list[int], separate: bool, scenes: list[Path], cfg: EstimatorConfig,
                   a, stop, obj_map: dict[int, int]) -> int:
    """fps and ms per stage against the number of objects (see object_copies)."""
    rows = []
    for k in counts:
        if stopped(stop):
            break
        est = Estimator(object_copies(bundle, k, separate), cfg)
        replay(scenes, est, limit=a.warmup, stop=stop, obj_map=obj_map)
        best = max((replay(scenes, est, limit=a.limit, prefetch=a.prefetch, stop=stop, obj_map=obj_map,
                           pipeline=a.pipeline).as_dict()
                    for _ in range(a.repeat)), key=lambda d: d["fps"] or 0)
        rows.append({"objects": k, "fps": best["fps"], "ms": best["ms"], "latency_ms": best.get("latency_ms")})
        print(f"objects {k:>2}: {best['fps']} fps, infer {best['ms']['infer']:.1f} ms, "
              f"vote {best['ms']['vote']:.1f} ms, fit {best['ms']['fit']:.1f} ms, total {best['ms']['total']:.1f} "
              f"ms/frame ({'a network per object' if separate else 'one network for all'})", flush=True)
    if not rows:
        return int(ExitCode.INTERRUPTED)
    print(json.dumps({"bench": "replay objects", "separate": separate, "rows": rows}, sort_keys=True))
    return int(ExitCode.OK)
