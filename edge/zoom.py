"""The magnified second pass: a far object is looked at again, larger.

The network resolves an object only as well as its pixels allow: at 320x240
the demo duck spans 25-50 px, and the radius error of far frames (~25 px)
was 2-3x that of near ones. When the first pass finds the object smaller than
the bundle's ``zoom.object_px`` (longest side of its mask on the resize grid),
the frame region around it is resampled onto the same network grid magnified
by z = min(object_px / side, max_zoom), and the network runs again there.
Radii are distances in the model, so they do not change with the zoom; only
the grid's pixels, depth samples and intrinsics do.

A window maps frame pixel centres (u, v) to grid pixel centres

    u' = sx u + bx,   v' = sy v + by

(the first pass is the window sx = w/W, bx = sx/2 - 1/2). Networks that take
any multiple-of-32 grid (export.dynamic_grid) look through a small square grid
around the object (grid_side: twice zoom.object_px) instead of one as large as
the first pass's, which costs a fraction of the pass. Measured on
sim_inputs/duck with a partly trained demo network: ADD < 10% of the diameter
58% -> 92% (unoccluded) and 29% -> 46% (occluded) with object_px 52.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from edge import geometry
from edge.bundle import InputSpec, ZoomSpec
from edge.infer import depth_for_input, in_spec_order, to_tensor


@dataclass(frozen=True)
class Window:
    """Axis-aligned frame -> grid map (see the module docstring); grid (h, w), zoom z over the first pass."""
    sx: float
    sy: float
    bx: float
    by: float
    h: int
    w: int
    zoom: float = 1.0

    @property
    def affine(self) -> np.ndarray:
        """(2,3) float64: grid = A @ [u, v, 1] (cv2.warpAffine's forward matrix)."""
        return np.array([[self.sx, 0.0, self.bx], [0.0, self.sy, self.by]])

    def frame_pixels(self, frame_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest frame pixel of every grid row and column, and which grid pixels fall inside the frame.

        Returns rows (h,) and cols (w,) int64 (clipped into the frame) and inside (h,w) bool.
        """
        H, W = frame_shape
        u = np.floor((np.arange(self.w) - self.bx) / self.sx + 0.5).astype(np.int64)
        v = np.floor((np.arange(self.h) - self.by) / self.sy + 0.5).astype(np.int64)
        inside = ((v >= 0) & (v < H))[:, None] & ((u >= 0) & (u < W))[None, :]
        return np.clip(v, 0, H - 1), np.clip(u, 0, W - 1), inside

    def sample(self, image: np.ndarray) -> np.ndarray:
        """image (H,W,...)'s nearest pixel at every grid pixel (h,w,...), clipped into it; the image itself
        (no copy) when the grid is its own pixels."""
        if (self.sx, self.sy, self.bx, self.by, self.h, self.w) == (1, 1, 0, 0, *image.shape[:2]):
            return image
        rows, cols, _ = self.frame_pixels(image.shape[:2])
        return image[rows][:, cols]

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K of the grid: fx' = sx fx, cx' = sx cx + bx (same for y)."""
        return geometry.affine_intrinsics(K, self.sx, self.sy, self.bx, self.by)


def whole_frame(window: Window, frame_shape: tuple[int, int]) -> Window:
    """The whole frame at window's scale (pixel centres as the first pass's): the grid a zoom pass's
    poses are judged on (coverage, visible share, colour, outline). A pose of the window's blob that
    reaches out of the window is judged on what the frame shows there, not on the few of its points
    that fall inside it (a registered sliver's pose 56 mm behind the sugar box showed 52 of its 898
    camera-facing points in the window, and passed as half in view)."""
    H, W = frame_shape
    sx, sy = window.sx, window.sy
    return Window(sx, sy, sx / 2 - 0.5, sy / 2 - 0.5, max(1, int(round(H * sy))), max(1, int(round(W * sx))),
                  window.zoom)


def object_side(mask: np.ndarray) -> int:
    """Longest side (px) of the bounding box of a boolean mask (0 when empty)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return 0
    return int(max(xs.max() - xs.min(), ys.max() - ys.min()) + 1)


GRID_MULTIPLE = 32  # the network's five stride-2 stages
GRID_MARGIN = 2.0  # zoom grid side over zoom.object_px: the magnified object and as much context again
# when the zoom pass runs (EstimatorConfig.zoom): "auto" only for a first-pass pose that is not ok
MODES = ("auto", "always", "off")
SEARCH_SCALES = (0.25, 1.0)  # first-pass grid over the bundle's: below a quarter the object is a few pixels


def search_spec(spec: InputSpec, scale: float) -> InputSpec:
    """The first pass's grid at scale x the bundle's resize grid, padded to multiples of 32: a
    cheaper first pass that only has to find the object, for networks of any grid (the zoom pass
    then looks at it at the bundle's scale, zoom_window with scale)."""
    lo, hi = SEARCH_SCALES
    if not lo <= scale <= hi:
        raise ValueError(f"search scale must be in [{lo:g}, {hi:g}], got {scale}")
    if scale == 1:
        return spec
    rw = max(GRID_MULTIPLE, int(round(spec.resize_width * scale)))
    rh = max(GRID_MULTIPLE, int(round(spec.resize_height * scale)))
    up = lambda n: -(-n // GRID_MULTIPLE) * GRID_MULTIPLE  # noqa: E731
    return replace(spec, resize_width=rw, resize_height=rh, width=up(rw), height=up(rh))


def grid_side(zoom: ZoomSpec, spec: InputSpec) -> int:
    """Side (px) of the square zoom grid of a network that takes any grid: GRID_MARGIN x object_px,
    up to a multiple of 32, never more than the first pass's grid."""
    side = int(np.ceil(GRID_MARGIN * zoom.object_px / GRID_MULTIPLE)) * GRID_MULTIPLE
    most = min(spec.resize_height, spec.resize_width) // GRID_MULTIPLE * GRID_MULTIPLE
    return max(GRID_MULTIPLE, min(side, most))


def zoom_window(mask: np.ndarray, frame_shape: tuple[int, int], spec: InputSpec, zoom: ZoomSpec,
                min_zoom: float = 1.1, grid: int | None = None, scale: float = 1.0) -> Window | None:
    """The magnified window around the object of a first-pass mask, or None when no zoom is worth it.

    mask: (resize_height, resize_width) bool, the first pass's segmentation on spec's grid, which is
    scale x the bundle's resize grid (search_spec; 1: the bundle's own).
    z = min(zoom.object_px / side, zoom.max_zoom), side measured on the bundle's grid; None when the
    mask is empty, or z < min_zoom after a first pass at the bundle's scale (after a smaller search
    pass the window is always looked at, below x1 for objects larger than object_px).
    The window is centred on the mask's bounding box and covers the same grid as the first pass,
    or a grid x grid square (grid_side) for networks that take any grid.
    """
    side = object_side(mask) / scale
    if side == 0:
        return None
    z = min(zoom.object_px / side, zoom.max_zoom)
    if z < min_zoom and scale == 1:
        return None
    H, W = frame_shape
    s0x, s0y = spec.resize_width / W, spec.resize_height / H
    h, w = (grid, grid) if grid else (spec.resize_height, spec.resize_width)
    ys, xs = np.nonzero(mask)
    # box centre on the first grid -> frame coordinates (pixel centres at integers)
    gx, gy = (xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0
    cx, cy = (gx + 0.5) / s0x - 0.5, (gy + 0.5) / s0y - 0.5
    sx, sy = z * s0x / scale, z * s0y / scale
    return Window(sx, sy, (w - 1) / 2.0 - sx * cx, (h - 1) / 2.0 - sy * cy, h, w, float(z))


def window_geometry(depth_m: np.ndarray, K: np.ndarray, window: Window, channels: str) -> np.ndarray:
    """The depth channels (window.h, window.w, G) of input kind `channels` on the window's grid:
    geometry.depth_channels of the nearest frame depth of each grid pixel (Window.frame_pixels,
    0 outside the frame, as the estimator samples the zoomed depth) with the grid's K
    (Window.intrinsics)."""
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {depth_m.shape}")
    rows, cols, inside = window.frame_pixels(depth_m.shape)
    d = np.where(inside, depth_m[rows][:, cols], np.float32(0))
    return geometry.depth_channels(d, window.intrinsics(K), channels)


def preprocess_window(image: np.ndarray, spec: InputSpec, window: Window, order: str = "RGB",
                      depth_m: np.ndarray | None = None, K: np.ndarray | None = None) -> np.ndarray:
    """Frame -> network input tensor of the window (1,C,spec.height,spec.width) float32.

    Bilinear resampling of the frame onto the window's grid; grid pixels outside
    the frame get the mean colour, i.e. 0 after normalisation, like the padding.
    "rgbn" and "rgbns" bundles (depth_m (H,W) metres and K required then, ignored otherwise):
    channels 3.. are window_geometry, 0 outside the frame.
    """
    image = in_spec_order(image, spec, order)
    depth_in = window_geometry(depth_m, K, window, spec.channels) if depth_for_input(spec, image, depth_m, K) else None
    mean = tuple(float(m) * 255.0 for m in spec.mean)
    img = cv2.warpAffine(image.astype(np.float32), window.affine, (window.w, window.h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=mean)
    full = (window.h, window.w) == (spec.resize_height, spec.resize_width)
    return to_tensor(img, spec, depth_in, shape=None if full else (window.h, window.w))
