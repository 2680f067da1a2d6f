"""Object bundle: manifest + ONNX networks + model points, verified on load.

The format is described in docs/interfaces.md (schema_version 1: one object;
schema_version 2: several objects behind one network, `load_objects`). A bundle is
refused before anything runs when a file is missing, a hash is wrong, or the
manifest contradicts itself; the reason is in the BundleError message, one
line naming the bundle, the file and the field.

Each file is read once: its sha256 is checked on the bytes read, and those
same bytes are what the networks run (NetworkSpec.model) and what the model
points are parsed from, so what runs is exactly what was hashed.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from edge import files
from edge.geometry import DEPTH_CHANNELS, DEPTH_PARTS

SCHEMA_VERSION = 1
SCHEMA_VERSIONS = (1, 2)  # 2: "objects", one network with a seg channel and 3 radius channels per object
MANIFEST = "manifest.json"
PRECISIONS = ("fp32", "fp16", "int8")
NUM_KEYPOINTS = 3
# manifest input.channels -> network input channels: the colour (3), then the kind's depth
# channels on the same grid (edge.geometry.depth_channels): rgb 3, rgbn 6 (the camera-frame
# surface normals), rgbns 7 (those and the pixel's metric scale)
INPUT_CHANNELS = {kind: 3 + sum(DEPTH_PARTS[name][1] for name in names) for kind, names in DEPTH_CHANNELS.items()}

MAX_MANIFEST_BYTES = 1 << 20
MAX_JSON_DEPTH = 32  # the demo manifest nests 6 deep
OBJ_ID_RANGE = (1, 65535)  # the serial link's obj_id is a u16 (firmware_bridge/PROTOCOL.md)
SEG_THRESHOLD_RANGE = (0.01, 0.99)
MAX_INPUT_SIDE = 4096
# keypoint triangle area / diameter^2: the demo duck 0.12, the x2 test boxes 1.1
MIN_KEYPOINT_AREA = 1e-3
# keypoints from the model's box centre, in diameters: x2 box corners reach at most sqrt(3) = 1.73
MAX_KEYPOINT_REACH = 3.0
SEG_RANGE_TOLERANCE = 0.01  # an int8 sigmoid dequantizes a little past [0, 1]

_SHA256 = re.compile(r"[0-9a-f]{64}")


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
    model: bytes = field(repr=False, compare=False)  # the verified ONNX bytes; sessions load these
    # which output channels are this object's (schema 2: seg channel k, radius 3k..3k+2), and how
    # many the network has in all; schema 1: channel 0 and every radius channel
    seg_channel: int = 0
    radius_channels: tuple[int, ...] | None = None
    out_channels: tuple[int, int] | None = None  # (seg, radius); None: (1, len(keypoints))

    @property
    def channels(self) -> tuple[int, int]:
        return self.out_channels or (1, len(self.keypoints))


@dataclass(frozen=True)
class InputSpec:
    width: int
    height: int
    resize_width: int
    resize_height: int
    channel_order: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    channels: str = "rgb"  # manifest input.channels, a key of INPUT_CHANNELS

    @property
    def num_channels(self) -> int:
        """Channels of the network input tensor (1, num_channels, height, width)."""
        return INPUT_CHANNELS[self.channels]

    @property
    def needs_depth(self) -> bool:
        """Whether preprocessing needs the frame's depth and K (edge.geometry.depth_channels), not only its colour."""
        return self.channels != "rgb"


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
    # manifest confidence.min_confidence: the ok threshold chosen on held-out frames
    # (export.confidence); None when the bundle has none (the estimator's default applies);
    # inf when the target precision was not reached there (confidence.reached false)
    min_confidence: float | None = None
    # manifest object.colour: the real part's sRGB colour (new-object --colour), for the ok rule's
    # colour check (edge.colour); None: not known (a textured mesh, or none given)
    colour: tuple[int, int, int] | None = None

    def _threshold(self) -> str:
        if math.isinf(self.min_confidence):
            return "ok threshold not reached on held-out frames (no pose is ok), "
        return f"ok threshold {self.min_confidence:.3f}, "

    def summary(self) -> str:
        nets = ", ".join(f"{n.file.name}[{n.precision}] kp{list(n.keypoints)}" for n in self.networks)
        return (f"bundle {self.root}: object {self.name!r} (obj_id {self.obj_id}), "
                f"diameter {self.diameter * 1000:.1f} mm, symmetric={self.symmetric}, "
                f"{'' if self.colour is None else 'colour ' + ','.join(map(str, self.colour)) + ', '}"
                f"input {self.input.width}x{self.input.height}"
                f"{'' if self.input.channels == 'rgb' else ' ' + self.input.channels} "
                f"(resize {self.input.resize_width}x{self.input.resize_height}), "
                f"radius unit {self.radius_scale} m, seg threshold {self.seg_threshold}, "
                f"{'' if self.min_confidence is None else self._threshold()}"
                f"{len(self.model_points)} model points, networks: {nets}")


# --- messages and typed manifest fields -------------------------------------------------------

_KIND_NAMES = {int: "an integer", float: "a number", str: "a string", dict: "an object", list: "a list",
               bool: "a JSON boolean (true/false)"}


def _show(v: Any, limit: int = 60) -> str:
    """repr of a manifest value, cut short: a message stays one readable line."""
    r = repr(v)
    return r if len(r) <= limit else r[:limit] + "..."


def _one_line(e: BaseException, limit: int = 600) -> str:
    s = " ".join(str(e).split())
    return s if len(s) <= limit else s[:limit] + "..."


def _bad(name: str, what: str) -> BundleError:
    return BundleError(f"{MANIFEST} {name} {what}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _typed(v: Any, kind: type, name: str):
    """v as kind (an int is a number; a bool is neither), or BundleError naming the field."""
    if kind is float and _is_number(v):
        return float(v)
    if isinstance(v, kind) and not (kind is int and isinstance(v, bool)):
        return v
    raise _bad(name, f"must be {_KIND_NAMES[kind]}, got {_show(v)}")


def _get(d: dict, key: str, kind: type, where: str):
    """Required field where+key of type kind."""
    if key not in d:
        raise _bad(where + key, "is missing")
    return _typed(d[key], kind, where + key)


def _opt(d: dict, key: str, kind: type, where: str, default):
    """Optional field where+key: default when absent; the right type when present."""
    return default if key not in d else _typed(d[key], kind, where + key)


def _finite_positive(v: float, name: str) -> float:
    if not math.isfinite(v) or v <= 0:
        raise _bad(name, f"must be finite and > 0, got {v}")
    return v


def _numbers(v: Any, n: int, name: str) -> list[float]:
    """A list of n finite numbers."""
    if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
        raise _bad(name, f"must be a list of {n} numbers, got {_show(v)}")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise _bad(name, f"must be finite, got {_show(v)}")
    return out


# --- files ------------------------------------------------------------------------------------

def _read_regular(path: Path, field_name: str | None = None, limit: int | None = None) -> bytes:
    """All bytes of a regular file (edge.files); field_name: the manifest field that names it."""
    what = path.name if field_name is None else f"{path.name} ({MANIFEST} {field_name})"
    try:
        return files.read_regular(path, what, limit)
    except files.FileRefused as e:
        raise BundleError(str(e)) from None


def _inside(real_root: Path, rel: str, name: str) -> Path:
    """The real path of bundle file rel (manifest field name): a relative name that resolves,
    symlinks followed, inside the bundle folder. Symlinks within the bundle are allowed."""
    p = Path(rel)
    if not rel or p.is_absolute() or ".." in p.parts:
        raise _bad(name, f"{rel!r} must be a relative name inside the bundle (no '..', not absolute)")
    try:
        real = (real_root / p).resolve()
    except (OSError, RuntimeError, ValueError) as e:  # symlink loop, NUL byte
        raise _bad(name, f"{rel!r} cannot be resolved ({_one_line(e)})") from None
    if not real.is_relative_to(real_root):
        raise _bad(name, f"{rel!r} resolves outside the bundle folder (to {real})")
    return real


def _read_verified(real_root: Path, rel: str, sha: str, where: str) -> bytes:
    """The bytes of bundle file rel whose sha256 the manifest gives as where+'sha256'."""
    real = _inside(real_root, rel, where + "file")
    data = _read_regular(real, where + "file")
    actual = hashlib.sha256(data).hexdigest()
    if actual != sha:
        raise BundleError(f"{rel}: sha256 mismatch with {MANIFEST} {where}sha256 "
                          f"(manifest {sha[:12]}..., file {actual[:12]}...)")
    return data


def _sha_field(d: dict, where: str) -> str:
    sha = _get(d, "sha256", str, where).lower()
    if not _SHA256.fullmatch(sha):
        raise _bad(where + "sha256", f"must be 64 hex digits, got {_show(sha)}")
    return sha


def _json_depth(v: Any) -> int:
    """Nesting depth of a parsed JSON value (iterative; stops counting past MAX_JSON_DEPTH)."""
    deepest, stack = 0, [(v, 1)]
    while stack:
        x, d = stack.pop()
        if isinstance(x, (dict, list)):
            deepest = max(deepest, d)
            if d > MAX_JSON_DEPTH:
                break
            stack.extend((c, d + 1) for c in (x.values() if isinstance(x, dict) else x))
    return deepest


def _read_manifest(real_root: Path) -> dict:
    try:
        real = (real_root / MANIFEST).resolve()
    except (OSError, RuntimeError) as e:  # symlink loop
        raise BundleError(f"{MANIFEST} cannot be resolved ({_one_line(e)})") from None
    if not real.is_relative_to(real_root):
        raise BundleError(f"{MANIFEST} resolves outside the bundle folder (to {real})")
    try:
        m = files.parse_json(_read_regular(real, limit=MAX_MANIFEST_BYTES), MANIFEST)
    except files.FileRefused as e:
        raise BundleError(str(e)) from None
    if _json_depth(m) > MAX_JSON_DEPTH:
        raise BundleError(f"{MANIFEST} nests deeper than {MAX_JSON_DEPTH} levels")
    if not isinstance(m, dict):
        raise BundleError(f"{MANIFEST} must be a JSON object, got {type(m).__name__}")
    return m


# --- ONNX external data -----------------------------------------------------------------------

# Fields of onnx/onnx.proto that lead from a ModelProto down to every TensorProto.
_ONNX_SUBMESSAGES = {
    "model": {7: "graph", 25: "function"},
    "graph": {1: "node", 5: "tensor", 15: "sparse"},
    "function": {7: "node"},
    "node": {5: "attribute"},
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {1: "tensor", 2: "tensor"},
    "tensor": {},
}
_TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION, _EXTERNAL = 13, 14, 1


def _varint(buf: memoryview, i: int, end: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if i >= end or shift > 63:
            raise ValueError("truncated varint")
        b = buf[i]
        value |= (b & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if b < 0x80:
            return value, i


def _protobuf_fields(buf: memoryview, i: int, end: int) -> Iterator[tuple[int, int, Any]]:
    """(field number, wire type, varint value or (start, end) span) of one protobuf message."""
    while i < end:
        key, i = _varint(buf, i, end)
        num, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i, end)
        elif wire == 2:
            n, i = _varint(buf, i, end)
            value, i = (i, i + n), i + n
        elif wire in (1, 5):
            value, i = None, i + (8 if wire == 1 else 4)
        else:
            raise ValueError(f"wire type {wire} at byte {i}")
        if i > end:
            raise ValueError("truncated field")
        yield num, wire, value


def uses_external_data(model: bytes) -> bool:
    """Whether any tensor of a serialized ONNX model keeps its data outside these bytes.

    Such weights are not covered by the file's sha256, and onnxruntime would read
    them relative to the working directory. ValueError: not a protobuf message.
    """
    buf = memoryview(model)
    stack = [("model", 0, len(buf))]
    while stack:
        kind, start, end = stack.pop()
        for num, wire, value in _protobuf_fields(buf, start, end):
            if kind == "tensor" and (num == _TENSOR_EXTERNAL_DATA or
                                     (num == _TENSOR_DATA_LOCATION and wire == 0 and value == _EXTERNAL)):
                return True
            sub = _ONNX_SUBMESSAGES[kind].get(num)
            if sub and wire == 2:
                stack.append((sub, *value))
    return False


def forbid_external_data(so) -> None:
    """Point onnxruntime's external-data folder of a model loaded from bytes where no file can be
    (a path under os.devnull): a second guard behind load_bundle's uses_external_data check."""
    so.add_session_config_entry("session.model_external_initializers_file_folder_path", os.devnull)


# --- sections of the manifest -----------------------------------------------------------------

def _parse_object(obj: dict, where: str = "object.") -> tuple[str, int, float, bool, tuple[int, int, int] | None]:
    name = _get(obj, "name", str, where)
    obj_id = _get(obj, "obj_id", int, where)
    lo, hi = OBJ_ID_RANGE
    if not lo <= obj_id <= hi:
        raise _bad(where + "obj_id", f"must be an integer in {lo}..{hi}, got {obj_id}")
    diameter = _finite_positive(_get(obj, "diameter", float, where), where + "diameter")
    if diameter > 5.0:
        raise _bad(where + "diameter", f"{diameter} m is implausible (metres expected)")
    symmetric = _opt(obj, "symmetric", bool, where, False)
    colour = _opt(obj, "colour", list, where, None)
    if colour is not None and not (len(colour) == 3 and all(type(c) is int and 0 <= c <= 255 for c in colour)):
        raise _bad(where + "colour", f"must be 3 integers 0-255 (sRGB), got {_show(colour)}")
    return name, obj_id, diameter, symmetric, None if colour is None else tuple(colour)


def _parse_units(m: dict) -> float:
    """radius_scale, checked against units."""
    units = _get(m, "units", dict, "")
    length = _get(units, "length", str, "units.")
    if length != "m":
        raise _bad("units.length", f"must be 'm', got {_show(length)}")
    radius_scale = _finite_positive(_get(m, "radius_scale", float, ""), "radius_scale")
    radius = _get(units, "radius", str, "units.")
    expected = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}.get(radius)
    if expected is None:
        raise _bad("units.radius", f"must be m/dm/cm/mm, got {_show(radius)}")
    if not math.isclose(expected, radius_scale, rel_tol=1e-9):
        raise _bad("radius_scale", f"{radius_scale} contradicts units.radius {radius!r}")
    return radius_scale


def _parse_input(d: dict) -> InputSpec:
    w = _get(d, "width", int, "input.")
    h = _get(d, "height", int, "input.")
    rs = _get(d, "resize", dict, "input.")
    rw = _get(rs, "width", int, "input.resize.")
    rh = _get(rs, "height", int, "input.resize.")
    if not all(0 < s <= MAX_INPUT_SIDE for s in (w, h, rw, rh)):
        raise _bad("input", f"sizes must be in 1..{MAX_INPUT_SIDE}, got {w}x{h} (resize {rw}x{rh})")
    if rw > w or rh > h:
        raise _bad("input.resize", f"{rw}x{rh} larger than input {w}x{h}")
    if w % 32 or h % 32:
        raise _bad("input", f"{w}x{h} must be a multiple of 32")
    pad = _opt(d, "pad", str, "input.", "bottom_right")
    if pad != "bottom_right":
        raise _bad("input.pad", f"{_show(pad)} not supported (bottom_right)")
    order = _get(d, "channel_order", str, "input.")
    if order not in ("RGB", "BGR"):
        raise _bad("input.channel_order", f"must be RGB or BGR, got {_show(order)}")
    mean = _numbers(_get(d, "mean", list, "input."), 3, "input.mean")
    std = _numbers(_get(d, "std", list, "input."), 3, "input.std")
    if any(s <= 0 for s in std):
        raise _bad("input.std", f"must be > 0, got {std}")
    channels = _opt(d, "channels", str, "input.", "rgb")
    if channels not in INPUT_CHANNELS:
        raise _bad("input.channels", f"must be one of {', '.join(INPUT_CHANNELS)}, got {_show(channels)}")
    return InputSpec(w, h, rw, rh, order, tuple(mean), tuple(std), channels)


def _parse_zoom(d, where: str = "") -> ZoomSpec:
    if not isinstance(d, dict):
        raise _bad(where + "zoom", f"must be an object {{object_px, max_zoom}}, got {_show(d)}")
    px = _finite_positive(_get(d, "object_px", float, where + "zoom."), where + "zoom.object_px")
    mz = _get(d, "max_zoom", float, where + "zoom.")
    if not (math.isfinite(mz) and 1.0 <= mz <= 8.0):
        raise _bad(where + "zoom.max_zoom", f"must be in [1, 8], got {mz}")
    return ZoomSpec(float(px), float(mz))


def _parse_keypoints(v: Any, where: str = "") -> np.ndarray:
    if not isinstance(v, list) or len(v) != NUM_KEYPOINTS:
        raise _bad(where + "keypoints", f"must be {NUM_KEYPOINTS} points [x, y, z], got {_show(v)}")
    return np.array([_numbers(p, 3, f"{where}keypoints[{i}]") for i, p in enumerate(v)], np.float64)


def _check_keypoints(kps: np.ndarray, points: np.ndarray, diameter: float, where: str = "") -> None:
    """The keypoints span a triangle (Horn needs 3 non-collinear points) near the model."""
    area = 0.5 * float(np.linalg.norm(np.cross(kps[1] - kps[0], kps[2] - kps[0])))
    if area < MIN_KEYPOINT_AREA * diameter ** 2:
        raise _bad(where + "keypoints", f"are collinear or coincident: triangle area {area / diameter ** 2:.2e} "
                                f"diameter^2, need >= {MIN_KEYPOINT_AREA:g}")
    centre = 0.5 * (points.max(0) + points.min(0)).astype(np.float64)
    reach = np.linalg.norm(kps - centre, axis=1) / diameter
    far = int(np.argmax(reach))
    if reach[far] > MAX_KEYPOINT_REACH:
        raise _bad(f"{where}keypoints[{far}]", f"is {reach[far]:.1f} diameters from the model points' centre "
                                        f"(at most {MAX_KEYPOINT_REACH:g})")


def _parse_seg_threshold(m: dict) -> float:
    thr = _get(m, "seg_threshold", float, "")
    lo, hi = SEG_THRESHOLD_RANGE
    if not lo <= thr <= hi:
        raise _bad("seg_threshold", f"must be in [{lo}, {hi}], got {thr}")
    return thr


def _parse_confidence(d: Any, where: str = "") -> float:
    """The ok threshold; inf when the precision target was not reached on the held-out frames
    (confidence.reached false: no confidence made ok poses right often enough, so none is ok)."""
    if not isinstance(d, dict):
        raise _bad(where + "confidence", f"must be an object {{min_confidence, ...}}, got {_show(d)}")
    thr = _get(d, "min_confidence", float, where + "confidence.")
    if not 0.0 <= thr <= 1.0:
        raise _bad(where + "confidence.min_confidence", f"must be in [0, 1], got {thr}")
    return thr if _opt(d, "reached", bool, where + "confidence.", True) else math.inf


def _parse_network(n: Any, i: int, root: Path, real_root: Path, objects: int = 0) -> NetworkSpec:
    """networks[i]. objects: 0 for schema 1 (its keypoints field names the radius channels); K for
    schema 2 (K seg and 3K radius channels; the caller picks each object's)."""
    where = f"networks[{i}]."
    if not isinstance(n, dict):
        raise _bad(f"networks[{i}]", f"must be an object, got {_show(n)}")
    rel = _get(n, "file", str, where)
    sha = _sha_field(n, where)
    prec = _get(n, "precision", str, where)
    if prec not in PRECISIONS:
        raise _bad(where + "precision", f"must be one of {PRECISIONS}, got {_show(prec)}")
    if objects:
        kp = list(range(NUM_KEYPOINTS))
    else:
        kp = _get(n, "keypoints", list, where)
        if not kp or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k < NUM_KEYPOINTS
                             for k in kp):
            raise _bad(where + "keypoints", f"must be indices in 0..{NUM_KEYPOINTS - 1}, got {_show(kp)}")
    outs = _get(n, "outputs", dict, where)
    seg = _get(outs, "seg", str, where + "outputs.")
    radius = _get(outs, "radius", str, where + "outputs.")
    input_name = _opt(n, "input_name", str, where, "image")
    model = _read_verified(real_root, rel, sha, where)
    try:
        external = uses_external_data(model)
    except ValueError as e:
        raise BundleError(f"{rel}: not an ONNX model ({e})") from None
    if external:
        raise BundleError(f"{rel}: uses ONNX external data, which {MANIFEST} {where}sha256 does not cover; "
                          f"re-export with external_data=False")
    out_channels = (objects, NUM_KEYPOINTS * objects) if objects else None
    return NetworkSpec(root / rel, sha, prec, tuple(kp), input_name, seg, radius, model, out_channels=out_channels)


def _parse_model_points(mp: dict, diameter: float, real_root: Path, where: str = "") -> np.ndarray:
    rel = _get(mp, "file", str, where + "model_points.")
    data = _read_verified(real_root, rel, _sha_field(mp, where + "model_points."), where + "model_points.")
    try:
        pts = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any parse failure is a bad bundle
        raise BundleError(f"{rel}: cannot read model points ({_one_line(e)})") from None
    if (not isinstance(pts, np.ndarray) or pts.dtype.kind not in "fiu" or pts.ndim != 2
            or pts.shape[1] != 3 or len(pts) < 3 or not np.all(np.isfinite(pts))):
        raise BundleError(f"{rel}: model points must be finite numbers (M,3) with M >= 3, "
                          f"got {getattr(pts, 'shape', '?')} {getattr(pts, 'dtype', type(pts).__name__)}")
    count = _opt(mp, "count", int, where + "model_points.", len(pts))
    if count != len(pts):
        raise _bad(where + "model_points.count", f"says {count} points, {rel} has {len(pts)}")
    pts = pts.astype(np.float32)
    # bounding-box diagonal: diameter <= diagonal <= sqrt(3) * diameter for any point set
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    if not (0.3 * diameter <= extent <= 1.75 * diameter + 1e-6):
        raise BundleError(f"{rel}: model points span {extent * 1000:.1f} mm, inconsistent with {MANIFEST} "
                          f"{where or 'object.'}diameter {diameter * 1000:.1f} mm (units?)")
    return pts


def _parse_networks(m: dict, root: Path, real_root: Path) -> list[NetworkSpec]:
    nets_raw = _get(m, "networks", list, "")
    if not nets_raw:
        raise _bad("networks", "is empty")
    networks = [_parse_network(n, i, root, real_root) for i, n in enumerate(nets_raw)]
    covered = sorted(k for n in networks for k in n.keypoints)
    if covered != list(range(NUM_KEYPOINTS)):
        raise _bad("networks", f"must predict each keypoint exactly once, got {covered}")
    return networks


# --- loading ----------------------------------------------------------------------------------

def load_objects(bundle_dir: str | Path, check_onnx: bool = True) -> list[Bundle]:
    """Every object of a bundle folder, verified (schema 1: one; schema 2: one per objects[k], sharing
    the network, whose outputs each reads its own channels of); raises BundleError with the reason.

    check_onnx: also open each network with onnxruntime, check its input and
    output names and shapes, and run it once on a blank input.
    """
    root = Path(bundle_dir)
    try:
        return _load(root, check_onnx)
    except BundleError as e:
        raise BundleError(f"bundle {root}: {e}") from None


def load_bundle(bundle_dir: str | Path, check_onnx: bool = True) -> Bundle:
    """The one object of a bundle folder (load_objects for a bundle of several)."""
    objs = load_objects(bundle_dir, check_onnx)
    if len(objs) != 1:
        raise BundleError(f"bundle {bundle_dir}: holds {len(objs)} objects "
                          f"({', '.join(b.name for b in objs)}); load them with load_objects")
    return objs[0]


def _load(root: Path, check_onnx: bool) -> list[Bundle]:
    if not root.is_dir():
        raise BundleError("folder does not exist")
    real_root = root.resolve()
    m = _read_manifest(real_root)
    ver = _get(m, "schema_version", int, "")
    if ver not in SCHEMA_VERSIONS:
        raise _bad("schema_version", f"{ver} not supported (this runtime reads {', '.join(map(str, SCHEMA_VERSIONS))})")
    radius_scale = _parse_units(m)
    seg_thr = _parse_seg_threshold(m)
    inp = _parse_input(_get(m, "input", dict, ""))
    if ver == 1:
        out = [_object(m, m, "", root, real_root, radius_scale, seg_thr, inp, _parse_networks(m, root, real_root))]
    else:
        out = _load_objects(m, root, real_root, radius_scale, seg_thr, inp)
    if check_onnx:
        for i, net in enumerate(out[0].networks):
            _check_network(net, i, inp)
    return out


def _object(m: dict, d: dict, where: str, root: Path, real_root: Path, radius_scale: float, seg_thr: float,
            inp: InputSpec, networks: list[NetworkSpec]) -> Bundle:
    """One object's Bundle of manifest m: its fields from d (schema 1: m itself, object.*; schema 2:
    objects[k].*); Bundle.manifest is m in both."""
    obj_where = where or "object."
    fields = _get(d, "object", dict, "") if not where else d
    name, obj_id, diameter, symmetric, colour = _parse_object(fields, obj_where)
    kps = _parse_keypoints(_get(d, "keypoints", list, where), where)
    zoom = _parse_zoom(d["zoom"], where) if d.get("zoom") is not None else None
    min_conf = _parse_confidence(d["confidence"], where) if d.get("confidence") is not None else None
    pts = _parse_model_points(_get(d, "model_points", dict, where), diameter, real_root, where)
    _check_keypoints(kps, pts, diameter, where)
    return Bundle(root, m, name, obj_id, diameter, symmetric, kps, radius_scale, seg_thr, inp, networks, pts,
                  zoom, min_conf, colour)


def radius_slice(index: int, keypoints: int = NUM_KEYPOINTS) -> slice:
    """The radius channels of object `index` of a multi-object network (docs/interfaces.md, schema 2):
    index*k .. index*k+k-1 for k keypoints per object; its seg channel is `index`."""
    return slice(index * keypoints, (index + 1) * keypoints)


def _load_objects(m: dict, root: Path, real_root: Path, radius_scale: float, seg_thr: float,
                  inp: InputSpec) -> list[Bundle]:
    """Schema 2: objects[k] is seg channel k and radius channels 3k..3k+2 of the one network."""
    from dataclasses import replace

    objs = _get(m, "objects", list, "")
    if not objs:
        raise _bad("objects", "is empty")
    nets_raw = _get(m, "networks", list, "")
    if len(nets_raw) != 1:
        raise _bad("networks", f"must hold exactly one network in schema_version 2, got {len(nets_raw)}")
    net = _parse_network(nets_raw[0], 0, root, real_root, objects=len(objs))
    out = []
    for k, d in enumerate(objs):
        where = f"objects[{k}]."
        if not isinstance(d, dict):
            raise _bad(f"objects[{k}]", f"must be an object, got {_show(d)}")
        rs = radius_slice(k)
        spec = replace(net, seg_channel=k, radius_channels=tuple(range(rs.start, rs.stop)))
        out.append(_object(m, d, where, root, real_root, radius_scale, seg_thr, inp, [spec]))
    ids = [b.obj_id for b in out]
    if len(set(ids)) != len(ids):
        raise _bad("objects", f"obj_ids must differ, got {ids}")
    return out


# --- networks ---------------------------------------------------------------------------------

def output_shape_error(seg: np.ndarray, radius: np.ndarray, channels: tuple[int, int], h: int, w: int) -> str | None:
    """Why a network's (seg, radius) outputs cannot be cropped to the (h, w) resize area, or None.

    seg must be float32 (1,S,>=h,>=w), radius float32 (1,R,>=h,>=w) with (S, R) = channels
    (NetworkSpec.channels; docs/interfaces.md).
    """
    for role, a, ch in (("seg", seg, channels[0]), ("radius", radius, channels[1])):
        if a.ndim != 4 or a.shape[:2] != (1, ch) or a.shape[2] < h or a.shape[3] < w:
            return f"{role} output shape {a.shape}, expected (1,{ch},>={h},>={w})"
        if a.dtype != np.float32:
            return f"{role} output is {a.dtype}, expected float32"
    return None


def _check_session_io(sess, net: NetworkSpec, where: str, inp: InputSpec) -> None:
    """Names and static shapes of the network's input and outputs against the manifest."""
    ins = {i.name: i for i in sess.get_inputs()}
    outs = {o.name: o for o in sess.get_outputs()}
    if net.input_name not in ins:
        raise BundleError(f"{net.file.name}: no input {net.input_name!r} ({MANIFEST} {where}input_name; "
                          f"has {list(ins)})")
    shape = ins[net.input_name].shape
    want = [1, inp.num_channels, inp.height, inp.width]
    if len(shape) != 4 or any(isinstance(s, int) and s != w for s, w in zip(shape, want)):
        raise BundleError(f"{net.file.name}: input shape {shape} != {want} ({MANIFEST} input.channels "
                          f"{inp.channels!r}, input.width/height)")
    for role, name, ch in (("seg", net.seg_output, net.channels[0]), ("radius", net.radius_output, net.channels[1])):
        if name not in outs:
            raise BundleError(f"{net.file.name}: no {role} output {name!r} ({MANIFEST} {where}outputs.{role}; "
                              f"has {list(outs)})")
        s = outs[name].shape
        if len(s) != 4 or (isinstance(s[1], int) and s[1] != ch):
            raise BundleError(f"{net.file.name}: {role} output shape {s}, expected (1,{ch},H,W) "
                              f"({MANIFEST} {where}keypoints)")


def _check_network(net: NetworkSpec, i: int, inp: InputSpec) -> None:
    """Load the verified bytes with onnxruntime, check names and shapes, and run a blank input:
    a graph that loads but fails at run time is refused here, not after the first frame."""
    import onnxruntime as ort

    where = f"networks[{i}]."
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    forbid_external_data(so)
    try:
        sess = ort.InferenceSession(net.model, so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types
        raise BundleError(f"{net.file.name}: onnxruntime cannot load it ({_one_line(e)})") from None
    _check_session_io(sess, net, where, inp)
    blank = np.zeros((1, inp.num_channels, inp.height, inp.width), np.float32)
    try:
        seg, radius = sess.run([net.seg_output, net.radius_output], {net.input_name: blank})
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"{net.file.name}: fails on a blank {inp.width}x{inp.height} input "
                          f"({_one_line(e)})") from None
    why = output_shape_error(seg, radius, net.channels, inp.resize_height, inp.resize_width)
    if why:
        raise BundleError(f"{net.file.name}: on a blank input, {why} ({MANIFEST} {where}keypoints, input.resize)")
    if not (np.all(np.isfinite(seg)) and np.all(np.isfinite(radius))):
        raise BundleError(f"{net.file.name}: non-finite outputs on a blank input")
    lo, hi = float(seg.min()), float(seg.max())
    if lo < -SEG_RANGE_TOLERANCE or hi > 1 + SEG_RANGE_TOLERANCE:
        raise BundleError(f"{net.file.name}: seg output {lo:.3g}..{hi:.3g} on a blank input is not a "
                          f"probability in [0, 1] ({MANIFEST} {where}outputs.seg; sigmoid missing?)")
