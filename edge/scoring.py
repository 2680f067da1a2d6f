"""The one scoring rule: estimates of a frame against its ground truth.

    error  = ADD(R, t) for an asymmetric object, ADD-S (ADI) for a symmetric one (BOP toolkit)
    right  = error < 0.1 * diameter                                   (edge.metrics.is_correct)

Matching (BOP-style): per object, estimates with a pose are taken in order of
decreasing confidence; each is matched to the free ground-truth instance it is
nearest to (by the error above), so every instance is matched at most once.
Every visible instance (visib_fract >= min_visib, or unknown) is a target; an
unmatched target is a miss (error inf). Estimates left without an instance
are false positives (counted, not targets).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from edge import geometry, metrics
from edge.bundle import Bundle
from edge.estimator import OK, PoseResult

MIN_VISIB = 0.1  # instances less visible than this are not targets


@dataclass(frozen=True)
class Target:
    """One ground-truth instance and the estimate matched to it."""
    obj_id: int
    error: float  # ADD(-S), metres; inf when missed
    correct: bool
    keypoint_error: float | None = None  # mean over the keypoints, metres
    status: str | None = None  # status of the matched estimate; None when missed
    confidence: float | None = None
    visib_fract: float | None = None  # of the instance (scene_gt_info), None when unknown

    @property
    def wrong_but_ok(self) -> bool:
        """Status ok (a controller acts on it) but the pose is wrong."""
        return self.status == OK and not self.correct


@dataclass(frozen=True)
class FrameScore:
    targets: list[Target]
    false_positives: int = 0


def visible(gt, min_visib: float = MIN_VISIB) -> bool:
    """visib_fract unknown (None) counts as visible."""
    return gt.visib_fract is None or gt.visib_fract >= min_visib


def pose_error(result: PoseResult, gt, bundle: Bundle) -> float:
    """ADD(-S) in metres of one estimate against one instance."""
    return metrics.add_or_adi(result.R, result.t, gt.R, gt.t, bundle.model_points, bundle.symmetric)


def score_frame(results: Sequence[PoseResult], gts: Sequence, bundles: Sequence[Bundle],
                min_visib: float = MIN_VISIB) -> FrameScore:
    """Targets (one per visible instance of a bundle's object) and false positives of one frame.

    results: the estimator's PoseResults; gts: GroundTruth-like (obj_id, R, t, visib_fract).
    """
    targets: list[Target] = []
    false_pos = 0
    for b in bundles:
        insts = [g for g in gts if g.obj_id == b.obj_id and visible(g, min_visib)]
        ests = sorted((r for r in results if r.obj_id == b.obj_id and r.has_pose), key=lambda r: -r.confidence)
        free = list(range(len(insts)))
        matched: dict[int, tuple[float, PoseResult]] = {}
        for r in ests:
            if not free:
                false_pos += 1
                continue
            errs = [pose_error(r, insts[i], b) for i in free]
            j = int(np.argmin(errs))
            matched[free.pop(j)] = (errs[j], r)
        for i, g in enumerate(insts):
            if i not in matched:
                targets.append(Target(b.obj_id, math.inf, False, visib_fract=g.visib_fract))
                continue
            e, r = matched[i]
            kp = None
            if r.keypoints is not None:
                kp_gt = geometry.transform(b.keypoints, g.R, g.t)
                kp = float(metrics.keypoint_error(r.keypoints, kp_gt).mean())
            targets.append(Target(b.obj_id, e, metrics.is_correct(e, b.diameter), kp, r.status, r.confidence,
                                  g.visib_fract))
    return FrameScore(targets, false_pos)
