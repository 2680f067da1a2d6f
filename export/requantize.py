"""`rcvpose-export requantize`: re-quantize a bundle's INT8 networks without their work folder.

An INT8 bundle made with full-range (8-bit) weights saturates on x86 CPUs
without VNNI (export.quantize.quantize_int8, reduce_range). When only the
bundle is left, each QDQ network is folded back to float:

    weights   w = (q - zero_point) * scale     (per channel; the values the INT8 net used)
    activations  Q -> DQ pairs become Clip((0 - zp) s, (255 - zp) s): the uint8 range
                 stands in for the Relu the quantizer removed, so the float graph is the
                 INT8 one without its rounding

then quantized again (7-bit weights, uint8 activations, MinMax) on frames of
BOP scenes the caller names (never the scenes the bundle is scored on).
fp32 networks are copied as they are.

    rcvpose-export requantize --bundle IN --out OUT --calibration SCENE [SCENE ...]
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def fold_qdq(model):
    """A QDQ onnx.ModelProto -> the float model it computes without rounding (see the module docstring)."""
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    inits = {i.name: i for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}

    def const(name: str) -> np.ndarray:
        return numpy_helper.to_array(inits[name]).astype(np.float64)

    rename: dict[str, str] = {}
    new_inits, clips, drop = [], [], set()
    graph_outputs = {o.name for o in g.output}
    for n in g.node:
        if n.op_type != "DequantizeLinear":
            continue
        zp_name = n.input[2] if len(n.input) > 2 else ""
        if n.input[0] in inits:  # a weight or bias
            q, s = const(n.input[0]), const(n.input[1])
            zp = const(zp_name) if zp_name else np.zeros_like(s)
            axis = next((a.i for a in n.attribute if a.name == "axis"), 1)
            if s.ndim == 1 and q.ndim > 1:
                shape = [1] * q.ndim
                shape[axis] = -1
                s, zp = s.reshape(shape), zp.reshape(shape)
            new_inits.append(numpy_helper.from_array(((q - zp) * s).astype(np.float32), n.output[0]))
            drop.add(id(n))
            continue
        qn = producer.get(n.input[0])
        if qn is None or qn.op_type != "QuantizeLinear":
            raise ValueError(f"DequantizeLinear {n.name!r} follows {qn.op_type if qn else 'no node'}, "
                             "not a QuantizeLinear: not a QDQ graph this can fold")
        s = float(const(qn.input[1]))
        zp = float(const(qn.input[2])) if len(qn.input) > 2 and qn.input[2] else 0.0
        lo_hi = (-128.0, 127.0) if inits[qn.input[2]].data_type == onnx.TensorProto.INT8 else (0.0, 255.0)
        clip = n.output[0] + "_range"
        new_inits += [numpy_helper.from_array(np.array((lo_hi[0] - zp) * s, np.float32), clip + "_lo"),
                      numpy_helper.from_array(np.array((lo_hi[1] - zp) * s, np.float32), clip + "_hi")]
        out = n.output[0] if n.output[0] in graph_outputs else clip  # a graph output keeps its name
        clips.append(helper.make_node("Clip", [qn.input[0], clip + "_lo", clip + "_hi"], [out], name=clip))
        if out != n.output[0]:
            rename[n.output[0]] = out
        drop |= {id(n), id(qn)}

    kept = [n for n in g.node if id(n) not in drop] + clips
    for n in kept:
        for i, x in enumerate(n.input):
            n.input[i] = rename.get(x, x)
    made = {o: k for k, n in enumerate(kept) for o in n.output}
    order, seen = [], set()

    def visit(k: int) -> None:  # topological order: a Clip sits where its Q/DQ pair was
        if k in seen:
            return
        seen.add(k)
        for x in kept[k].input:
            if x in made:
                visit(made[x])
        order.append(kept[k])

    for k in range(len(kept)):
        visit(k)
    del g.node[:]
    g.node.extend(order)
    used = {x for n in g.node for x in n.input}
    keep = [i for i in g.initializer if i.name in used and i.name not in {x.name for x in new_inits}]
    del g.initializer[:]
    g.initializer.extend(keep + [i for i in new_inits if i.name in used])
    onnx.checker.check_model(model)
    return model


def calibration_inputs(bundle, scenes: list[Path], count: int) -> list[np.ndarray]:
    """Up to count network inputs (1,C,H,W) of the scenes' frames, evenly spread, as the edge preprocesses."""
    from edge.infer import preprocess
    from edge.sources.bop_scene import read_scene

    frames = [f for s in scenes for f in read_scene(s)]
    if not frames:
        raise ValueError(f"no frames in the calibration scenes {[str(s) for s in scenes]}")
    pick = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    return [preprocess(frames[i].rgb, bundle.input, depth_m=frames[i].depth_m(), K=frames[i].K) for i in pick]


def requantize_bundle(src: str | Path, out: str | Path, scenes: list[str | Path], count: int = 64) -> dict:
    """Write out/: src with each INT8 network folded and quantized again (7-bit weights); returns the
    manifest's new quantization section."""
    import onnx

    from edge.bundle import load_bundle
    from export.bundle_writer import copy_bundle, seal_bundle
    from export.quantize import quantize_int8

    src, out = Path(src), Path(out)
    b = load_bundle(src)
    if out.resolve() == src.resolve() or out.exists():  # before the calibration frames are read
        raise ValueError(f"--out {out}: must be a new folder, not the bundle itself or an existing path")
    xs = calibration_inputs(b, [Path(s) for s in scenes], count)
    manifest = copy_bundle(src, out)
    section = {"method": "requantized: QDQ folded to float, static QDQ again", "weights": "int7 (reduce_range)",
               "activations": "uint8", "calibration_frames": len(xs),
               "calibration_scenes": [str(s) for s in scenes], "from": str(src), "networks": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for spec, entry in zip(b.networks, manifest["networks"]):
            if spec.precision != "int8":
                continue
            folded = Path(tmp) / f"{spec.file.stem}.float.onnx"
            onnx.save(fold_qdq(onnx.load_from_string(spec.model)), str(folded))
            rep = quantize_int8(folded, out / entry["file"], xs, input_name=spec.input_name)
            section["networks"][Path(entry["file"]).stem] = {"shipped": "int8",
                                                             **{k: rep[k] for k in ("weights", "fp32_nodes", "bytes")}}
    manifest["quantization"] = section
    manifest.pop("confidence", None)  # chosen for the old networks: choose again (export.confidence)
    seal_bundle(out, manifest)
    load_bundle(out)
    return section


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export requantize", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", required=True, help="the INT8 bundle to re-quantize")
    p.add_argument("--out", required=True, help="new bundle folder")
    p.add_argument("--calibration", nargs="+", required=True, help="BOP scene folders to calibrate on")
    p.add_argument("--frames", type=int, default=64, help="calibration frames (evenly spread over the scenes)")
    a = p.parse_args(argv)
    print(json.dumps(requantize_bundle(a.bundle, a.out, a.calibration, a.frames)))
    return 0
