"""`rcvpose-edge replay`: recorded BOP frames -> estimator -> metrics, CSV, overlays, serial.

    rcvpose-edge replay SCENE_DIR --bundle DIR [--bundle DIR ...]
        [--results out.csv] [--overlays DIR] [--serial PORT] [--icp]

Reads any BOP scene folder (sim_inputs, LM / LM-O / YCB-V test scenes). Bad
frames get an error status and the loop goes on; a bad bundle is refused
before the first frame. The summary's last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from edge.app import SerialOut, StopFlag, Summary, load_bundles, load_startup, stopped
from edge.bundle import Bundle, BundleError
from edge.estimator import Estimator, EstimatorConfig, PoseResult

DEMO_SCENES = Path(__file__).resolve().parent.parent / "sim_inputs" / "duck"
DEMO_BUNDLE = DEMO_SCENES / "bundle"


def scene_dirs(path: str | Path) -> list[Path]:
    """A BOP scene folder, or a folder of scene folders (e.g. a split like test/)."""
    p = Path(path)
    if (p / "scene_camera.json").is_file() or (p / "rgb").is_dir():
        return [p]
    subs = sorted(d for d in p.iterdir() if d.is_dir() and (d / "scene_camera.json").is_file()) if p.is_dir() else []
    return subs or [p]


def _overlay_poses(results: list[PoseResult], gt: list, bundles: list[Bundle]) -> list[dict]:
    by_id = {b.obj_id: b for b in bundles}
    poses = []
    for g in gt or []:
        if g.obj_id in by_id:
            poses.append({"R": g.R, "t": g.t, "model_points": by_id[g.obj_id].model_points,
                          "kind": "gt", "label": f"GT obj {g.obj_id}"})
    for r in results:
        if r.has_pose:
            poses.append({"R": r.R, "t": r.t, "model_points": by_id[r.obj_id].model_points, "kind": "est",
                          "label": f"obj {r.obj_id} {r.status} conf {r.confidence:.2f}"})
    return poses


def _count_frames(scenes: list[Path]) -> int:
    n = 0
    for s in scenes:
        try:
            n += len(json.loads((Path(s) / "scene_camera.json").read_text()))
        except (OSError, ValueError):
            pass
    return n


class _ReaderError:
    def __init__(self, reason: str):
        self.reason = reason


def _items(scenes: list[Path], read_scene):
    """Frames and FrameErrors of every scene; a scene the reader refuses becomes one _ReaderError."""
    for scene in scenes:
        try:
            yield from read_scene(scene)
        except Exception as e:  # noqa: BLE001 - a reader bug must not lose the run
            yield _ReaderError(f"{scene}: {type(e).__name__}: {e}")


class Prefetch:
    """Iterate `items` in a daemon thread, up to `depth` ahead; next() returns None at the end."""

    _END = object()

    def __init__(self, items, depth: int = 2):
        import queue
        import threading

        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(items,), name="replay-reader", daemon=True)
        self._thread.start()

    def _run(self, items) -> None:
        import queue

        try:
            for it in items:
                while not self._stop.is_set():
                    try:
                        self._q.put(it, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
        finally:
            while not self._stop.is_set():
                try:
                    self._q.put(self._END, timeout=0.1)
                    break
                except queue.Full:
                    continue

    def __iter__(self):
        return self

    def __next__(self):
        it = self._q.get()
        if it is self._END:
            raise StopIteration
        return it

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def replay(scenes: list[Path], estimator: Estimator, results_csv: str | None = None,
           overlays: str | None = None, serial: SerialOut | None = None, progress: bool = True,
           limit: int = 0, stop: StopFlag | None = None, on_frame=None, prefetch: int = 2) -> Summary:
    """Run the estimator over every frame of the scenes; returns the Summary.

    on_frame(frame, results, targets): optional callback per estimated frame.
    prefetch: frames decoded ahead in a reader thread (0 = read inline); PNG
    decoding releases the GIL, so it overlaps voting (one core).
    """
    from edge.sources.bop_scene import FrameError, read_scene
    from edge import overlay
    from edge.results import ResultsWriter

    estimator.warm_up()
    summary = Summary(estimator.bundles)
    writer = ResultsWriter(results_csv) if results_csv else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=_count_frames(scenes) or None, unit="frame", file=sys.stderr, dynamic_ncols=True,
                   leave=False)
    seq = 0
    source = Prefetch(_items(scenes, read_scene), prefetch) if prefetch else _items(scenes, read_scene)
    try:
        while not stopped(stop):
            t_read = time.perf_counter()
            captured = time.monotonic()
            item = next(source, None)
            if item is None:
                break
            if isinstance(item, _ReaderError):
                summary.frame_error(f"reader: {item.reason}")
                if bar is not None:
                    bar.update(1)
                continue
            if isinstance(item, FrameError):
                summary.frame_error(f"{item.reason}")
                if bar is not None:
                    bar.update(1)
                continue
            frame = item
            try:
                depth_m = frame.depth_m()
            except Exception as e:  # noqa: BLE001
                summary.frame_error(f"depth: {e}")
                if bar is not None:
                    bar.update(1)
                continue
            t0 = time.perf_counter()
            results = estimator.estimate(frame.rgb, depth_m, frame.K)
            t1 = time.perf_counter()
            targets = summary.add(results, t0 - t_read, t1 - t0, frame.gt if frame.gt else None)
            seq += 1
            if writer:
                for r in results:
                    if r.has_pose:
                        writer.add(frame.scene_id, frame.im_id, r.obj_id, r.confidence, r.R, r.t, t1 - t0)
            if overlays:
                overlay.write(Path(overlays) / f"{frame.scene_id:06d}_{frame.im_id:06d}.png", frame.rgb,
                              frame.K, _overlay_poses(results, frame.gt, estimator.bundles))
            if serial:
                serial.submit(results, seq, captured)
            if on_frame:
                on_frame(frame, results, targets)
            if bar is not None:
                bar.update(1)
                d = summary.statuses
                bar.set_postfix(ok=d["ok"], err=summary.frame_errors, refresh=False)
            if limit and summary.frames >= limit:
                break
    finally:
        if isinstance(source, Prefetch):
            source.close()
        summary.finish()
        if bar is not None:
            bar.close()
        if writer:
            writer.close()
    return summary


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("scene", nargs="?", default=None, help="BOP scene folder (or a folder of scenes)")
    p.add_argument("--bundle", action="append", default=None, help="object bundle folder (repeatable)")
    p.add_argument("--results", help="write the BOP results CSV here")
    p.add_argument("--overlays", help="write overlay PNGs into this folder")
    p.add_argument("--serial", help="stream poses to this serial port")
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--extrinsic", help="JSON camera_to_base 4x4 for the poses sent over serial")
    p.add_argument("--icp", action="store_true", help="refine each pose by point-to-plane ICP")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false",
                   help="Horn on the voted keypoints only (skip edge.radial_fit)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads per session")
    p.add_argument("--max-points", type=int, default=EstimatorConfig.max_points, help="voters per keypoint")
    p.add_argument("--limit", type=int, default=0, help="stop after this many frames")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--per-frame", action="store_true", help="print one line per frame")
    return p


def main(argv: list[str]) -> int:
    a = _parser("rcvpose-edge replay").parse_args(argv)
    if a.scene is None or not a.bundle:
        print("rcvpose-edge replay: need SCENE_DIR and at least one --bundle DIR", file=sys.stderr)
        return 2
    if not Path(a.scene).is_dir():
        print(f"rcvpose-edge replay: scene folder {a.scene} does not exist", file=sys.stderr)
        return 2
    scenes = scene_dirs(a.scene)
    if not any((s / "scene_camera.json").is_file() for s in scenes):
        print(f"rcvpose-edge replay: {a.scene} is not a BOP scene (no scene_camera.json) nor a folder of scenes",
              file=sys.stderr)
        return 2
    loaded = load_startup("rcvpose-edge replay", a.bundle, a.extrinsic)
    if loaded is None:
        return 2
    bundles, extrinsic = loaded
    for b in bundles:
        print(b.summary(), file=sys.stderr)
    estimator = Estimator(bundles, EstimatorConfig(threads=a.threads, icp=a.icp, max_points=a.max_points,
                                                   radial_fit=a.radial_fit))
    serial = SerialOut(a.serial, a.baudrate, extrinsic) if a.serial else None
    on_frame = None
    if a.per_frame:
        from edge.app import format_results

        def on_frame(frame, results, targets):
            line = format_results(frame.im_id, results)
            if targets:
                line += "  | ADD(-S) " + ", ".join(
                    "miss" if t.error == float("inf") else f"{t.error * 1000:.1f} mm{' ok' if t.correct else ''}"
                    for t in targets)
            print(line, flush=True)
    try:
        summary = replay(scenes, estimator, a.results, a.overlays, serial,
                         progress=not a.no_progress, limit=a.limit, stop=StopFlag().install(), on_frame=on_frame)
    finally:
        if serial:
            serial.close()
    if serial:
        print(f"serial: {serial.sent} poses submitted, streamer {serial.stats()}")
    summary.print()
    return 0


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
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--limit", type=int, default=0)
    a = p.parse_args(argv)
    return _bench(a)


def _bench(a) -> int:
    dirs = a.bundle or [str(DEMO_BUNDLE)]
    try:
        bundles = load_bundles(dirs)
    except BundleError as e:
        print(f"rcvpose-edge bench replay: {e}", file=sys.stderr)
        return 2
    if not Path(a.scene).is_dir():
        print(f"rcvpose-edge bench replay: scene folder {a.scene} does not exist", file=sys.stderr)
        return 2
    for b in bundles:
        print(b.summary())
    estimator = Estimator(bundles, EstimatorConfig(threads=a.threads, icp=a.icp, max_points=a.max_points,
                                                   vote_threads=a.vote_threads, radial_fit=a.radial_fit,
                                                   spinning=a.spin))
    scenes = scene_dirs(a.scene)
    replay(scenes, estimator, progress=False, limit=a.warmup)
    shapes = set()
    sums = []
    for _ in range(a.repeat):
        s = replay(scenes, estimator, progress=False, limit=a.limit, prefetch=a.prefetch,
                   on_frame=lambda f, r, t: shapes.add(f.rgb.shape[:2]))
        sums.append(s.as_dict())
    best = max(sums, key=lambda d: d["fps"] or 0)
    print(f"frames {best['frames']} at {sorted(shapes)} (HxW), icp={a.icp}, threads={a.threads}, "
          f"vote_threads={a.vote_threads}, prefetch={a.prefetch}, spin={a.spin}, "
          f"max_points={a.max_points}, best of {a.repeat}")
    for k, v in best["ms"].items():
        print(f"  {k:<10} {v:8.2f} ms/frame")
    print(f"fps end to end {best['fps']} (estimator alone {best['estimator_fps']}), "
          f"add_accuracy {best['add_accuracy']}")
    print(json.dumps({"bench": "replay", **best}, sort_keys=True))
    return 0
