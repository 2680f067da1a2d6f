"""Accuracy gate: may a quantized network replace its fp32 original?

On held-out frames with ground truth, both networks are run and compared:

    radius_increase = mean_valid |r_q - r*| - mean_valid |r_f - r*|   (radius units)
    mask_iou        = |M_q & M_f| / |M_q | M_f|,  M = seg > threshold

The candidate passes when radius_increase <= max_radius_increase and
mask_iou >= min_mask_iou (also its IoU against the ground-truth mask may
drop by at most max_iou_drop). Otherwise the export keeps fp32 and says so.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np

from edge.bundle import radius_slice

Forward = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class GateThresholds:
    max_radius_increase: float = 0.03  # radius units (dm): 3 mm
    min_mask_iou: float = 0.85  # int8 mask vs fp32 mask
    max_iou_drop: float = 0.05  # IoU vs ground truth, fp32 minus int8
    seg_threshold: float = 0.5


@dataclass(frozen=True)
class GateFrame:
    """One held-out frame: input (1,3,H,W), ground-truth mask (h,w) bool, radius target (k,h,w), valid (h,w) bool;
    obj: which object it shows (a multi-object network: seg channel obj, radius channels obj*k..obj*k+k-1)."""

    image: np.ndarray
    mask: np.ndarray
    radius: np.ndarray
    valid: np.ndarray
    obj: int = 0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = int((a | b).sum())
    return 1.0 if u == 0 else int((a & b).sum()) / u


def compare(fp32: Forward, candidate: Forward, frames: Sequence[GateFrame],
            thresholds: GateThresholds = GateThresholds()) -> dict:
    """Figures of the candidate against fp32 and the ground truth, and the verdict ('passed')."""
    err_f = err_q = 0.0
    n_valid = 0
    agree_i = agree_u = gt_f_i = gt_f_u = gt_q_i = gt_q_u = 0
    drift = 0.0
    for fr in frames:
        h, w = fr.mask.shape
        o, rs = fr.obj, radius_slice(fr.obj, len(fr.radius))
        sf, rf = fp32(fr.image)
        sq, rq = candidate(fr.image)
        sf, sq = sf[0, o, :h, :w], sq[0, o, :h, :w]
        rf, rq = rf[0, rs, :h, :w], rq[0, rs, :h, :w]
        v = fr.valid
        err_f += float(np.abs(rf - fr.radius)[:, v].sum())
        err_q += float(np.abs(rq - fr.radius)[:, v].sum())
        drift += float(np.abs(rq - rf)[:, v].sum())
        n_valid += int(v.sum()) * rf.shape[0]
        mf, mq = sf > thresholds.seg_threshold, sq > thresholds.seg_threshold
        agree_i += int((mf & mq).sum()); agree_u += int((mf | mq).sum())
        gt_f_i += int((mf & fr.mask).sum()); gt_f_u += int((mf | fr.mask).sum())
        gt_q_i += int((mq & fr.mask).sum()); gt_q_u += int((mq | fr.mask).sum())
    n = max(n_valid, 1)
    rep = {"frames": len(frames),
           "radius_l1_fp32": err_f / n, "radius_l1_candidate": err_q / n,
           "radius_increase": (err_q - err_f) / n, "radius_drift": drift / n,
           "mask_iou_vs_fp32": agree_i / agree_u if agree_u else 1.0,
           "mask_iou_gt_fp32": gt_f_i / gt_f_u if gt_f_u else 1.0,
           "mask_iou_gt_candidate": gt_q_i / gt_q_u if gt_q_u else 1.0,
           "thresholds": asdict(thresholds)}
    reasons = []
    if not np.isfinite(rep["radius_increase"]) or rep["radius_increase"] > thresholds.max_radius_increase:
        reasons.append(f"radius error +{rep['radius_increase']:.4f} > {thresholds.max_radius_increase}")
    if rep["mask_iou_vs_fp32"] < thresholds.min_mask_iou:
        reasons.append(f"mask IoU vs fp32 {rep['mask_iou_vs_fp32']:.3f} < {thresholds.min_mask_iou}")
    if rep["mask_iou_gt_fp32"] - rep["mask_iou_gt_candidate"] > thresholds.max_iou_drop:
        reasons.append(f"mask IoU vs ground truth drops {rep['mask_iou_gt_fp32']:.3f} -> "
                       f"{rep['mask_iou_gt_candidate']:.3f}")
    rep["passed"] = not reasons
    rep["reasons"] = reasons
    return rep
