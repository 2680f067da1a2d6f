"""The ok threshold of a bundle, chosen on held-out frames (`rcvpose-export confidence`).

A controller acts on `ok` poses, so the threshold is chosen for their precision.
On validation scenes rendered with seeds that neither the training frames
(seed 0 and up) nor the trial's test scenes (export.trial.TEST_SEEDS) use (the occluded one
with the target's look-alikes among its distractors, VALIDATION_LOOKALIKES), every
pose the estimator returns has a confidence c_i and is right or wrong (ADD(-S) <
10% of the diameter, edge.scoring). A pose that the rest of the ok rule refuses
whatever the threshold (too little of its surface explained or in view,
edge.estimator.Estimator.distrust) counts with c_i = 0. The threshold is

    tau* = max(floor, min { tau in {c_i} : #right(c >= tau) / #(c >= tau) >= precision })

(precision 0.99: with fewer than 100 poses above tau, none of them may be wrong), with at
least MIN_OK right poses above it: 0 wrong of 3 would be as likely at 30% wrong (p = 0.34),
0 of 10 is not (p = 0.03).
The estimator registers a pose that is not ok (EstimatorConfig.register "auto",
edge.register), so what a frame returns depends on tau: its voted pose (c_i, right_i)
when c_i >= tau, else the pose it returns with registration always on (c'_i, right'_i).
Both are measured once, and every tau is scored on the poses it would give. The voted
pose is measured as the edge runs it above tau (register "auto", every pose over the
threshold): checked for a rival (ok_unique), so an ambiguous one counts with c_i = 0.
When no tau reaches the precision (a wrong pose scores as high as any right
one), tau* = 1 and the manifest says the target was not reached. The figures
go into the manifest's `confidence` section, which the edge reads
(edge.bundle, edge.estimator.ok_threshold).

The same frames decide whether the object keeps its zoom pass (edge.zoom, the manifest's
`zoom`): the pass costs a network run and the posing of its blobs, so it is kept only where it
helps (keeps_zoom): more validation poses right with it than without it, or as many and more ok
poses at each setting's own threshold, or as many of both and more that pass the ok rule but for
the threshold. Else the target moves into `confidence.zoom_pass.target` (the edge then runs no
zoom pass for that object, and a later calibration starts from it again), and the threshold is
chosen on the poses without it.
"""
from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

VALIDATION_SEEDS = (201, 202)  # unoccluded, occluded
VALIDATION_FRAMES = 24
# the threshold's occluded scene puts the target among its look-alikes (half its distractors): a
# box or ball of nearly its size that the network takes for it is where a wrong pose scores high
VALIDATION_LOOKALIKES = 0.5
PRECISION = 0.99
FLOOR = 0.9  # a pose with fewer of its points on the model is never trusted, whatever the frames say
MIN_OK = 10  # right poses above the threshold, for its precision to mean anything


def _outcomes(confidence: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(confidence, np.float64).reshape(-1)
    r = np.asarray(right, bool).reshape(-1)
    if c.shape != r.shape:
        raise ValueError(f"confidence {c.shape} and right {r.shape} must have the same length")
    return c, r


def at_threshold(tau: float, confidence: np.ndarray, right: np.ndarray,
                 below: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The (confidence, right) (N,) each frame gives with ok threshold tau: its own pose's, or
    below[...]'s (the pose with registration on) where its confidence is under tau."""
    c, r = _outcomes(confidence, right)
    if below is None:
        return c, r
    c1, r1 = _outcomes(*below)
    if c1.shape != c.shape:
        raise ValueError(f"below {c1.shape} and confidence {c.shape} must have the same length")
    keep = c >= tau
    return np.where(keep, c, c1), np.where(keep, r, r1)


def choose_threshold(confidence: np.ndarray, right: np.ndarray, precision: float = PRECISION,
                     floor: float = FLOOR, below: tuple[np.ndarray, np.ndarray] | None = None,
                     min_ok: int = MIN_OK) -> tuple[float, bool]:
    """(tau*, reached) for poses with confidences (N,) and right/wrong (N,) bool (see the module
    docstring); below: (confidence, right) (N,) of the same frames with registration on."""
    c, r = _outcomes(confidence, right)
    if not len(c):
        return 1.0, False
    levels = np.unique(c if below is None else np.concatenate([c, _outcomes(*below)[0]]))  # ascending
    for t in levels:
        ct, rt = at_threshold(t, c, r, below)
        above = ct >= t
        right = np.count_nonzero(rt & above)
        if right >= precision * np.count_nonzero(above) and right >= min_ok:
            return float(max(floor, t)), True
    return 1.0, False


def render_scene_pair(obj, out: Path, seeds: tuple[int, int], frames: int, lookalike_share: float = 0.0) -> list[Path]:
    """Two BOP table-top scenes of a MeshObject under out/ (000001 unoccluded, 000002 among 7
    distractors, visib 0.3-0.9; the layout of sim_inputs/duck), from the two seeds.
    lookalike_share: of the distractors, this share drawn from the target's look-alikes
    (TableSceneConfig.lookalike_share; 0: all catalogue meshes alike)."""
    from dataclasses import replace

    from export.sim.generate import SIM_INPUTS, camera_K, write_table_scene

    K = camera_K("oak", 640, 480)
    return [write_table_scene(out, sid, obj, frames, seed,
                              replace(SIM_INPUTS[sid]["config"], lookalike_share=lookalike_share), K, 640, 480,
                              progress=False)
            for sid, seed in zip((1, 2), seeds)]


def render_validation(work: Path, out: Path, frames: int = VALIDATION_FRAMES) -> list[Path]:
    """The validation scenes of a work folder's object (VALIDATION_SEEDS)."""
    from export.workdir import load_object_mesh, read_object

    return render_scene_pair(load_object_mesh(read_object(work)), out, VALIDATION_SEEDS, frames, VALIDATION_LOOKALIKES)


@dataclass(frozen=True)
class ZoomFigures:
    """What one zoom setting gives on the validation frames: poses right, poses ok at the setting's
    own threshold (0 where none is reached), and poses the ok rule passes but for the threshold."""
    right: int
    ok: int
    trusted: int


def keeps_zoom(with_pass: ZoomFigures, without: ZoomFigures) -> bool:
    """Whether an object keeps its zoom pass: only where it helps, (right, ok, trusted) compared in
    that order. A full tie drops it: it costs a network run and the posing of its blobs for nothing
    the frames can see (the three-object bundle's pear: 32 / 32 right, 28 / 28 trusted, no threshold
    either way). The ok count at each setting's own threshold is what tells the 30-minute duck's tie
    (45 / 37 right and trusted both ways) apart: without the pass 34 of its 48 test poses were ok,
    not 44."""
    return (with_pass.right, with_pass.ok, with_pass.trusted) > (without.right, without.ok, without.trusted)


@dataclass(frozen=True)
class _Setting:
    """One zoom setting's poses at its own threshold: tau*, reached, the (confidence, right) (N,)
    each frame gives at tau* (at_threshold) and the setting's ZoomFigures."""
    tau: float
    reached: bool
    confidence: np.ndarray
    right: np.ndarray
    figures: ZoomFigures


def _at_own_threshold(c: np.ndarray, right: np.ndarray, below: tuple[np.ndarray, np.ndarray],
                      precision: float) -> _Setting:
    """The _Setting of poses (c, right) (N,) with their register-always poses below."""
    tau, reached = choose_threshold(c, right, precision, below=below)
    ct, rt = at_threshold(tau, c, right, below)
    ok = int((rt & (ct >= tau)).sum()) if reached else 0
    return _Setting(tau, reached, ct, rt, ZoomFigures(int(right.sum()), ok, int(((c > 0) & right).sum())))


def pose_outcomes(bundle, scenes: list[Path], register: str = "auto",
                  zoom: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Confidence (N,) and right (N,) of every ground-truth instance on the scenes for one bundle
    object (edge.bundle.Bundle; edge.loop + edge.scoring, as replay scores; every pose counted,
    whatever its status; confidence 0 and wrong where it got none), with EstimatorConfig.register
    and .zoom.
    A pose the ok rule distrusts whatever the threshold (too little coverage or surface in view,
    edge.estimator.Estimator.distrust) counts with confidence 0: no threshold makes it ok."""
    from edge.estimator import OK, Estimator, EstimatorConfig
    from edge.replay import replay

    est = Estimator([bundle], EstimatorConfig(min_confidence=0.0, register=register, zoom=zoom))
    ts = replay(scenes, est, []).targets
    return (np.array([(t.confidence or 0.0) if t.status == OK else 0.0 for t in ts], np.float64),
            np.array([t.correct and t.confidence is not None for t in ts], bool))


def calibrate(bundle_dir: str | Path, work: str | Path, frames: int = VALIDATION_FRAMES,
              precision: float = PRECISION, keep_scenes: bool = False) -> list[dict]:
    """Render the validation scenes of each object, decide its zoom pass, choose its tau*, write the
    manifest's confidence section (schema 2: each objects[k]'s) and zoom; returns the sections, in
    object order."""
    from edge.bundle import MANIFEST, load_objects, write_manifest
    from export.workdir import object_folders

    bundle_dir, work = Path(bundle_dir), Path(work)
    n = len(load_objects(bundle_dir))  # refuse a bad bundle (or work folder) before touching or rendering anything
    folders = object_folders(work)
    if len(folders) != n:
        raise ValueError(f"{work} has {len(folders)} objects, bundle {bundle_dir} {n}")
    manifest = json.loads((bundle_dir / MANIFEST).read_text())
    entries = manifest["objects"] if "objects" in manifest else [manifest]
    for e in entries:  # a zoom pass an earlier calibration dropped is a candidate again
        dropped = (e.get("confidence") or {}).get("zoom_pass", {}).get("target")
        if dropped and e.get("zoom") is None:
            e["zoom"] = dropped
    write_manifest(bundle_dir, manifest)
    objects = load_objects(bundle_dir)
    root = work / "validation"
    if root.exists():
        shutil.rmtree(root)
    sections = []
    for b, folder in zip(objects, folders):
        scenes = render_validation(folder, root if len(objects) == 1 else root / b.name, frames)
        c, right = pose_outcomes(b, scenes)
        chosen = _at_own_threshold(c, right, pose_outcomes(b, scenes, register="always"), precision)
        zoom_pass = None
        if b.zoom is not None:
            c_off, right_off = pose_outcomes(b, scenes, zoom="off")
            off = _at_own_threshold(c_off, right_off, pose_outcomes(b, scenes, register="always", zoom="off"),
                                    precision)
            w, wo = chosen.figures, off.figures
            kept = keeps_zoom(w, wo)
            zoom_pass = {"right_with": w.right, "right_without": wo.right, "ok_with": w.ok, "ok_without": wo.ok,
                         "trusted_with": w.trusted, "trusted_without": wo.trusted, "kept": kept}
            if not kept:
                chosen = off
        tau, reached, c, right = chosen.tau, chosen.reached, chosen.confidence, chosen.right
        above = c >= tau
        sections.append({"min_confidence": tau, "precision_target": precision, "reached": reached, "floor": FLOOR,
                         "chosen_on": {"scenes": ["unoccluded", "occluded"], "seeds": list(VALIDATION_SEEDS),
                                       "frames": 2 * frames, "targets": int(len(c)), "right": int(right.sum())},
                         "ok_at_threshold": {"right": int((right & above).sum()),
                                             "wrong": int((~right & above).sum())}})
        if zoom_pass is not None:
            sections[-1]["zoom_pass"] = zoom_pass
    for e, section in zip(entries, sections):
        e["confidence"] = section
        if not section.get("zoom_pass", {"kept": True})["kept"]:
            section["zoom_pass"]["target"] = e.pop("zoom")
    write_manifest(bundle_dir, manifest)
    load_objects(bundle_dir)
    if not keep_scenes:
        shutil.rmtree(root)
    return sections


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export confidence", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", required=True, help="bundle folder (its manifest gets the confidence section)")
    p.add_argument("--work", required=True, help="the bundle's work folder (its objects and meshes)")
    p.add_argument("--frames", type=int, default=VALIDATION_FRAMES, help="frames per validation scene")
    p.add_argument("--precision", type=float, default=PRECISION, help="share of ok poses that must be right")
    p.add_argument("--keep-scenes", action="store_true", help="keep WORK/validation (BOP) for a look")
    a = p.parse_args(argv)
    if not 0.5 <= a.precision <= 1.0:
        raise ValueError(f"--precision must be in [0.5, 1], got {a.precision}")
    for section in calibrate(a.bundle, a.work, a.frames, a.precision, a.keep_scenes):
        print(json.dumps(section))
    return 0
