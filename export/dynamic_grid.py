"""Networks that take any grid whose sides are multiples of 32 (`rcvpose-export dynamic-grid`).

The exporter traces the network at one input size (the bundle's, 256x320),
so every decoder upsampling is a Resize to constant ``sizes``. Each of them
doubles its input (the skip below is exactly 2x larger on a multiple-of-32
grid), so ``sizes`` becomes ``scales = (1, 1, 2, 2)`` and the input's height
and width become symbolic: the same weights then run on the small square
grid of the zoom pass (edge.zoom.grid_side), at a fraction of the cost of
the whole frame grid. The rewrite is refused unless shape inference shows
every Resize doubling its input at the traced size, and the result must
match the traced graph exactly there. The work folder keeps the traced
graphs (onnxruntime's quantizer needs their static shapes); the bundle
writer ships them rewritten.

    rcvpose-export dynamic-grid --bundle IN --out OUT
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from edge.zoom import GRID_MULTIPLE

SCALES = "resize_scales_x2"


def is_dynamic(model) -> bool:
    """Whether the first graph input's height and width are symbolic (onnx.ModelProto)."""
    dims = model.graph.input[0].type.tensor_type.shape.dim
    return len(dims) == 4 and not (dims[2].HasField("dim_value") or dims[3].HasField("dim_value"))


def dynamic_grid(model):
    """onnx.ModelProto traced at a static (1,C,H,W) -> the same graph with symbolic H and W.

    ValueError when a Resize does not exactly double its input at the traced size.
    """
    import onnx
    from onnx import numpy_helper

    if is_dynamic(model):
        return model
    g = model.graph
    inferred = onnx.shape_inference.infer_shapes(model)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(inferred.graph.value_info) + list(inferred.graph.input)}
    inits = {i.name: i for i in g.initializer}
    resizes = [n for n in g.node if n.op_type == "Resize"]
    for n in resizes:
        src = shapes.get(n.input[0])
        sizes = n.input[3] if len(n.input) > 3 else ""
        if sizes not in inits or not src or len(src) != 4:
            raise ValueError(f"Resize {n.name!r}: no constant sizes or no inferred input shape")
        want = numpy_helper.to_array(inits[sizes]).tolist()
        if want != [src[0], src[1], 2 * src[2], 2 * src[3]]:
            raise ValueError(f"Resize {n.name!r} maps {src} to {want}, not x2: cannot make the grid dynamic")
    g.initializer.append(numpy_helper.from_array(np.array([1, 1, 2, 2], np.float32), SCALES))
    for n in resizes:
        n.input[2] = SCALES
        del n.input[3]
    for v in list(g.input) + list(g.output):
        dims = v.type.tensor_type.shape.dim
        dims[2].dim_param, dims[3].dim_param = "H", "W"
    del g.value_info[:]
    used = {x for n in g.node for x in n.input}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)
    onnx.checker.check_model(model)
    return model


def _outputs(model_bytes: bytes, x: np.ndarray) -> list[np.ndarray]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    # unoptimised, so the same kernels run on both graphs: with the input's size known, onnxruntime's
    # optimiser may pick other ones (1.32 does, 6e-8 apart), and only the rewrite is being checked here
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
    return sess.run(None, {sess.get_inputs()[0].name: x})


def dynamic_file(src: str | Path, out: str | Path, seed: int = 0) -> dict:
    """Rewrite the ONNX file src into out (dynamic_grid) and check it: the same outputs as src at the
    traced size (exactly), and outputs of the input's size on a 96x96 grid. Returns a report."""
    import onnx

    model = onnx.load(str(src))
    dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    try:
        new = dynamic_grid(onnx.load(str(src)))
    except ValueError as e:
        raise ValueError(f"{src}: {e}") from None
    data = new.SerializeToString()
    report = {"file": str(out), "traced": dims[2:] if not is_dynamic(model) else None}
    if not is_dynamic(model):
        x = np.random.default_rng(seed).normal(size=dims).astype(np.float32)
        diff = max(float(np.abs(a - b).max()) for a, b in zip(_outputs(model.SerializeToString(), x),
                                                               _outputs(data, x)))
        if diff != 0.0:
            raise ValueError(f"{src}: the dynamic graph differs from the traced one by {diff:.3g}")
        report["max_abs_vs_traced"] = diff
        small = np.zeros((dims[0], dims[1], 3 * GRID_MULTIPLE, 3 * GRID_MULTIPLE), np.float32)
        for o in _outputs(data, small):
            if tuple(o.shape[2:]) != small.shape[2:]:
                raise ValueError(f"{src}: on a 96x96 grid an output is {o.shape}")
    Path(out).write_bytes(data)
    return report


def dynamic_bundle(src: str | Path, out: str | Path) -> dict:
    """Write out/: bundle src with every network made dynamic (dynamic_file), sha256s updated."""
    from export.bundle_writer import copy_bundle, seal_bundle

    manifest = copy_bundle(src, out)
    reports = {e["file"]: dynamic_file(Path(src) / e["file"], Path(out) / e["file"]) for e in manifest["networks"]}
    seal_bundle(out, manifest)
    return reports


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export dynamic-grid", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", required=True, help="bundle whose networks were traced at one input size")
    p.add_argument("--out", required=True, help="new bundle folder")
    a = p.parse_args(argv)
    print(json.dumps(dynamic_bundle(a.bundle, a.out)))
    return 0
