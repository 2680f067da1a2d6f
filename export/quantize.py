"""Static INT8 quantization (onnxruntime QDQ) with calibration and the accuracy gate.

quant_pre_process (shape inference + graph optimisation), then
quantize_static: QDQ format, per-channel int8 weights in 7 bits (reduce_range), uint8 activations
(U8S8; on this CPU ~3x faster than fp32, while S8S8 was slower than fp32,
see FACTS.md), MinMax calibration on rendered frames of the object. The head
(the last Conv and what follows it: sigmoid, slices) stays fp32 so that the
radius output keeps full resolution; it costs one 1x1 conv.
CalibMaxIntermediateOutputs stays unset: in onnxruntime 1.32 it drops data.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from export.dataset import network_input_kind
from export.gate import GateFrame, GateThresholds, compare


class _Reader:
    """onnxruntime CalibrationDataReader over a list of (1,C,H,W) inputs."""

    def __init__(self, input_name: str, inputs: Sequence[np.ndarray]):
        self.name, self.inputs, self.i = input_name, list(inputs), 0

    def get_next(self):
        if self.i >= len(self.inputs):
            return None
        x = self.inputs[self.i]
        self.i += 1
        return {self.name: np.ascontiguousarray(x, np.float32)}

    def rewind(self):
        self.i = 0


def head_nodes(model) -> list[str]:
    """Names of the nodes from the last Conv to the outputs (kept in fp32)."""
    producers = {o: n for n in model.graph.node for o in n.output}
    keep, stack = [], [o.name for o in model.graph.output]
    seen = set()
    while stack:
        n = producers.get(stack.pop())
        if n is None or id(n) in seen:
            continue
        seen.add(id(n))
        keep.append(n.name)
        if n.op_type != "Conv":
            stack.extend(n.input)
    return [k for k in keep if k]


def quantize_int8(fp32_path: str | Path, out_path: str | Path, calibration: Sequence[np.ndarray],
                  input_name: str = "image", keep_head_fp32: bool = True, reduce_range: bool = True) -> dict:
    """fp32 ONNX -> U8S8 QDQ ONNX calibrated on inputs (each (1,C,H,W)). Returns a report.

    reduce_range: 7-bit weights. x86 CPUs without VNNI multiply u8 x s8 pairs into saturating
    int16 (vpmaddubsw), so full-range weights overflow there and the bundle is worse on exactly
    the hosts that differ from the export machine; 7 bits cannot overflow.
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static

    t0 = time.time()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre))
        exclude = head_nodes(onnx.load(str(pre))) if keep_head_fp32 else []
        quantize_static(str(pre), str(out_path), _Reader(input_name, calibration), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=exclude or None,
                        reduce_range=reduce_range)
    return {"file": str(out_path), "method": "static QDQ, MinMax, per-channel", "activations": "uint8",
            "weights": "int7 (reduce_range)" if reduce_range else "int8", "calibration_frames": len(calibration),
            "fp32_nodes": exclude,
            "bytes": out_path.stat().st_size, "seconds": round(time.time() - t0, 1)}


def gate_frames(work: str | Path, summary: dict, height: int, width: int, count: int = 24,
                seed: int = 2, cache=None) -> list[GateFrame]:
    """The network's held-out cached frames (never trained on) with their ground truth, as its input."""
    from export.targets import radius_targets
    from export.workdir import read_objects, work_cache

    objs = read_objects(work)
    cache = work_cache(work) if cache is None else cache
    keypoint_ids = summary["keypoints"]
    pool = np.asarray(summary["held_out"], int)
    if not len(pool):
        raise ValueError(f"network {summary['name']} has no held-out frames for the gate")
    pick = np.random.default_rng(seed).choice(pool, size=min(count, len(pool)), replace=False)
    frames = []
    for i in pick:
        x = cached_input(cache, i, network_input_kind(summary), height, width)
        m = cache.mask[i].astype(bool)
        o = cache.object_of(i)
        r, v = radius_targets(cache.depth_m(i), cache.K[i], m, cache.R[i], cache.t[i],
                              objs[o]["keypoints"][keypoint_ids], objs[o]["radius_scale"])
        frames.append(GateFrame(x, m, r, v, o))
    return frames



def cached_input(cache, i: int, channels: str, height: int, width: int) -> np.ndarray:
    """Cached frame i as a (1,C,height,width) network input (export.train.cached_frame_tensor)."""
    from export.train import cached_frame_tensor

    return cached_frame_tensor(cache, int(i), channels, size=(height, width))[None]


def calibration_inputs(work: str | Path, count: int, height: int, width: int, held_out=(),
                       seed: int = 3, channels: str = "rgb", cache=None) -> list[np.ndarray]:
    """Cached frames outside held_out (whole frames, as the edge sees them) for calibration."""
    from export.workdir import work_cache

    cache = work_cache(work) if cache is None else cache
    train = np.setdiff1d(np.arange(len(cache)), np.asarray(list(held_out), int))
    pick = np.random.default_rng(seed).choice(train, size=min(count, len(train)), replace=False)
    return [cached_input(cache, i, channels, height, width) for i in pick]


def quantize_all(work: str | Path, height: int = 256, width: int = 320, calibration: int = 64,
                 thresholds: GateThresholds = GateThresholds()) -> list[dict]:
    """WORK/onnx/NAME.fp32.onnx -> NAME.int8.onnx, gated; writes NAME.quant.json with the verdict.

    The verdict's 'ship' is 'int8' when the gate passed, else 'fp32'.
    """
    from export.onnx_export import ort_forward, ort_session
    from export.workdir import work_cache

    work = Path(work)
    reports = []
    cache = None  # read once for every network (several objects: their caches concatenated)
    for fp in sorted((work / "onnx").glob("*.fp32.onnx")):
        cache = work_cache(work) if cache is None else cache
        name = fp.name[: -len(".fp32.onnx")]
        summary = json.loads((work / "nets" / name / "summary.json").read_text())
        q = fp.with_name(f"{name}.int8.onnx")
        kind = network_input_kind(summary)
        rep = quantize_int8(fp, q, calibration_inputs(work, calibration, height, width, summary["held_out"],
                                                      channels=kind, cache=cache))
        frames = gate_frames(work, summary, height, width, cache=cache)
        g = compare(ort_forward(ort_session(fp)), ort_forward(ort_session(q)), frames, thresholds)
        rep.update(name=name, gate=g, ship="int8" if g["passed"] else "fp32")
        rep["latency_ms"] = {"fp32": latency_ms(fp, height, width), "int8": latency_ms(q, height, width)}
        rep["input"] = kind
        (work / "onnx" / f"{name}.quant.json").write_text(json.dumps(rep, indent=2) + "\n")
        reports.append(rep)
    if not reports:
        raise FileNotFoundError(f"no fp32 ONNX files under {work / 'onnx'} (run `rcvpose-export onnx`)")
    return reports


def latency_ms(path: str | Path, height: int, width: int, runs: int = 10) -> float:
    """Median single-frame latency (ms), onnxruntime CPU, 2 threads."""
    from export.onnx_export import ort_forward, ort_session

    sess = ort_session(path)
    f = ort_forward(sess)
    c = sess.get_inputs()[0].shape[1]
    x = np.zeros((1, c if isinstance(c, int) else 3, height, width), np.float32)
    f(x)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f(x)
        ts.append(time.perf_counter() - t0)
    return round(1000 * float(np.median(ts)), 2)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export quantize", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--calibration", type=int, default=64, help="calibration frames")
    p.add_argument("--max-radius-increase", type=float, default=GateThresholds().max_radius_increase)
    p.add_argument("--min-mask-iou", type=float, default=GateThresholds().min_mask_iou)
    a = p.parse_args(argv)
    th = GateThresholds(max_radius_increase=a.max_radius_increase, min_mask_iou=a.min_mask_iou)
    for r in quantize_all(a.work, a.height, a.width, a.calibration, th):
        g = r["gate"]
        verdict = "PASS -> int8" if g["passed"] else "FAIL -> keeping fp32 (" + "; ".join(g["reasons"]) + ")"
        print(f"{r['name']}: radius L1 fp32 {g['radius_l1_fp32']:.4f} int8 {g['radius_l1_candidate']:.4f} "
              f"(+{g['radius_increase']:.4f}), mask IoU vs fp32 {g['mask_iou_vs_fp32']:.3f}, "
              f"latency fp32 {r['latency_ms']['fp32']} ms int8 {r['latency_ms']['int8']} ms: {verdict}")
    return 0
