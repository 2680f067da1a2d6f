"""Write the object bundle the edge loads (docs/interfaces.md: schema_version 1, or 2 for a work folder of
several objects behind one network).

From the work folder: the object definition, the model points, and per
network the ONNX file the quantization verdict chose (int8 when its gate
passed, fp32 otherwise), made to run on any multiple-of-32 grid
(export.dynamic_grid: the zoom pass's small grid), with training and
quantization figures in the manifest. The written bundle is verified with edge.bundle.load_objects before
the command reports success.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from edge.bundle import SCHEMA_VERSION, BundleError, file_sha256, load_objects, write_manifest
from export.dataset import MEAN, STD, cache_info, cached_object_sides, network_input_kind

ZOOM_MARGIN = 1.0  # zoom target: the q95 training object size x this (the network knows that size)


def _choice(work: Path, name: str, prefer: str) -> tuple[Path, str, dict]:
    """(onnx path, precision, quantization report) for network NAME."""
    qrep_path = work / "onnx" / f"{name}.quant.json"
    qrep = json.loads(qrep_path.read_text()) if qrep_path.is_file() else {}
    fp32 = work / "onnx" / f"{name}.fp32.onnx"
    if prefer == "int8" and qrep.get("ship") == "int8":
        return work / "onnx" / f"{name}.int8.onnx", "int8", qrep
    if not fp32.is_file():
        raise FileNotFoundError(f"{fp32} missing: run `rcvpose-export onnx` first")
    return fp32, "fp32", qrep


def build_manifest(obj: dict, networks: list[dict], model_points: dict, input_spec: dict,
                   training: dict, quantization: dict, seg_threshold: float = 0.5) -> dict:
    unit = obj.get("radius_unit", "dm")
    return {
        "schema_version": SCHEMA_VERSION,
        "object": {"name": obj["name"], "obj_id": int(obj["obj_id"]), "diameter": float(obj["diameter"]),
                   "symmetric": bool(obj.get("symmetric", False)),
                   "symmetries_discrete": obj.get("symmetries_discrete", []),
                   "symmetries_continuous": obj.get("symmetries_continuous", []),
                   **({"colour": [int(c) for c in obj["colour"]]} if obj.get("colour") is not None else {})},
        "units": {"length": "m", "radius": unit},
        "radius_scale": float(obj["radius_scale"]),
        "keypoints": np.asarray(obj["keypoints"], np.float64).tolist(),
        "input": input_spec,
        "seg_threshold": float(seg_threshold),
        "networks": networks,
        "model_points": model_points,
        "training": training,
        "quantization": quantization,
    }


def _objects_manifest(m: dict, per_object: list[dict], zooms: list[dict | None]) -> dict:
    """Schema 2 (docs/interfaces.md): m's object, keypoints and model_points move into objects[k], one per
    object in network channel order (seg k, radius 3k..3k+2), each from its own manifest in per_object."""
    m = {k: v for k, v in m.items() if k not in ("object", "keypoints", "model_points")}
    m["schema_version"] = 2
    m["objects"] = [dict(p["object"], keypoints=p["keypoints"], model_points=p["model_points"],
                         **({"zoom": z} if z else {})) for p, z in zip(per_object, zooms)]
    return m


def input_spec(width: int = 320, height: int = 256, resize_width: int = 320, resize_height: int = 240,
               channels: str = "rgb") -> dict:
    """The manifest's input section; channels "rgb", "rgbn" or "rgbns" (rgb + depth channels, computed
    by the edge: edge.geometry.depth_channels)."""
    return {"width": width, "height": height, "resize": {"width": resize_width, "height": resize_height},
            "pad": "bottom_right", "channel_order": "RGB", "channels": channels,
            "mean": list(MEAN), "std": list(STD)}


def input_channels(summaries: list[dict]) -> str:
    """The one input kind of a bundle's networks (summary net_config.input; older summaries: rgb)."""
    kinds = sorted({network_input_kind(s) for s in summaries})
    if len(kinds) != 1:
        raise ValueError(f"the networks of one bundle must take the same input, got {kinds} "
                         f"({', '.join(s['name'] + ': ' + network_input_kind(s) for s in summaries)})")
    return kinds[0]


def auto_zoom_px(work: str | Path) -> float:
    """The zoom target of a work folder: q95 of the object's size in the training frames x ZOOM_MARGIN (0: none).

    The network learned objects up to about that size; smaller ones are
    magnified to it (edge.zoom). The duck: q95 51 px on the 320x240 grid.
    """
    sides = cached_object_sides(Path(work) / "cache")
    return round(float(np.quantile(sides, 0.95)) * ZOOM_MARGIN, 1) if len(sides) else 0.0


def write_bundle(work: str | Path, out: str | Path, prefer: str = "int8", width: int = 320, height: int = 256,
                 resize_width: int = 320, resize_height: int = 240, extra: dict | None = None,
                 zoom_px: float | None = None, max_zoom: float = 2.0) -> dict:
    """WORK -> bundle folder OUT (replaced files only; other files left alone). Returns the manifest.

    zoom_px: the manifest's zoom.object_px (None: auto_zoom_px from the training frames; 0: no zoom pass).
    """
    from export.dynamic_grid import dynamic_file
    from export.workdir import BINS, MODEL_POINTS, object_folders, read_objects

    work, out = Path(work), Path(out)
    objs = read_objects(work)
    obj = objs[0]
    summaries = [json.loads(p.read_text()) for p in sorted((work / "nets").glob("*/summary.json"))]
    if not summaries:
        raise FileNotFoundError(f"no trained networks under {work / 'nets'}")
    channels = input_channels(summaries)
    out.mkdir(parents=True, exist_ok=True)
    networks, training, quant = [], {"networks": {}}, {"networks": {}}
    for s in sorted(summaries, key=lambda s: s["keypoints"]):
        src, precision, qrep = _choice(work, s["name"], prefer)
        dst = out / f"{s['name']}.onnx"
        dynamic_file(src, dst)  # traced at one size (quantization needs static shapes), shipped for any
        networks.append({"file": dst.name, "sha256": file_sha256(dst), "precision": precision,
                         **({"keypoints": list(s["keypoints"])} if len(objs) == 1 else {}), "input_name": "image",
                         "outputs": {"seg": "seg", "radius": "radius"},
                         "architecture": {"type": "fcn_resnet_5skip", **s["net_config"]}})
        training["networks"][s["name"]] = {k: s[k] for k in ("epochs", "minutes_per_epoch", "frames",
                                                             "held_out_frames", "device", "final")}
        training["networks"][s["name"]]["config"] = s["train_config"]
        g = qrep.get("gate", {})
        quant["networks"][s["name"]] = {
            "shipped": precision,
            "reason": ("gate passed" if precision == "int8" else
                       "fp32 requested" if prefer == "fp32" else
                       ("gate failed: " + "; ".join(g.get("reasons", [])) if qrep else "not quantized")),
            **({k: qrep[k] for k in ("method", "activations", "weights", "calibration_frames", "latency_ms")
                if k in qrep}),
            **({k: g[k] for k in ("radius_l1_fp32", "radius_l1_candidate", "radius_increase", "radius_drift",
                                  "mask_iou_vs_fp32", "mask_iou_gt_fp32", "mask_iou_gt_candidate", "frames")
                if k in g})}
    folders = object_folders(work)
    points, zooms = [], []
    for k, f in enumerate(folders):  # schema 1: model_points.npy; schema 2: model_points_K.npy per object
        name = MODEL_POINTS if len(objs) == 1 else f"model_points_{k}.npy"
        pts = np.load(f / MODEL_POINTS, allow_pickle=False).astype(np.float32)
        np.save(out / name, pts, allow_pickle=False)
        points.append({"file": name, "sha256": file_sha256(out / name), "count": int(len(pts))})
        px = auto_zoom_px(f) if zoom_px is None else float(zoom_px)
        zooms.append({"object_px": px, "max_zoom": float(max_zoom)} if px > 0 else None)
    data = [cache_info(f / "cache") for f in folders]
    if data[0]:
        training["data"] = data[0] if len(objs) == 1 else data
    bins = cache_info(work / BINS / "cache")
    if bins:
        training["bins"] = bins
    training["layout"] = "shared" if len(networks) == 1 else "per_keypoint"
    training.update(extra or {})
    m = build_manifest(obj, networks, points[0], input_spec(width, height, resize_width, resize_height, channels),
                       training, quant)
    if len(objs) == 1:
        if zooms[0]:
            m["zoom"] = zooms[0]
    else:
        m = _objects_manifest(m, [build_manifest(o, [], p, {}, {}, {}) for o, p in zip(objs, points)], zooms)
    write_manifest(out, m)
    load_objects(out)  # refuse to report success on a bundle the edge would refuse
    return m


def copy_bundle(src: str | Path, out: str | Path) -> dict:
    """Copy the verified bundle src into the new folder out, to rewrite its networks; returns its manifest."""
    from edge.bundle import MANIFEST

    src, out = Path(src), Path(out)
    load_objects(src)
    if out.resolve() == src.resolve() or out.exists():
        raise ValueError(f"--out {out}: must be a new folder, not the bundle itself or an existing path")
    shutil.copytree(src, out)
    return json.loads((out / MANIFEST).read_text())


def seal_bundle(out: str | Path, manifest: dict) -> None:
    """Write manifest into out with every network's sha256 from its file, and verify the bundle."""
    for entry in manifest["networks"]:
        entry["sha256"] = file_sha256(Path(out) / entry["file"])
    write_manifest(out, manifest)
    load_objects(out)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export bundle", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True)
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--fp32", action="store_true", help="ship fp32 networks even where int8 passed the gate")
    p.add_argument("--zoom-px", type=float, default=None,
                   help="zoom pass target object size, px on the resize grid (default: from the training "
                        "frames; 0: no zoom pass)")
    p.add_argument("--max-zoom", type=float, default=2.0)
    a = p.parse_args(argv)
    try:
        m = write_bundle(a.work, a.out, prefer="fp32" if a.fp32 else "int8", zoom_px=a.zoom_px,
                         max_zoom=a.max_zoom)
    except (BundleError, FileNotFoundError, ValueError) as e:
        print(f"rcvpose-export bundle: {e}")
        return 1
    for b in load_objects(a.out):
        print(b.summary())
    if "zoom" in m:
        print(f"  zoom pass: objects under {m['zoom']['object_px']} px magnified up to x{m['zoom']['max_zoom']}")
    for name, q in m["quantization"]["networks"].items():
        print(f"  {name}: {q['shipped']} ({q['reason']})")
    return 0
