"""`rcvpose-edge bench voting | replay`: numbers, not pass/fail.

voting: for 1000 / 3000 / 10000 points and keypoint distances 100 / 250 mm,
ms per keypoint (median over repeats after warm-up), keypoint error,
accumulator size, and 3 keypoints + Horn per frame. Inputs are points on
the camera-facing cap of a 60 mm-radius object at 0.8 m with exact radii
plus 2 mm Gaussian noise.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np


def visible_cap(n: int, object_radius: float, rng: np.random.Generator, distance: float = 0.8,
                cap_cos: float = 0.3) -> np.ndarray:
    """n points (n,3) on the camera-facing cap of a sphere object `distance` in front of the camera.

    Only points whose outward normal faces the camera (cos > cap_cos) are
    kept, as a depth camera sees them. Also used by the voting tests.
    """
    centre = np.array([0.0, 0.0, distance])
    dirs = np.empty((0, 3))
    while len(dirs) < n:
        d = rng.normal(size=(4 * n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dirs = np.vstack([dirs, d[-d[:, 2] > cap_cos]])
    return centre + object_radius * dirs[:n]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    from .horn import quaternion_to_matrix

    return quaternion_to_matrix(rng.normal(size=4))


def bench_voting(points_list=(1000, 3000, 10000), distances=(0.10, 0.25), repeats: int = 15,
                 noise: float = 0.002, method: str = "coarse_to_fine", seed: int = 0) -> list[dict]:
    from .horn import absolute_orientation
    from .voting import vote_keypoint_detailed, warm_up

    t0 = time.perf_counter()
    warm_up()
    warm_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    rows = []
    for n in points_list:
        for dist in distances:
            times, errs, frame_times = [], [], []
            shape = None
            for rep in range(repeats + 2):
                pts = visible_cap(n, 0.06, rng)
                centre = np.array([0.0, 0.0, 0.8])
                # 3 keypoints at `dist` from the centre, spread like bbox corners
                R = _random_rotation(rng)
                model_kps = dist * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1]]) / np.sqrt(3)
                kps = model_kps @ R.T + centre
                radii = np.linalg.norm(pts[:, None] - kps[None], axis=2) + rng.normal(scale=noise, size=(n, 3))
                tf = time.perf_counter()
                est = []
                for j in range(3):
                    tk = time.perf_counter()
                    res = vote_keypoint_detailed(pts, radii[:, j], method=method)
                    if rep >= 2:  # first two repeats warm caches
                        times.append(time.perf_counter() - tk)
                        errs.append(float(np.linalg.norm(res.keypoint - kps[j])))
                    est.append(res.keypoint)
                    shape = res.grid_shape
                absolute_orientation(model_kps, np.array(est))
                if rep >= 2:
                    frame_times.append(time.perf_counter() - tf)
            rows.append({
                "points": n, "keypoint_distance_mm": dist * 1000, "method": method,
                "ms_per_keypoint": 1000 * statistics.median(times),
                "ms_per_frame_3kp_horn": 1000 * statistics.median(frame_times),
                "error_mm_median": 1000 * statistics.median(errs), "error_mm_max": 1000 * max(errs),
                "accumulator": list(shape), "accumulator_kib": int(np.prod(shape)) * 4 / 1024,
                "warm_up_s": warm_s,
            })
    return rows


def _print_table(rows: list[dict]) -> None:
    print(f"{'points':>7} {'kp dist':>8} {'ms/kp':>7} {'ms 3kp+Horn':>12} {'err med':>8} {'err max':>8}  accumulator")
    for r in rows:
        print(f"{r['points']:>7} {r['keypoint_distance_mm']:>6.0f}mm {r['ms_per_keypoint']:>7.2f} "
              f"{r['ms_per_frame_3kp_horn']:>12.2f} {r['error_mm_median']:>6.3f}mm {r['error_mm_max']:>6.3f}mm"
              f"  {'x'.join(map(str, r['accumulator']))} ({r['accumulator_kib']:.0f} KiB)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rcvpose-edge bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    v = sub.add_parser("voting", help="voting kernel: ms per keypoint, error, accumulator size")
    v.add_argument("--json", action="store_true", help="one JSON object per line")
    v.add_argument("--repeats", type=int, default=15)
    v.add_argument("--method", default="coarse_to_fine", choices=["coarse_to_fine", "full"])
    v.add_argument("--points", type=int, nargs="+", default=[1000, 3000, 10000])
    v.add_argument("--noise-mm", type=float, default=2.0)
    sub.add_parser("replay", help="replay benchmark (options: rcvpose-edge bench replay -h)", add_help=False)
    args, rest = ap.parse_known_args(argv)
    if args.what == "replay":
        from .replay import bench

        return int(bench(rest) or 0)
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    import numba

    rows = bench_voting(tuple(args.points), repeats=args.repeats, noise=args.noise_mm / 1000, method=args.method)
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(f"voting benchmark: {args.method}, numba threads {numba.get_num_threads()}, "
              f"radius noise {args.noise_mm} mm, warm-up {rows[0]['warm_up_s']:.2f} s")
        _print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
