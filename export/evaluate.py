"""ADD(-S) accuracy of a bundle on recorded BOP scenes (what an export is judged by).

For each frame: edge.estimator (networks -> mask -> back-project -> vote ->
Horn -> radial fit unless --no-radial-fit, ICP off unless asked) and, against the ground truth of the bundle's
object, ADD (ADI for symmetric objects; BOP toolkit definitions) with the
pose correct when the error < 10% of the diameter: the frames go through
edge.loop and are scored by edge.scoring, as `rcvpose-edge replay` does. A
missing pose counts as wrong. Also the mean keypoint error (voted vs
ground-truth keypoints) and the ok poses that are wrong.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from edge.loop import Sink


def evaluate_scene(bundle_dir: str | Path, scene_dir: str | Path, icp: bool = False, threads: int = 2,
                   limit: int = 0, radial_fit: bool = True, oracle: bool = False, max_points: int = 2000,
                   max_instances: int = 1, register: str = "auto", refine: bool = True,
                   search_scale: float = 1.0, zoom: str = "auto", ok_unique: bool | None = None) -> dict:
    """Figures of one bundle on one scene folder, through edge.loop and edge.scoring (as replay
    scores). oracle: also the exact-radius figures of OracleRadius (key "oracle")."""
    from edge.bundle import load_objects
    from edge.estimator import Estimator, EstimatorConfig
    from edge.replay import replay

    objs = load_objects(bundle_dir)  # a schema-2 bundle: every object, scored per obj_id (by_visibility)
    b = objs[0]
    if oracle and len(objs) > 1:
        raise ValueError(f"{bundle_dir}: the exact-radius oracle scores single-object bundles only")
    est = Estimator(objs, EstimatorConfig(icp=icp, threads=threads, radial_fit=radial_fit,
                                          max_instances=max_instances, register=register,
                                          refine=refine, search_scale=search_scale, zoom=zoom,
                                          ok_unique=EstimatorConfig.ok_unique if ok_unique is None else ok_unique))
    sinks = [OracleRadius(b, est, max_points)] if oracle else []
    summary = replay([Path(scene_dir)], est, sinks, limit=limit)
    ts = summary.targets
    e = np.array([t.error for t in ts], np.float64)
    c = np.array([np.nan if t.confidence is None else t.confidence for t in ts], np.float64)
    right = np.array([t.correct for t in ts], bool)
    kp = [t.keypoint_error for t in ts if t.keypoint_error is not None]
    statuses = {k: v for k, v in summary.statuses.items() if v}
    if summary.frame_errors:
        statuses["unreadable"] = summary.frame_errors
    out = {"scene": str(scene_dir), "frames": int(len(e)), "false_positives": summary.false_positives,
           "add_accuracy": float(np.mean(right)) if len(e) else 0.0,
           "add_median_mm": float(np.median(e) * 1000) if len(e) else None,
           "keypoint_error_mean_mm": float(np.mean(kp) * 1000) if kp else None,
           "confidence_right": _spread(c[right]), "confidence_wrong": _spread(c[~right & np.isfinite(c)]),
           "ok_wrong": sum(t.wrong_but_ok for t in ts),
           "statuses": statuses,
           "ms_per_frame": summary.frame_s / summary.estimated * 1000 if summary.estimated else None,
           "precision": sorted({n.precision for o in objs for n in o.networks}), "icp": icp,
           "radial_fit": radial_fit}
    out["by_visibility"] = by_visibility(ts)
    if oracle:
        out["oracle"] = sinks[0].figures(str(scene_dir))
    return out


VISIBILITY_BANDS = ((0.5, 1.01, "visib >= 0.5"), (0.3, 0.5, "visib 0.3-0.5"), (0.0, 0.3, "visib < 0.3"))


def by_visibility(targets) -> dict:
    """ADD(-S) accuracy per object and visibility band: {obj_id: {band: {"n", "right", "accuracy"}}}
    (instances without a visib_fract are left out)."""
    out: dict = {}
    for t in targets:
        if t.visib_fract is None:
            continue
        band = next(name for lo, hi, name in VISIBILITY_BANDS if lo <= t.visib_fract < hi)
        d = out.setdefault(str(t.obj_id), {}).setdefault(band, {"n": 0, "right": 0})
        d["n"] += 1
        d["right"] += int(t.correct)
    for bands in out.values():
        for d in bands.values():
            d["accuracy"] = d["right"] / d["n"]
    return out


def _spread(x: np.ndarray) -> dict | None:
    """min / median / max of a sample (what a threshold is chosen from), None when empty."""
    return {"n": int(len(x)), "min": float(x.min()), "median": float(np.median(x)), "max": float(x.max())} \
        if len(x) else None


class OracleRadius(Sink):
    """Which stage fails: the bundle's mask with exact radii, and the ground-truth mask with exact radii.

    Exact radius r = ||X - R k - t|| from the recorded (noisy) depth and the
    ground-truth pose; then voting + Horn as on the edge. Also the mean IoU of
    the predicted mask against the visible ground-truth mask, on the network grid,
    and the network's mean radius error on the predicted mask.
    """

    name = "oracle"

    def __init__(self, bundle, estimator, max_points: int = 2000):
        self.b, self.max_points = bundle, max_points
        self.nets = next(o.networks for o in estimator.objects if o.bundle is bundle)
        self.ious: list[float] = []
        self.ok = {"predicted_mask": 0, "gt_mask": 0}
        self.rad_err: list[float] = []
        self.n = 0

    def frame(self, rec) -> None:
        from edge import geometry, horn, metrics, voting
        from edge.infer import output_to_frame_pixels, preprocess, scale_intrinsics

        b, fr = self.b, rec.frame
        ids = [g.obj_id for g in getattr(fr, "gt", None) or []]
        if b.obj_id not in ids or not hasattr(fr, "mask_visib"):
            return
        gi = ids.index(b.obj_id)
        vis = fr.mask_visib(gi)
        if vis is None:
            return
        g, d = fr.gt[gi], fr.depth_m()
        hw = (b.input.resize_height, b.input.resize_width)
        rows, cols = output_to_frame_pixels(hw, d.shape)
        ds, Ks = d[rows][:, cols], scale_intrinsics(fr.K, hw, d.shape)
        outs = self.nets.run(preprocess(fr.rgb, b.input, depth_m=d, K=fr.K))
        masks = {"predicted_mask": outs[0].seg > b.seg_threshold, "gt_mask": vis[rows][:, cols]}
        m_p, m_g = masks["predicted_mask"], masks["gt_mask"]
        self.ious.append(float((m_p & m_g).sum() / max((m_p | m_g).sum(), 1)))
        self.n += 1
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
                self.rad_err.append(float(np.mean(np.abs(pred - r))))
            step = max(1, len(pts) // self.max_points)
            pts, r = pts[::step], r[::step]
            kp, _ = voting.vote_keypoints(pts, np.ascontiguousarray(r))
            R, t = horn.absolute_orientation(b.keypoints, kp)
            self.ok[name] += metrics.add(R, t, g.R, g.t, b.model_points) < 0.1 * b.diameter

    def figures(self, scene: str) -> dict:
        n = max(self.n, 1)
        return {"scene": scene, "frames": self.n, "mask_iou": float(np.mean(self.ious)) if self.ious else 0.0,
                "add_accuracy_exact_radii_predicted_mask": self.ok["predicted_mask"] / n,
                "add_accuracy_exact_radii_gt_mask": self.ok["gt_mask"] / n,
                "radius_error_mm": float(np.mean(self.rad_err) * 1000) if self.rad_err else None}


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
    p.add_argument("--max-instances", type=int, default=1, help="poses per object and frame (edge.estimator)")
    from edge.app import add_search_options

    add_search_options(p)  # --search-scale, --zoom, --register, --no-refine: as run, replay and bench take them
    p.add_argument("--oracle-radius", action="store_true",
                   help="also: accuracy with exact radii on the predicted mask (which stage fails)")
    a = p.parse_args(argv)
    out = [evaluate_scene(a.bundle, s, a.icp, a.threads, a.limit, a.radial_fit, a.oracle_radius,
                          max_instances=a.max_instances, register=a.register, refine=a.refine,
                          search_scale=a.search_scale, zoom=a.zoom, ok_unique=a.ok_unique)
           for s in a.scenes]
    for r in out:
        print(f"{r['scene']}: ADD<10%d {100 * r['add_accuracy']:.1f}% of {r['frames']} frames, "
              f"median ADD {r['add_median_mm']:.1f} mm, keypoint error {r['keypoint_error_mean_mm']} mm, "
              f"{r['ms_per_frame']:.0f} ms/frame, {r['statuses']}, {r['ok_wrong']} ok wrong "
              f"[{','.join(r['precision'])}{'' if r['radial_fit'] else ', no radial fit'}]")
        for obj, bands in r["by_visibility"].items():
            print(f"  obj {obj}: " + ", ".join(f"{k} {v['right']}/{v['n']}" for k, v in bands.items())
                  + f"; false positives {r['false_positives']}")
        if "oracle" in r:
            o = r["oracle"]
            print(f"  mask IoU {o['mask_iou']:.3f}, network radius error {o['radius_error_mm']:.1f} mm; "
                  f"with exact radii: ADD "
                  f"{100 * o['add_accuracy_exact_radii_predicted_mask']:.0f}% on the predicted mask, "
                  f"{100 * o['add_accuracy_exact_radii_gt_mask']:.0f}% on the ground-truth mask")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0
