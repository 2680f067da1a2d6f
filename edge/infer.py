"""Network inference: onnxruntime sessions and the bundle's pre/post-processing.

One InferenceSession per network of a bundle (CPU provider unless told
otherwise). Preprocessing follows the manifest exactly (docs/interfaces.md):
bilinear resize to ``input.resize``, /255, minus mean, divided by std,
zero-padded bottom/right to (``input.height``, ``input.width``), NCHW float32;
``input.channels`` "rgbn" and "rgbns" append the depth's channels on the same grid
(grid_geometry: the camera-frame surface normals, and for "rgbns" each pixel's metric scale). Outputs are cropped back to the resize area, so callers see maps of shape
(resize_height, resize_width).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from edge import geometry
from edge.bundle import Bundle, InputSpec, NetworkSpec, forbid_external_data, output_shape_error


class InferenceError(RuntimeError):
    """A network run that failed or returned outputs of the wrong shape."""


def in_spec_order(image: np.ndarray, spec: InputSpec, order: str = "RGB") -> np.ndarray:
    """Check a (H,W,3) uint8 colour frame and return it in the bundle's channel order."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"colour image must be (H,W,3) uint8, got {image.shape} {image.dtype}")
    return image if order == spec.channel_order else image[:, :, ::-1]


def to_tensor(image: np.ndarray, spec: InputSpec, depth_in: np.ndarray | None = None,
              shape: tuple[int, int] | None = None) -> np.ndarray:
    """(h,w,3) colour in [0,255] on the resize grid -> (1,C,spec.height,spec.width) float32,
    (x/255 - mean)/std, zero-padded bottom/right; C = spec.num_channels. shape: another (height,
    width) to pad to (a zoom grid, for networks that take any grid).

    depth_in: (h,w,C-3) depth channels on the same grid (edge.geometry.depth_channels), channels
    3.. as they are; required when the spec wants them ("rgbn", "rgbns"), refused otherwise.
    """
    if (depth_in is not None) != spec.needs_depth:
        raise ValueError(f"bundle input {spec.channels!r} " +
                         ("needs the depth channels (pass depth_m and K)" if spec.needs_depth else "takes no depth"))
    # (x/255 - mean)/std == x*a + b, one fused pass
    a = (1.0 / (255.0 * np.asarray(spec.std, np.float32))).astype(np.float32)
    b = (-np.asarray(spec.mean, np.float32) / np.asarray(spec.std, np.float32)).astype(np.float32)
    h, w = image.shape[:2]
    out = np.zeros((1, spec.num_channels) + (shape or (spec.height, spec.width)), np.float32)
    chw = np.ascontiguousarray(image.transpose(2, 0, 1))
    out[0, :3, :h, :w] = chw * a[:, None, None] + b[:, None, None]
    if depth_in is not None:
        g = spec.num_channels - 3
        if depth_in.shape != (h, w, g):
            raise ValueError(f"depth channels {depth_in.shape} do not match the colour grid {(h, w, g)}")
        out[0, 3:, :h, :w] = depth_in.transpose(2, 0, 1)
    return out


def depth_for_input(spec: InputSpec, image: np.ndarray, depth_m: np.ndarray | None, K: np.ndarray | None) -> bool:
    """Whether the bundle's input needs the frame's depth ("rgbn", "rgbns"); ValueError when it does and the
    depth (H,W) metres or K is missing, or the depth is not the colour's size."""
    if not spec.needs_depth:
        return False
    if depth_m is None or K is None:
        raise ValueError(f"bundle input {spec.channels!r} needs the frame's depth_m and K")
    if np.shape(depth_m) != image.shape[:2]:
        raise ValueError(f"depth {np.shape(depth_m)} and colour {image.shape[:2]} differ in size")
    return True


def grid_geometry(depth_m: np.ndarray, K: np.ndarray, spec: InputSpec) -> np.ndarray:
    """The depth channels (resize_height, resize_width, C-3) of a frame on the network grid.

    The depth sample of each grid pixel is the nearest frame pixel (output_to_frame_pixels,
    as the estimator samples depth for voting) and K is scaled to the grid (scale_intrinsics):
    geometry.depth_channels(depth_m[rows][:, cols], K', spec.channels), the same as training
    computes on frames cached at the resize size.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {depth_m.shape}")
    hw = (spec.resize_height, spec.resize_width)
    rows, cols = output_to_frame_pixels(hw, depth_m.shape)
    return geometry.depth_channels(depth_m[rows][:, cols], scale_intrinsics(K, hw, depth_m.shape), spec.channels)


def preprocess(image: np.ndarray, spec: InputSpec, order: str = "RGB", depth_m: np.ndarray | None = None,
               K: np.ndarray | None = None) -> np.ndarray:
    """Frame -> network input tensor.

    image: (H,W,3) uint8 in channel order ``order`` (RGB unless told).
    depth_m (H,W) metres and K (3,3) of the frame: used when the bundle's input is
    "rgbn" or "rgbns" (required then), ignored for "rgb".
    Returns (1,C,spec.height,spec.width) float32, C = spec.num_channels:
        x[:3] = (resize(image)/255 - mean) / std, x[3:] = grid_geometry(depth_m, K, spec),
    zero-padded bottom/right.
    """
    image = in_spec_order(image, spec, order)
    h, w = image.shape[:2]
    depth_in = grid_geometry(depth_m, K, spec) if depth_for_input(spec, image, depth_m, K) else None
    if (w, h) != (spec.resize_width, spec.resize_height):
        image = cv2.resize(image, (spec.resize_width, spec.resize_height), interpolation=cv2.INTER_LINEAR)
    return to_tensor(image, spec, depth_in)


def session_options(threads: int = 2, several: bool = False):
    """SessionOptions for one of the bundle's sessions.

    several: more than one session shares the CPU; spinning threads would
    steal each other's cores (FACTS.md: 69 ms -> 31 ms for 3 sessions).
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if several:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    forbid_external_data(so)
    return so


@dataclass
class NetworkOutput:
    """Maps of one network, cropped to the resize area (h, w).

    seg: (h,w) float32 probability (0 where another object of the network scores higher);
    radius: (k,h,w) float32 in radius units; keypoints: which of the bundle's keypoints the radius channels predict.
    """
    seg: np.ndarray
    radius: np.ndarray
    keypoints: tuple[int, ...]


def session_key(net: NetworkSpec) -> tuple[str, str]:
    """What makes two objects' networks one session and one pass: the same file of one bundle, same bytes."""
    return str(net.file), net.sha256


class NetworkSession:
    """One onnxruntime session for one network of a bundle, made from the bytes load_bundle
    hashed (net.model), not from the file, which may have changed since. Objects of one
    schema-2 bundle share a network: give them the same session (pool, keyed by file and sha256)."""

    def __init__(self, net: NetworkSpec, spec: InputSpec, threads: int = 2, several: bool = False,
                 providers: list[str] | None = None, pool: dict | None = None):
        import onnxruntime as ort

        self.net = net
        self.spec = spec
        self.key = session_key(net)
        session = None if pool is None else pool.get(self.key)
        if session is None:
            session = ort.InferenceSession(net.model, session_options(threads, several),
                                           providers=providers or ["CPUExecutionProvider"])
            if pool is not None:
                pool[self.key] = session
        self.session = session
        dims = session.get_inputs()[0].shape
        # a graph of symbolic height and width (export.dynamic_grid) runs on any multiple-of-32 grid
        self.dynamic = len(dims) == 4 and not (isinstance(dims[2], int) or isinstance(dims[3], int))

    def run(self, tensor: np.ndarray, memo: dict | None = None, grid: tuple[int, int] | None = None) -> NetworkOutput:
        """tensor: (1,C,H,W) float32 from preprocess(). memo: the raw outputs of networks already
        run on this same tensor, by (file, sha256) (one pass serves every object of the network).
        grid: (h, w) to crop the outputs to (default: the resize area)."""
        raw = None if memo is None else memo.get(self.key)
        if raw is None:
            try:
                raw = self.session.run([self.net.seg_output, self.net.radius_output], {self.net.input_name: tensor})
            except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types
                raise InferenceError(f"{self.net.file.name}: {e}") from None
            if memo is not None:
                memo[self.key] = raw
        return self.crop(*raw, grid=grid)

    def crop(self, seg: np.ndarray, radius: np.ndarray, grid: tuple[int, int] | None = None) -> NetworkOutput:
        """This object's channels of the raw outputs, cropped to grid (h, w) (default: the resize area)."""
        h, w = grid or (self.spec.resize_height, self.spec.resize_width)
        why = output_shape_error(seg, radius, self.net.channels, h, w)
        if why:
            raise InferenceError(f"{self.net.file.name}: {why}")
        rc = slice(None) if self.net.radius_channels is None else list(self.net.radius_channels)
        own = seg[0, self.net.seg_channel, :h, :w]
        if seg.shape[1] > 1:  # objects of one network: a pixel is the object's whose channel is surest of it
            own = np.where(own >= seg[0, :, :h, :w].max(axis=0), own, np.float32(0))
        return NetworkOutput(own, radius[0, rc, :h, :w], self.net.keypoints)


class BundleNetworks:
    """All sessions of one bundle object; run() maps a colour frame to network outputs."""

    def __init__(self, bundle: Bundle, threads: int = 2, several: bool | None = None,
                 providers: list[str] | None = None, pool: dict | None = None):
        self.bundle = bundle
        several = len(bundle.networks) > 1 if several is None else several
        self.sessions = [NetworkSession(n, bundle.input, threads, several, providers, pool) for n in bundle.networks]
        # whether every network runs on any multiple-of-32 grid (export.dynamic_grid)
        self.dynamic = all(s.dynamic for s in self.sessions)

    def run(self, tensor: np.ndarray, memo: dict | None = None, grid: tuple[int, int] | None = None) -> list[NetworkOutput]:
        return [s.run(tensor, memo, grid) for s in self.sessions]


def output_to_frame_pixels(shape_out: tuple[int, int], shape_frame: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest frame pixel index of every output row and column.

    Output pixel (u', v') sits at frame pixel ((u'+0.5)*W/w - 0.5, (v'+0.5)*H/h - 0.5).
    Returns (rows (h,), cols (w,)) int64 indices into the frame.
    """
    h, w = shape_out
    H, W = shape_frame
    cols = np.clip(np.floor((np.arange(w) + 0.5) * W / w), 0, W - 1).astype(np.int64)
    rows = np.clip(np.floor((np.arange(h) + 0.5) * H / h), 0, H - 1).astype(np.int64)
    return rows, cols


def scale_intrinsics(K: np.ndarray, shape_out: tuple[int, int], shape_frame: tuple[int, int]) -> np.ndarray:
    """K of the output grid: back-projecting output pixel u' with it equals
    back-projecting frame pixel (u'+0.5)*W/w - 0.5 with K.

        fx' = fx * w/W,  cx' = (cx + 0.5) * w/W - 0.5   (same for y)
    """
    (h, w), (H, W) = shape_out, shape_frame
    return geometry.scale_intrinsics(K, w / W, h / H)


def timed(fn, *args):
    """(result, seconds) of fn(*args)."""
    t0 = time.perf_counter()
    r = fn(*args)
    return r, time.perf_counter() - t0
