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

import numpy as np

from export.dataset import write_cache
from export.sim.depth_noise import SENSOR_NOISE
from export.workdir import BINS


def stable_poses(obj, threshold: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n,3,3) world-from-model of the object resting on a z-up plane, and their probabilities.

    trimesh's quasi-static analysis of the mesh's convex hull (independent of any scene).
    """
    import trimesh

    m = trimesh.Trimesh(np.asarray(obj.vertices, np.float64), np.asarray(obj.faces), process=True)
    T, p = trimesh.poses.compute_stable_poses(m, n_samples=1, threshold=threshold)
    if len(T) == 0:
        return np.eye(3)[None], np.ones(1)
    return np.asarray(T)[:, :3, :3], np.asarray(p) / np.sum(p)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, np.float64)
    return Rotation.from_rotvec(a / np.linalg.norm(a) * angle).as_matrix()


def resting_rotation(rng: np.random.Generator, rests: np.ndarray, probs: np.ndarray, elevation=(10.0, 85.0),
                     tilt_deg: float = 12.0, roll_deg: float = 25.0,
                     uniform_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray | None]:
    """Model-to-camera rotation (3,3) of a resting object seen from above (a table-top prior), and
    the support plane's upward normal (3,) in the camera frame (None for a uniform draw).

    A stable pose (by probability), tilted up to tilt_deg, any yaw; the camera at
    an elevation in `elevation` degrees above the support plane, rolled up to
    roll_deg about its axis. uniform_fraction of the draws are uniform rotations.
    """
    from export.sim.camera import look_at
    from export.sim.training import random_rotation

    if rng.random() < uniform_fraction:
        return random_rotation(rng), None
    R_wm = rests[rng.choice(len(rests), p=probs)]
    tilt = _axis_angle(rng.normal(size=3), np.deg2rad(rng.uniform(0, tilt_deg)))
    yaw = _axis_angle([0, 0, 1.0], rng.uniform(0, 2 * np.pi))
    e = np.deg2rad(rng.uniform(*elevation))
    eye = np.array([np.cos(e), 0.0, np.sin(e)])
    R_cw, _ = look_at(eye, np.zeros(3), up=(0.0, 0.0, 1.0))
    roll = _axis_angle([0, 0, 1.0], np.deg2rad(rng.uniform(-roll_deg, roll_deg)))
    return roll @ R_cw @ yaw @ tilt @ R_wm, roll @ R_cw @ np.array([0.0, 0.0, 1.0])


def iter_resting_samples(obj, n: int, seed: int, width: int, height: int, K: np.ndarray, start: int = 0,
                         clutter: bool = True, noise=SENSOR_NOISE["oak-d"], **prior):
    """export.sim's training scenes with the object's orientation from resting_rotation."""
    from export.sim.training import SceneConfig, TrainingScene

    rests, probs = stable_poses(obj)

    class _Resting(TrainingScene):
        def _object_pose(self, rng):
            _, _, c, _ = super()._object_pose(rng)  # keeps the distance and image position draws
            R, up = resting_rotation(np.random.default_rng([seed, 77, int(rng.integers(2**62))]), rests, probs,
                                     **prior)
            return R, c - R @ self.obj.bbox_center, c, up

    scene = _Resting(obj, width, height, K, seed, SceneConfig(clutter=clutter), noise)
    try:
        for i in range(start, start + n):
            yield scene.sample(i)
    finally:
        scene.close()


def render_cache(work: str | Path, count: int, seed: int = 0, width: int = 640, height: int = 480,
                 resize_width: int = 320, resize_height: int = 240, clutter: bool = True, start: int = 0,
                 progress: bool = True, poses: str = "uniform", sensor: str = "oak-d", **sim_options) -> dict:
    """Render count training frames of WORK's object into WORK/cache; returns cache.json's content.

    sensor: the depth model the frames go through (export.sim.depth_noise.SENSOR_NOISE: oak-d, kinect).
    """
    from export.sim.camera import default_K
    from export.sim.depth_noise import sensor_noise
    from export.sim.training import iter_training_samples
    from export.workdir import load_object_mesh, read_object

    work = Path(work)
    obj = load_object_mesh(read_object(work))
    K = default_K(width, height)
    noise = sensor_noise(sensor)
    if poses == "resting":
        samples = iter_resting_samples(obj, count, seed, width, height, K, start=start, clutter=clutter, noise=noise)
    else:
        samples = iter_training_samples(obj, count, seed=seed, width=width, height=height, K=K, clutter=clutter,
                                        start=start, progress=False, noise=noise, **sim_options)
    meta = {"seed": seed, "poses": poses, "render_width": width, "render_height": height, "clutter": clutter,
            "sensor": sensor, "sim_options": {k: repr(v) for k, v in sim_options.items()}}
    return write_cache(samples, work / "cache", resize_width, resize_height, count, meta=meta, progress=progress,
                       part=start)


def missing_ranges(cache_dir: str | Path, total: int, chunk: int = 500) -> list[tuple[int, int]]:
    """(start, count) chunks of frames 0..total-1 that no finished part of the cache holds.

    A part is finished when its cache_PPPPPP.json is written (the last thing write_cache does);
    frames are never counted twice, whatever order parallel parts finished in.
    """
    have = np.zeros(total, bool)
    for p in Path(cache_dir).glob("cache_*.json"):
        info = json.loads(p.read_text())
        a = int(info["part"])
        have[a:a + int(info["count"])] = True
    out = []
    i = 0
    while i < total:
        if have[i]:
            i += 1
            continue
        j = i
        while j < total and not have[j] and j - i < chunk:
            j += 1
        out.append((i, j - i))
        i = j
    return out


def _render_part(args: tuple) -> dict:
    work, start, count, seed, poses, sensor, progress = args
    return render_cache(work, count, seed, start=start, progress=progress, poses=poses, sensor=sensor)


def _render_bins_part(args: tuple) -> dict:
    work, start, count, seed, sensor, progress = args
    return render_bins_cache(work, count, seed, start=start, progress=progress, sensor=sensor)


def _run_parts(cache_dir: Path, total: int, chunk: int, workers: int, part, job) -> int:
    """part(job(start, count, show progress)) for the (start, count) chunks cache_dir lacks of frames
    0..total-1 (missing_ranges), in `workers` processes (0: one per CPU core; rendering is
    single-threaded); returns the frames rendered."""
    import multiprocessing as mp
    import os

    todo = missing_ranges(cache_dir, total, chunk)
    if not todo:
        return 0
    for a, _ in todo:  # shards of an interrupted earlier try of a part
        for stale in Path(cache_dir).glob(f"shard_{a:06d}_*.npz"):
            stale.unlink()
    workers = min(len(todo), workers or os.cpu_count() or 1)
    jobs = [job(a, n, i == 0 and workers == 1) for i, (a, n) in enumerate(todo)]
    if workers == 1:
        for j in jobs:
            part(j)
    else:
        from tqdm import tqdm

        with mp.get_context("spawn").Pool(workers) as pool:
            bar = tqdm(total=sum(n for _, n in todo), desc=f"render ({workers} processes)", unit="frame")
            for info in pool.imap_unordered(part, jobs):
                bar.update(info["count"])
            bar.close()
    return sum(n for _, n in todo)


def render_frames(work: str | Path, total: int, seed: int = 0, poses: str = "uniform", sensor: str = "oak-d",
                  workers: int = 0, chunk: int = 500) -> int:
    """Render what WORK/cache lacks of frames 0..total-1, in `workers` processes (_run_parts);
    returns the frames rendered."""
    return _run_parts(Path(work) / "cache", total, chunk, workers, _render_part,
                      lambda a, n, show: (str(work), a, n, seed, poses, sensor, show))


def render_bins_cache(work: str | Path, count: int, seed: int = 0, width: int = 640, height: int = 480,
                      resize_width: int = 320, resize_height: int = 240, start: int = 0, progress: bool = True,
                      sensor: str = "oak-d") -> dict:
    """Render heap frames start .. start+count-1 of WORK's objects (export.sim.bin_scene.bin_training_frames:
    every object of WORK a target, with copies) into WORK/bins/cache; returns the part's info."""
    from export.sim.bin_scene import FRAMES_PER_HEAP, bin_training_frames
    from export.sim.camera import default_K
    from export.sim.depth_noise import sensor_noise
    from export.workdir import load_object_mesh, read_objects

    objects = [load_object_mesh(o) for o in read_objects(work)]
    frames = bin_training_frames(objects, seed, start, count, width, height, default_K(width, height),
                                 noise=sensor_noise(sensor))
    meta = {"seed": seed, "kind": "bins", "objects": [o.name for o in objects], "frames_per_scene": FRAMES_PER_HEAP,
            "render_width": width, "render_height": height, "sensor": sensor}
    return write_cache(frames, Path(work) / BINS / "cache", resize_width, resize_height, count, meta=meta,
                       progress=progress, part=start)


def render_bins(work: str | Path, total: int, seed: int = 0, sensor: str = "oak-d", workers: int = 0,
                heaps_per_part: int = 25) -> int:
    """Render what WORK/bins/cache lacks of heap frames 0..total-1 (parts of whole heaps), in `workers`
    processes; returns the frames rendered."""
    from export.sim.bin_scene import FRAMES_PER_HEAP

    return _run_parts(Path(work) / BINS / "cache", total, heaps_per_part * FRAMES_PER_HEAP, workers, _render_bins_part,
                      lambda a, n, show: (str(work), a, n, seed, sensor, show))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export samples", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True)
    p.add_argument("--count", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0, help="first sample index (parallel writers use disjoint ranges)")
    p.add_argument("--no-clutter", action="store_true")
    p.add_argument("--poses", choices=("uniform", "resting"), default="uniform",
                   help="object orientations: uniform over SO(3), or resting on a table seen from above "
                        "(stable poses of the mesh, camera elevation 10-85 deg; 20%% uniform)")
    p.add_argument("--sensor", choices=tuple(SENSOR_NOISE), default="oak-d",
                   help="depth model of the frames: OAK-D stereo or Kinect-class structured light")
    a = p.parse_args(argv)
    info = render_cache(a.work, a.count, a.seed, clutter=not a.no_clutter, start=a.start, poses=a.poses,
                        sensor=a.sensor)
    print(json.dumps(info))
    return 0
