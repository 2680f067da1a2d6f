"""Object bundle: manifest + ONNX networks + model points, verified on load.

The format is described in docs/interfaces.md (schema_version 1). A bundle is
refused before anything runs when a file is missing, a hash is wrong, or the
manifest contradicts itself; the reason is in the BundleError message.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
PRECISIONS = ("fp32", "fp16", "int8")
NUM_KEYPOINTS = 3


class BundleError(ValueError):
    """A bundle that must not be loaded; the message says why."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_manifest(bundle_dir: str | Path, manifest: dict[str, Any]) -> Path:
    """Write manifest.json (sorted keys, stable formatting) into bundle_dir."""
    path = Path(bundle_dir) / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return path


@dataclass(frozen=True)
class NetworkSpec:
    file: Path
    sha256: str
    precision: str
    keypoints: tuple[int, ...]
    input_name: str
    seg_output: str
    radius_output: str


@dataclass(frozen=True)
class InputSpec:
    width: int
    height: int
    resize_width: int
    resize_height: int
    channel_order: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]


@dataclass(frozen=True)
class ZoomSpec:
    """Second, magnified pass (edge.zoom): objects smaller than object_px (longest side, on the
    resize grid) are looked at again magnified by min(object_px / side, max_zoom)."""
    object_px: float
    max_zoom: float


@dataclass
class Bundle:
    root: Path
    manifest: dict[str, Any]
    name: str
    obj_id: int
    diameter: float
    symmetric: bool
    keypoints: np.ndarray  # (3,3) float64, metres, model frame
    radius_scale: float  # metres per network radius unit
    seg_threshold: float
    input: InputSpec
    networks: list[NetworkSpec]
    model_points: np.ndarray = field(repr=False)  # (M,3) float32, metres
    zoom: ZoomSpec | None = None

    def summary(self) -> str:
        nets = ", ".join(f"{n.file.name}[{n.precision}] kp{list(n.keypoints)}" for n in self.networks)
        return (f"bundle {self.root}: object {self.name!r} (obj_id {self.obj_id}), "
                f"diameter {self.diameter * 1000:.1f} mm, symmetric={self.symmetric}, "
                f"input {self.input.width}x{self.input.height} "
                f"(resize {self.input.resize_width}x{self.input.resize_height}), "
                f"radius unit {self.radius_scale} m, seg threshold {self.seg_threshold}, "
                f"{len(self.model_points)} model points, networks: {nets}")


def _get(d: dict, key: str, kind: type | tuple, where: str):
    if not isinstance(d, dict) or key not in d:
        raise BundleError(f"manifest: missing '{where}{key}'")
    v = d[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise BundleError(f"manifest: '{where}{key}' must be {getattr(kind, '__name__', kind)}, got {v!r}")
    return v


def _finite_positive(v: float, name: str) -> float:
    if not math.isfinite(v) or v <= 0:
        raise BundleError(f"manifest: '{name}' must be finite and > 0, got {v}")
    return v


def _check_file(root: Path, rel: str, sha: str, what: str) -> Path:
    p = (root / rel)
    if Path(rel).is_absolute() or ".." in Path(rel).parts:
        raise BundleError(f"{what}: file name {rel!r} must be relative, inside the bundle")
    if not p.is_file():
        raise BundleError(f"{what}: missing file {p}")
    actual = file_sha256(p)
    if actual != sha:
        raise BundleError(f"{what}: sha256 mismatch for {p.name} (manifest {sha[:12]}..., file {actual[:12]}...)")
    return p


def _parse_input(d: dict) -> InputSpec:
    w = _get(d, "width", int, "input.")
    h = _get(d, "height", int, "input.")
    rs = _get(d, "resize", dict, "input.")
    rw = _get(rs, "width", int, "input.resize.")
    rh = _get(rs, "height", int, "input.resize.")
    if min(w, h, rw, rh) <= 0:
        raise BundleError("manifest: input sizes must be positive")
    if rw > w or rh > h:
        raise BundleError(f"manifest: input.resize {rw}x{rh} larger than input {w}x{h}")
    if w % 32 or h % 32:
        raise BundleError(f"manifest: input {w}x{h} must be a multiple of 32")
    if d.get("pad", "bottom_right") != "bottom_right":
        raise BundleError(f"manifest: input.pad {d.get('pad')!r} not supported (bottom_right)")
    order = _get(d, "channel_order", str, "input.")
    if order not in ("RGB", "BGR"):
        raise BundleError(f"manifest: input.channel_order must be RGB or BGR, got {order!r}")
    mean = _get(d, "mean", list, "input.")
    std = _get(d, "std", list, "input.")
    if len(mean) != 3 or len(std) != 3 or not all(isinstance(x, (int, float)) for x in mean + std):
        raise BundleError("manifest: input.mean and input.std must be 3 numbers each")
    if any(s <= 0 for s in std):
        raise BundleError("manifest: input.std must be > 0")
    return InputSpec(w, h, rw, rh, order, tuple(map(float, mean)), tuple(map(float, std)))


def _parse_zoom(d) -> ZoomSpec:
    if not isinstance(d, dict):
        raise BundleError("manifest: zoom must be an object {object_px, max_zoom}")
    px = _finite_positive(_get(d, "object_px", float, "zoom."), "zoom.object_px")
    mz = _get(d, "max_zoom", float, "zoom.")
    if not (math.isfinite(mz) and 1.0 <= mz <= 8.0):
        raise BundleError(f"manifest: zoom.max_zoom must be in [1, 8], got {mz}")
    return ZoomSpec(float(px), float(mz))


def load_bundle(bundle_dir: str | Path, check_onnx: bool = True) -> Bundle:
    """Load and verify a bundle folder; raises BundleError with the reason.

    check_onnx: also open each network with onnx (if installed) or
    onnxruntime and check its input and output names and shapes.
    """
    root = Path(bundle_dir)
    mpath = root / MANIFEST
    if not root.is_dir():
        raise BundleError(f"bundle folder {root} does not exist")
    if not mpath.is_file():
        raise BundleError(f"bundle {root}: missing {MANIFEST}")
    try:
        m = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"bundle {root}: {MANIFEST} is not valid JSON: {e}") from None
    if not isinstance(m, dict):
        raise BundleError(f"bundle {root}: {MANIFEST} must be a JSON object")
    ver = _get(m, "schema_version", int, "")
    if ver != SCHEMA_VERSION:
        raise BundleError(f"manifest: schema_version {ver} not supported (this runtime reads {SCHEMA_VERSION})")

    obj = _get(m, "object", dict, "")
    name = _get(obj, "name", str, "object.")
    obj_id = _get(obj, "obj_id", int, "object.")
    diameter = _finite_positive(_get(obj, "diameter", float, "object."), "object.diameter")
    if diameter > 5.0:
        raise BundleError(f"manifest: object.diameter {diameter} m is implausible (metres expected)")
    symmetric = bool(obj.get("symmetric", False))

    units = _get(m, "units", dict, "")
    if units.get("length") != "m":
        raise BundleError(f"manifest: units.length must be 'm', got {units.get('length')!r}")
    radius_scale = _finite_positive(_get(m, "radius_scale", float, ""), "radius_scale")
    expected_scale = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}.get(units.get("radius"))
    if expected_scale is None:
        raise BundleError(f"manifest: units.radius must be m/dm/cm/mm, got {units.get('radius')!r}")
    if not math.isclose(expected_scale, radius_scale, rel_tol=1e-9):
        raise BundleError(f"manifest: radius_scale {radius_scale} contradicts units.radius {units['radius']!r}")

    kps = np.asarray(_get(m, "keypoints", list, ""), dtype=np.float64)
    if kps.shape != (NUM_KEYPOINTS, 3) or not np.all(np.isfinite(kps)):
        raise BundleError(f"manifest: keypoints must be {NUM_KEYPOINTS}x3 finite numbers, got shape {kps.shape}")
    seg_thr = _get(m, "seg_threshold", float, "")
    if not 0.0 < seg_thr < 1.0:
        raise BundleError(f"manifest: seg_threshold must be in (0, 1), got {seg_thr}")
    inp = _parse_input(_get(m, "input", dict, ""))

    nets_raw = _get(m, "networks", list, "")
    if not nets_raw:
        raise BundleError("manifest: no networks")
    networks: list[NetworkSpec] = []
    covered: list[int] = []
    for i, n in enumerate(nets_raw):
        where = f"networks[{i}]."
        f = _get(n, "file", str, where)
        sha = _get(n, "sha256", str, where)
        prec = _get(n, "precision", str, where)
        if prec not in PRECISIONS:
            raise BundleError(f"manifest: {where}precision must be one of {PRECISIONS}, got {prec!r}")
        kp = _get(n, "keypoints", list, where)
        if not kp or not all(isinstance(k, int) and 0 <= k < NUM_KEYPOINTS for k in kp):
            raise BundleError(f"manifest: {where}keypoints must be indices in 0..{NUM_KEYPOINTS - 1}, got {kp}")
        outs = _get(n, "outputs", dict, where)
        path = _check_file(root, f, sha, f"network {f}")
        networks.append(NetworkSpec(path, sha, prec, tuple(kp), n.get("input_name", "image"),
                                    _get(outs, "seg", str, where + "outputs."),
                                    _get(outs, "radius", str, where + "outputs.")))
        covered += kp
    if sorted(covered) != list(range(NUM_KEYPOINTS)):
        raise BundleError(f"manifest: networks must predict each keypoint exactly once, got {sorted(covered)}")

    mp = _get(m, "model_points", dict, "")
    mp_path = _check_file(root, _get(mp, "file", str, "model_points."), _get(mp, "sha256", str, "model_points."),
                          "model points")
    try:
        pts = np.load(mp_path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any parse failure is a bad bundle
        raise BundleError(f"model points {mp_path.name}: cannot read ({e})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3 or not np.all(np.isfinite(pts)):
        raise BundleError(f"model points: need finite (M,3) with M >= 3, got {pts.shape}")
    if "count" in mp and mp["count"] != len(pts):
        raise BundleError(f"model points: manifest says {mp['count']} points, file has {len(pts)}")
    pts = pts.astype(np.float32)
    # bounding-box diagonal: diameter <= diagonal <= sqrt(3) * diameter for any point set
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    if not (0.3 * diameter <= extent <= 1.75 * diameter + 1e-6):
        raise BundleError(f"model points span {extent * 1000:.1f} mm, inconsistent with diameter "
                          f"{diameter * 1000:.1f} mm (units?)")

    zoom = _parse_zoom(m["zoom"]) if m.get("zoom") is not None else None
    b = Bundle(root, m, name, obj_id, diameter, symmetric, kps, radius_scale, seg_thr, inp, networks, pts, zoom)
    if check_onnx:
        for net in networks:
            _check_network_io(net, inp)
    return b


def _check_network_io(net: NetworkSpec, inp: InputSpec) -> None:
    """Open the ONNX file with onnxruntime and check names and static shapes."""
    import onnxruntime as ort

    try:
        so = ort.SessionOptions()
        so.log_severity_level = 3
        sess = ort.InferenceSession(str(net.file), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"network {net.file.name}: onnxruntime cannot load it ({e})") from None
    ins = {i.name: i for i in sess.get_inputs()}
    outs = {o.name: o for o in sess.get_outputs()}
    if net.input_name not in ins:
        raise BundleError(f"network {net.file.name}: no input {net.input_name!r} (has {list(ins)})")
    shape = ins[net.input_name].shape
    want = [1, 3, inp.height, inp.width]
    if len(shape) != 4 or any(isinstance(s, int) and s != w for s, w in zip(shape, want)):
        raise BundleError(f"network {net.file.name}: input shape {shape} != {want}")
    for role, name, ch in (("seg", net.seg_output, 1), ("radius", net.radius_output, len(net.keypoints))):
        if name not in outs:
            raise BundleError(f"network {net.file.name}: no {role} output {name!r} (has {list(outs)})")
        s = outs[name].shape
        if len(s) != 4 or (isinstance(s[1], int) and s[1] != ch):
            raise BundleError(f"network {net.file.name}: {role} output shape {s}, expected (1,{ch},H,W)")
