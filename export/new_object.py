"""`rcvpose-export new-object`: mesh -> verified INT8 bundle, end to end (several meshes: one
network for all of them, a schema-2 bundle).

Steps (each also a subcommand, all resumable through the work folder):
  1. object    object.json + model_points.npy from the mesh (keypoints: 3
               corners of the bounding box scaled x0.5 about its centre)
  2. samples   render the training frames into WORK/cache (skipped if there), and with
               several meshes heaps of them all into WORK/bins (--bin-frames)
  3. train     one shared backbone (default) or one network per keypoint, on
               RGB + surface normals from depth + the pixels' metric scale (--input
               rgbns, default), RGB + normals (rgbn) or RGB,
               for what is left of --minutes (the first epoch sizes the schedule)
  4. onnx      opset 17, parity vs torch
  5. quantize  U8S8 static QDQ + accuracy gate (fp32 kept where it fails)
  6. bundle    manifest + ONNX + model points into --out, verified
  7. confidence the ok threshold, chosen on validation scenes rendered with
               seeds used nowhere else (export.confidence), into the manifest;
               the same scenes decide whether each object keeps its zoom pass
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

# minutes kept from training: ONNX, INT8 + gate and the bundle (~1 min), then per object its validation
# scenes and their two replays (2.4-3 min on the 2-core EPYC)
EXPORT_RESERVE_MIN = 1.0
CALIBRATION_MIN_PER_OBJECT = 3.0
BIN_FRAMES_MULTI = 1500


def _cached_for(cache_dir: Path, sensor: str) -> dict:
    """cache_info of a cache whose frames went through the depth model of `sensor` (older caches: oak-d);
    ValueError naming the cache when they went through another."""
    from export.dataset import cache_info

    info = cache_info(cache_dir)
    if info.get("count", 0) and info.get("sensor", "oak-d") != sensor:
        raise ValueError(f"{cache_dir}: frames rendered for sensor {info.get('sensor', 'oak-d')!r}, not {sensor!r}; "
                         f"use another --work folder")
    return info


def main(argv: list[str]) -> int:
    from export.sim.depth_noise import SENSOR_NOISE
    from export.train import add_train_args, config_from_args

    p = argparse.ArgumentParser(prog="rcvpose-export new-object", description=__doc__.splitlines()[0])
    p.add_argument("--mesh", required=True, action="append",
                   help="PLY / OBJ / STL mesh of the object; repeat for several objects behind one network "
                        "(a schema-2 bundle: one pass per frame for all of them)")
    p.add_argument("--name", required=True, action="append", help="the object's name (one per --mesh)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--obj-id", type=int, action="append",
                   help="the object's obj_id (one per --mesh; default 1, 2, ...)")
    p.add_argument("--scale", type=float, action="append",
                   help="mesh units -> metres (0.001 for mm meshes; default 1); one for all meshes, or one per --mesh")
    p.add_argument("--work", help="work folder (default: work_dirs/NAME)")
    p.add_argument("--frames", type=int, default=3000, help="rendered training frames")
    p.add_argument("--bin-frames", type=int, default=None,
                   help="heap frames (every object a target, copies touching, the types hiding each other; "
                        f"WORK/bins) trained on beside the objects' own (default: {BIN_FRAMES_MULTI} with "
                        "several meshes, 0 with one)")
    p.add_argument("--render-seed", type=int, default=0)
    p.add_argument("--render-workers", type=int, default=0,
                   help="processes rendering the training frames (0: one per CPU core)")
    p.add_argument("--poses", choices=("uniform", "resting"), default="resting",
                   help="training orientations: uniform, or resting on a table seen from above")
    p.add_argument("--sensor", choices=tuple(SENSOR_NOISE), default="oak-d",
                   help="the depth camera the bundle is for: training depth goes through its model "
                        "(OAK-D stereo, or Kinect-class structured light), and the bundle records it")
    p.add_argument("--validation-frames", type=int, default=24,
                   help="frames per validation scene the ok threshold is chosen on (export.confidence)")
    p.add_argument("--keypoints", choices=("corners", "mirror-plane"), default="corners",
                   help="x2 bbox corners, or those corners moved onto the mesh's mirror plane if it has one")
    p.add_argument("--keypoint-scale", type=float, default=0.5,
                   help="box scale of the keypoint corners (the paper's 2 puts them outside the surface; 0.5 "
                        "tolerates radius errors far better, see export.workdir.define_object)")
    p.add_argument("--symmetry", choices=("auto", "none"), default="auto",
                   help="auto: find the mesh's rotational symmetries (export.symmetry) and score the bundle "
                        "with ADD-S when it has some; none: an asymmetric object (e.g. a texture breaks them)")
    p.add_argument("--colour", action="append", metavar="R,G,B",
                   help="the real object's colour (sRGB 0-255) for an untextured mesh (one per --mesh, or one "
                        "for all): training renders it so in 3 frames of 4, else in random looks as without it")
    add_train_args(p, new_object=True)
    a = p.parse_args(argv)
    ids = a.obj_id or list(range(1, len(a.mesh) + 1))
    scales = a.scale or [1.0]
    scales = scales * len(a.mesh) if len(scales) == 1 else scales
    colours = a.colour or [None]
    colours = colours * len(a.mesh) if len(colours) == 1 else colours
    if not len(a.mesh) == len(a.name) == len(ids) == len(scales) == len(colours):
        p.error(f"one --name (and --obj-id, --scale and --colour, if several) per --mesh: {len(a.mesh)} meshes, "
                f"{len(a.name)} names, {len(ids)} obj_ids, {len(scales)} scales, {len(colours)} colours")
    from export.sim.objects import parse_colour

    try:
        colours = [None if c is None else parse_colour(c) for c in colours]
    except ValueError as e:
        p.error(f"--colour: {e}")
    multi = len(a.mesh) > 1
    if a.bin_frames is not None and a.bin_frames < 0:
        p.error(f"--bin-frames must be 0 or more, got {a.bin_frames}")
    work = Path(a.work or Path("work_dirs") / "_".join(a.name))
    t0 = time.time()

    from export.samples import render_bins, render_frames
    from export.sim.objects import load_mesh_object, with_colour
    from export.workdir import BINS, define_object, define_objects

    # one object: WORK is its folder; several: WORK/objects/NAME each, and WORK/objects.json
    folders = [work / "objects" / n if multi else work for n in a.name]
    for mesh, name, obj_id, scale, colour, folder in zip(a.mesh, a.name, ids, scales, colours, folders):
        print(f"[1/7] object {name!r} (obj_id {obj_id}) from {mesh} (scale {scale:g}) -> {folder}")
        mesh_obj = load_mesh_object(mesh, scale=scale, name=name, obj_id=obj_id)
        if colour is not None:
            with_colour(mesh_obj, colour)
        obj = define_object(folder, mesh_obj, keypoints=a.keypoints, keypoint_scale=a.keypoint_scale,
                            symmetry=a.symmetry)
        print(f"      diameter {obj['diameter'] * 1000:.1f} mm, keypoints {obj['keypoints']}")
        print(f"      symmetries: {len(obj['symmetries_discrete'])} discrete, {len(obj['symmetries_continuous'])} "
              f"continuous ({obj['symmetry_source']})")
    if multi:
        define_objects(work, [str(f.relative_to(work)) for f in folders])
    for name, folder in zip(a.name, folders):
        info = _cached_for(folder / "cache", a.sensor)
        have = info.get("count", 0)
        print(f"[2/7] training frames of {name!r} ({a.sensor} depth): {have} cached, {a.frames} wanted")
        if have < a.frames:
            render_frames(folder, a.frames, seed=a.render_seed, poses=a.poses, sensor=a.sensor,
                          workers=a.render_workers)
    bin_frames = (BIN_FRAMES_MULTI if multi else 0) if a.bin_frames is None else a.bin_frames
    if bin_frames > 0:
        info = _cached_for(work / BINS / "cache", a.sensor)
        print(f"[2/7] heaps of {', '.join(a.name)} ({a.sensor} depth): {info.get('count', 0)} cached, "
              f"{bin_frames} wanted")
        render_bins(work, bin_frames, seed=a.render_seed, sensor=a.sensor, workers=a.render_workers)

    from export.train import network_plan, train_all

    cfg, net = config_from_args(a)
    if a.minutes > 0 and not a.epochs:
        reserve = EXPORT_RESERVE_MIN + CALIBRATION_MIN_PER_OBJECT * len(a.mesh)
        left = a.minutes - (time.time() - t0) / 60 - reserve
        cfg = replace(cfg, minutes=max(1.0, left) / len(network_plan(a.layout)))
        print(f"[3/7] train {a.layout} {a.input} networks, {cfg.minutes:.1f} min each (budget {a.minutes:g} min, "
              f"{(time.time() - t0) / 60:.1f} spent, {reserve:g} kept for export and the ok threshold)")
    else:
        cfg = replace(cfg, minutes=0.0)
        print(f"[3/7] train {a.layout} {a.input} networks, {cfg.epochs} epochs")
    for s in train_all(work, a.layout, cfg, **net):
        print(f"      {s['name']}: {s['minutes_per_epoch']} min/epoch, final {json.dumps(s['final'])}")

    from export.onnx_export import export_all

    print("[4/7] ONNX export")
    for r in export_all(work):
        print(f"      {r['name']}: parity max abs {r['parity_max_abs']:.2e}")

    from export.quantize import quantize_all

    print("[5/7] INT8 quantization + gate")
    for r in quantize_all(work):
        g = r["gate"]
        print(f"      {r['name']}: {'int8' if g['passed'] else 'fp32 kept: ' + '; '.join(g['reasons'])} "
              f"(radius +{g['radius_increase']:.4f}, mask IoU vs fp32 {g['mask_iou_vs_fp32']:.3f}, "
              f"{r['latency_ms']['fp32']} -> {r['latency_ms']['int8']} ms)")

    from edge.bundle import load_objects
    from export.bundle_writer import write_bundle

    print(f"[6/7] bundle -> {a.out}")
    write_bundle(work, a.out)

    from export.confidence import calibrate

    print("[7/7] ok threshold on validation scenes" + (" of each object" if multi else ""))
    for b, c in zip(load_objects(a.out), calibrate(a.out, work, frames=a.validation_frames)):
        print(f"      {b.name}: min_confidence {c['min_confidence']:.3f} ({'' if c['reached'] else 'NOT '}reaching "
              f"{c['precision_target']:.0%} right ok poses on {c['chosen_on']['targets']} instances: "
              f"{c['ok_at_threshold']['right']} right, {c['ok_at_threshold']['wrong']} wrong above it)")
        if "zoom_pass" in c:
            z = c["zoom_pass"]
            print(f"      {b.name}: zoom pass {'kept' if z['kept'] else 'dropped'} ({z['right_with']} right poses "
                  f"with it, {z['right_without']} without; ok at each one's threshold {z['ok_with']} / "
                  f"{z['ok_without']}; trusted {z['trusted_with']} / {z['trusted_without']})")
    for b in load_objects(a.out):
        print(b.summary())
    print(f"done in {(time.time() - t0) / 60:.1f} min" + (f" (budget {a.minutes:g})" if a.minutes > 0 else ""))
    return 0
