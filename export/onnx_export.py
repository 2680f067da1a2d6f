"""torch -> ONNX (opset 17, weights inside the file) with a parity check.

The exported graph takes ``image`` (1,C,H,W) float32 (normalised, as the
bundle's preprocessing; C = 3 for rgb networks, 6 for rgbn, 7 for rgbns) and returns ``seg`` (1,1,H,W) probability and
``radius`` (1,k,H,W). Parity: max |torch - onnxruntime| over both outputs on
the given inputs; above ``tolerance`` the export fails (ParityError).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

INPUT, SEG, RADIUS = "image", "seg", "radius"
OPSET = 17


class ParityError(RuntimeError):
    """The ONNX graph disagrees with torch beyond the tolerance."""


def ort_session(path: str | Path, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def ort_forward(sess):
    """Callable x (1,C,H,W) -> (seg, radius) numpy, for the gate and evaluation."""
    def f(x: np.ndarray):
        seg, rad = sess.run([SEG, RADIUS], {INPUT: np.ascontiguousarray(x, np.float32)})
        return seg, rad
    return f


def export_onnx(net, path: str | Path, height: int, width: int, opset: int = OPSET) -> Path:
    """Export net (eval mode) for a static (1,C,height,width) input, C = net.config.in_channels;
    weights inside the .onnx."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = net.eval().cpu()
    x = torch.zeros(1, net.config.in_channels, height, width)
    torch.onnx.export(net, (x,), str(path), input_names=[INPUT], output_names=[SEG, RADIUS],
                      opset_version=opset, dynamo=True, external_data=False, optimize=True, verbose=False)
    data = Path(str(path) + ".data")
    if data.exists():  # never ship split weights
        raise RuntimeError(f"exporter wrote external data {data}")
    return path


def parity(net, onnx_path: str | Path, inputs: np.ndarray) -> float:
    """max |torch - onnxruntime| over seg and radius for inputs (B,C,H,W), one at a time."""
    import torch

    sess = ort_session(onnx_path)
    worst = 0.0
    for x in inputs:
        with torch.no_grad():
            ts, tr = net(torch.from_numpy(x[None].astype(np.float32)))
        os_, or_ = ort_forward(sess)(x[None])
        worst = max(worst, float(np.abs(ts.numpy() - os_).max()), float(np.abs(tr.numpy() - or_).max()))
    return worst


def export_checked(net, path: str | Path, inputs: np.ndarray, tolerance: float = 1e-3) -> dict:
    """Export, then check parity on inputs; raises ParityError above tolerance. Returns a report."""
    t0 = time.time()
    _, c, h, w = inputs.shape
    if c != net.config.in_channels:
        raise ValueError(f"parity inputs have {c} channels, the {net.config.input} network takes "
                         f"{net.config.in_channels}")
    export_onnx(net, path, h, w)
    err = parity(net, path, inputs)
    report = {"file": str(path), "opset": OPSET, "parity_max_abs": err, "tolerance": tolerance,
              "bytes": Path(path).stat().st_size, "seconds": round(time.time() - t0, 1)}
    if not np.isfinite(err) or err > tolerance:
        raise ParityError(f"ONNX export {path}: max |torch - onnxruntime| = {err:.3g} > {tolerance}")
    return report


def sample_inputs(work: str | Path, count: int, height: int, width: int, seed: int = 1, channels: str = "rgb",
                  cache=None) -> np.ndarray:
    """Cached frames as network inputs (count,C,height,width), zero-padded (train.cached_frame_tensor)."""
    from export.train import cached_frame_tensor
    from export.workdir import work_cache

    cache = work_cache(work) if cache is None else cache
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cache), size=min(count, len(cache)), replace=False)
    return np.stack([cached_frame_tensor(cache, i, channels, size=(height, width)) for i in pick])


def export_all(work: str | Path, height: int = 256, width: int = 320, tolerance: float = 1e-3) -> list[dict]:
    """WORK/nets/* -> WORK/onnx/NAME.fp32.onnx with parity on cached frames (input as each network's)."""
    from export.train import load_network
    from export.workdir import work_cache

    work = Path(work)
    cache = work_cache(work)
    inputs: dict[str, np.ndarray] = {}  # per input kind (rgb, rgbn, rgbns)
    reports = []
    for d in sorted((work / "nets").glob("*/summary.json")):
        net, summary = load_network(d.parent)
        kind = net.config.input
        if kind not in inputs:
            inputs[kind] = sample_inputs(work, 4, height, width, channels=kind, cache=cache)
        rep = export_checked(net, work / "onnx" / f"{summary['name']}.fp32.onnx", inputs[kind], tolerance)
        rep["name"], rep["input"] = summary["name"], kind
        reports.append(rep)
        (work / "onnx" / f"{summary['name']}.export.json").write_text(json.dumps(rep, indent=2) + "\n")
    if not reports:
        raise FileNotFoundError(f"no trained networks under {work / 'nets'}")
    return reports


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export onnx", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--tolerance", type=float, default=1e-3)
    a = p.parse_args(argv)
    try:
        for r in export_all(a.work, a.height, a.width, a.tolerance):
            print(f"{r['name']}: {r['file']} ({r['bytes'] / 1e6:.1f} MB), parity max abs {r['parity_max_abs']:.2e}")
    except ParityError as e:
        print(f"rcvpose-export onnx: {e}")
        return 1
    return 0
