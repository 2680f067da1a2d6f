"""ADD(-S) accuracy of a bundle on recorded BOP scenes (what an export is judged by).

For each frame: edge.estimator (networks -> mask -> back-project -> vote ->
Horn, ICP off unless asked) and, against the ground truth of the bundle's
object, ADD (ADI for symmetric objects; BOP toolkit definitions) with the
pose correct when the error < 10% of the diameter. A missing pose counts as
wrong. Also the mean keypoint error (voted vs ground-truth keypoints).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def evaluate_scene(bundle_dir: str | Path, scene_dir: str | Path, icp: bool = False, threads: int = 2,
                   limit: int = 0) -> dict:
    """Figures of one bundle on one scene folder."""
    from edge import metrics
    from edge.bundle import load_bundle
    from edge.estimator import Estimator, EstimatorConfig
    from edge.geometry import transform
    from edge.sources.bop_scene import FrameError, read_scene

    b = load_bundle(bundle_dir)
    est = Estimator([b], EstimatorConfig(icp=icp, threads=threads))
    est.warm_up()
    errors, kp_err, statuses, times = [], [], {}, []
    for n, fr in enumerate(read_scene(scene_dir)):
        if limit and n >= limit:
            break
        if isinstance(fr, FrameError):
            statuses["unreadable"] = statuses.get("unreadable", 0) + 1
            continue
        gts = [g for g in fr.gt if g.obj_id == b.obj_id]
        if not gts:
            continue
        g = gts[0]
        t0 = time.perf_counter()
        res = est.estimate(fr.rgb, fr.depth_m(), fr.K)[0]
        times.append(time.perf_counter() - t0)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if res.has_pose:
            f = metrics.adi if b.symmetric else metrics.add
            errors.append(f(res.R, res.t, g.R, g.t, b.model_points))
        else:
            errors.append(np.inf)
        if res.keypoints is not None:
            kp_err.append(float(np.mean(metrics.keypoint_error(res.keypoints, transform(b.keypoints, g.R, g.t)))))
    e = np.asarray(errors, np.float64)
    return {"scene": str(scene_dir), "frames": int(len(e)),
            "add_accuracy": float(np.mean(e < 0.1 * b.diameter)) if len(e) else 0.0,
            "add_median_mm": float(np.median(e) * 1000) if len(e) else None,
            "keypoint_error_mean_mm": float(np.mean(kp_err) * 1000) if kp_err else None,
            "statuses": statuses, "ms_per_frame": float(np.mean(times) * 1000) if times else None,
            "precision": sorted({n.precision for n in b.networks}), "icp": icp}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("scenes", nargs="+", help="BOP scene folders")
    p.add_argument("--icp", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int, default=0)
    p.add_argument("--json", help="also write the figures here")
    a = p.parse_args(argv)
    out = [evaluate_scene(a.bundle, s, a.icp, a.threads, a.limit) for s in a.scenes]
    for r in out:
        print(f"{r['scene']}: ADD<10%d {100 * r['add_accuracy']:.1f}% of {r['frames']} frames, "
              f"median ADD {r['add_median_mm']:.1f} mm, keypoint error {r['keypoint_error_mean_mm']} mm, "
              f"{r['ms_per_frame']:.0f} ms/frame, {r['statuses']} [{','.join(r['precision'])}]")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0
