"""ADD(-S) accuracy of a bundle on recorded BOP scenes (what an export is judged by).

For each frame: edge.estimator (networks -> mask -> back-project -> vote ->
Horn -> radial fit unless --no-radial-fit, ICP off unless asked) and, against the ground truth of the bundle's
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
                   limit: int = 0, radial_fit: bool = True) -> dict:
    """Figures of one bundle on one scene folder."""
    from edge import metrics
    from edge.bundle import load_bundle
    from edge.estimator import Estimator, EstimatorConfig
    from edge.geometry import transform
    from edge.sources.bop_scene import FrameError, read_scene

    b = load_bundle(bundle_dir)
    est = Estimator([b], EstimatorConfig(icp=icp, threads=threads, radial_fit=radial_fit))
    est.warm_up()
    errors, kp_err, statuses, times, conf = [], [], {}, [], []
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
            conf.append(res.confidence)
        else:
            conf.append(np.nan)
            errors.append(np.inf)
        if res.keypoints is not None:
            kp_err.append(float(np.mean(metrics.keypoint_error(res.keypoints, transform(b.keypoints, g.R, g.t)))))
    e, c = np.asarray(errors, np.float64), np.asarray(conf, np.float64)
    right = e < 0.1 * b.diameter
    return {"scene": str(scene_dir), "frames": int(len(e)),
            "add_accuracy": float(np.mean(e < 0.1 * b.diameter)) if len(e) else 0.0,
            "add_median_mm": float(np.median(e) * 1000) if len(e) else None,
            "keypoint_error_mean_mm": float(np.mean(kp_err) * 1000) if kp_err else None,
            "confidence_right": _spread(c[right]), "confidence_wrong": _spread(c[~right & np.isfinite(c)]),
            "statuses": statuses, "ms_per_frame": float(np.mean(times) * 1000) if times else None,
            "precision": sorted({n.precision for n in b.networks}), "icp": icp,
            "radial_fit": radial_fit}


def _spread(x: np.ndarray) -> dict | None:
    """min / median / max of a sample (what a threshold is chosen from), None when empty."""
    return {"n": int(len(x)), "min": float(x.min()), "median": float(np.median(x)), "max": float(x.max())} \
        if len(x) else None


def oracle_radius(bundle_dir: str | Path, scene_dir: str | Path, max_points: int = 2000, limit: int = 0) -> dict:
    """Which stage fails: the bundle's mask with exact radii, and the ground-truth mask with exact radii.

    Exact radius r = ||X - R k - t|| from the recorded (noisy) depth and the
    ground-truth pose; then voting + Horn as on the edge. Also the mean IoU of
    the predicted mask against the visible ground-truth mask, on the network grid.
    """
    from edge import geometry, horn, metrics, voting
    from edge.bundle import load_bundle
    from edge.infer import BundleNetworks, output_to_frame_pixels, preprocess, scale_intrinsics
    from edge.sources.bop_scene import FrameError, read_scene

    b = load_bundle(bundle_dir)
    nets = BundleNetworks(b, threads=2)
    hw = (b.input.resize_height, b.input.resize_width)
    ious, ok, rad_err = [], {"predicted_mask": 0, "gt_mask": 0}, []
    n = 0
    for k, fr in enumerate(read_scene(scene_dir)):
        if limit and k >= limit:
            break
        if isinstance(fr, FrameError) or not any(g.obj_id == b.obj_id for g in fr.gt):
            continue
        gi = [g.obj_id for g in fr.gt].index(b.obj_id)
        g, d = fr.gt[gi], fr.depth_m()
        rows, cols = output_to_frame_pixels(hw, d.shape)
        ds, Ks = d[rows][:, cols], scale_intrinsics(fr.K, hw, d.shape)
        outs = nets.run(preprocess(fr.rgb, b.input))
        seg = outs[0].seg
        masks = {"predicted_mask": seg > b.seg_threshold, "gt_mask": fr.mask_visib(gi)[rows][:, cols]}
        m_p, m_g = masks["predicted_mask"], masks["gt_mask"]
        ious.append(float((m_p & m_g).sum() / max((m_p | m_g).sum(), 1)))
        n += 1
        kc = geometry.transform(b.keypoints, g.R, g.t)
        for name, mask in masks.items():
            pts, pix = geometry.backproject(ds, Ks, mask)
            if len(pts) < 30:
                continue
            r = np.linalg.norm(pts[:, None] - kc[None], axis=2).astype(np.float32)
            if name == "predicted_mask":  # the network's radius error against the exact radius, metres
                pred = np.zeros_like(r)
                for o in outs:
                    pred[:, list(o.keypoints)] = o.radius[:, pix[:, 1], pix[:, 0]].T * b.radius_scale
                rad_err.append(float(np.mean(np.abs(pred - r))))
            step = max(1, len(pts) // max_points)
            pts, r = pts[::step], r[::step]
            kp, _ = voting.vote_keypoints(pts, np.ascontiguousarray(r))
            R, t = horn.absolute_orientation(b.keypoints, kp)
            ok[name] += metrics.add(R, t, g.R, g.t, b.model_points) < 0.1 * b.diameter
    return {"scene": str(scene_dir), "frames": n, "mask_iou": float(np.mean(ious)) if ious else 0.0,
            "add_accuracy_exact_radii_predicted_mask": ok["predicted_mask"] / max(n, 1),
            "add_accuracy_exact_radii_gt_mask": ok["gt_mask"] / max(n, 1),
            "radius_error_mm": float(np.mean(rad_err) * 1000) if rad_err else None}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export evaluate", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("scenes", nargs="+", help="BOP scene folders")
    p.add_argument("--icp", action="store_true")
    p.add_argument("--no-radial-fit", dest="radial_fit", action="store_false",
                   help="Horn on the voted keypoints only (no edge.radial_fit)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int, default=0)
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--oracle-radius", action="store_true",
                   help="also: accuracy with exact radii on the predicted mask (which stage fails)")
    a = p.parse_args(argv)
    out = [evaluate_scene(a.bundle, s, a.icp, a.threads, a.limit, a.radial_fit) for s in a.scenes]
    if a.oracle_radius:
        for r, s in zip(out, a.scenes):
            r["oracle"] = oracle_radius(a.bundle, s, limit=a.limit)
    for r in out:
        print(f"{r['scene']}: ADD<10%d {100 * r['add_accuracy']:.1f}% of {r['frames']} frames, "
              f"median ADD {r['add_median_mm']:.1f} mm, keypoint error {r['keypoint_error_mean_mm']} mm, "
              f"{r['ms_per_frame']:.0f} ms/frame, {r['statuses']} [{','.join(r['precision'])}{'' if r['radial_fit'] else ', no radial fit'}]")
        if "oracle" in r:
            o = r["oracle"]
            print(f"  mask IoU {o['mask_iou']:.3f}, network radius error {o['radius_error_mm']:.1f} mm; "
                  f"with exact radii: ADD "
                  f"{100 * o['add_accuracy_exact_radii_predicted_mask']:.0f}% on the predicted mask, "
                  f"{100 * o['add_accuracy_exact_radii_gt_mask']:.0f}% on the ground-truth mask")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0
