"""Depth-sensor models: OAK-D-like active stereo and Kinect-class structured light.

The stereo model (StereoNoise, apply_stereo_noise) works in the disparity domain.

A rectified stereo pair with baseline B and focal f (pixels) measures the
disparity d = f B / Z. The matcher's error is roughly constant in disparity,
so depth error grows as Z^2:  sigma_Z = Z^2 sigma_d / (f B).
Steps (all parameters in `StereoNoise`):
  1. d = f B / Z, f = focal_px * W / stereo_width (disparity at the colour resolution)
  2. d += N(0, subpixel_sigma_px^2), then quantise to 1/subpixel_levels px
  3. invalid (0) where d > max_disparity_px (too close) or d < min_disparity_px (too far)
  4. invalid where the second camera cannot see the point: occlusion shadows (a
     band beside each foreground edge, as wide as the disparity jump) and the
     image border strip, d pixels wide, that falls outside the second camera's view
  5. invalid, with probability edge_drop_prob, within edge_band_px of depth discontinuities
  6. random dropouts: single pixels (dropout_prob) and elliptic blobs (Poisson blob_rate)
  7. Z = f B / d, rounded to depth_step_m (OAK-D gives uint16 mm)
With the defaults at 640 px width: step of the 1/8 px quantisation 0.9 mm at
0.5 m, 3.8 mm at 1 m; nearest valid depth 0.348 m.

The structured-light model (StructuredLightNoise, apply_structured_light_noise),
Kinect v1 class: an IR projector beside the IR camera (baseline B, focal f).
  1. axial noise sigma_z = a + b (Z - 0.4)^2 (Nguyen, Izadi, Lovell 2012), as edge.sensors
  2. disparity quantised to 1/8 px, so the depth step grows as Z^2 / (8 f B)
     (2.9 mm at 1 m, 11.5 mm at 2 m with f = 580 px, B = 75 mm)
  3. invalid outside [min_range, max_range]
  4. projector shadows (the camera sees surface the projector does not light) and
     holes at depth discontinuities (the correlation window straddles two depths)
  5. holes where too little of the pattern comes back: dark surfaces (the rendered
     colour's luminance stands in for the IR albedo, falling off as 1/Z^2), grazing
     surfaces (the normal nearly perpendicular to the ray) and specular highlights
  6. random dropouts, rounded to whole mm as the sensor reports
Sensors by name (SENSOR_NOISE): "oak-d" the stereo model, "kinect" structured light.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Union

import cv2
import numpy as np

from edge.sensors import KINECT_AXIAL_A_M, KINECT_AXIAL_B_PER_M


@dataclass(frozen=True)
class StereoNoise:
    """Parameters of the stereo depth model (lengths in m, disparities in px at stereo_width)."""

    baseline_m: float = 0.075          # OAK-D stereo baseline
    focal_px: float = 441.25           # mono OV9282 at 640x400 (HFOV ~72 deg)
    stereo_width: int = 640            # width at which focal_px holds; scaled to the colour width
    subpixel_sigma_px: float = 0.08    # Gaussian matching noise
    subpixel_levels: int = 8           # OAK-D subpixel mode: 3 fractional bits -> 1/8 px
    max_disparity_px: float = 95.0     # search range: closer points are invalid
    min_disparity_px: float = 2.0      # farther than f B / 2 (16.5 m) invalid
    shadow: bool = True                # left-right check: points the other camera cannot see
    shadow_side: int = 1               # +1: second camera at +x (right), -1: at -x
    edge_band_px: int = 1              # half-width of the unreliable band at discontinuities
    edge_rel_jump: float = 0.03        # |dZ| / Z above this between neighbours = discontinuity
    edge_drop_prob: float = 0.5        # chance that a band pixel is invalid
    dropout_prob: float = 0.002        # isolated invalid pixels
    blob_rate: float = 1.0             # mean number of invalid blobs per frame (Poisson)
    blob_radius_px: tuple[float, float] = (2.0, 12.0)
    depth_step_m: float = 0.001        # output rounding (uint16 mm)

    def to_dict(self) -> dict:
        return asdict(self)

    def focal_at(self, width: int) -> float:
        """Stereo focal (px) at the given colour width."""
        return self.focal_px * width / self.stereo_width

    def sigma_z(self, z: np.ndarray | float, width: int = 640) -> np.ndarray | float:
        """Predicted depth std (m) of the Gaussian part: Z^2 sigma_d / (f B)."""
        return np.asarray(z) ** 2 * self.subpixel_sigma_px / (self.focal_at(width) * self.baseline_m)


NO_NOISE = StereoNoise(subpixel_sigma_px=0.0, subpixel_levels=0, max_disparity_px=np.inf,
                       min_disparity_px=0.0, shadow=False, edge_drop_prob=0.0, dropout_prob=0.0,
                       blob_rate=0.0, depth_step_m=0.0)


def disparity(depth: np.ndarray, f_px: float, baseline_m: float) -> np.ndarray:
    """d = f B / Z (px); 0 where Z <= 0."""
    z = np.asarray(depth, dtype=np.float64)
    d = np.zeros_like(z)
    ok = z > 0
    d[ok] = f_px * baseline_m / z[ok]
    return d


def occlusion_shadow(disp: np.ndarray, side: int = 1) -> np.ndarray:
    """(H,W) bool: pixels the second camera cannot see.

    With the second camera at +x, pixel u is seen there at x = u - d(u); it is
    hidden when some pixel u' > u lands at or left of it: x(u) > min_{u'>u} x(u'),
    and outside that camera's image when x < -0.5 (the left border strip).
    """
    d = np.asarray(disp, dtype=np.float64)
    if side < 0:
        return occlusion_shadow(d[:, ::-1], 1)[:, ::-1]
    u = np.arange(d.shape[1], dtype=np.float64)[None, :]
    x = u - d
    rev = x[:, ::-1]
    runmin = np.minimum.accumulate(rev, axis=1)[:, ::-1]  # min over u' >= u
    after = np.full_like(x, np.inf)
    after[:, :-1] = runmin[:, 1:]                          # min over u' > u
    return ((x > after + 1e-6) | (x < -0.5)) & (d > 0)


def discontinuities(depth: np.ndarray, rel_jump: float) -> np.ndarray:
    """(H,W) bool: pixels with a 4-neighbour whose depth differs by more than rel_jump * Z (or is empty)."""
    z = np.asarray(depth, dtype=np.float64)
    edge = np.zeros(z.shape, bool)
    for a, b, sa, sb in ((z[:, 1:], z[:, :-1], (slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                         (z[1:, :], z[:-1, :], (slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        jump = np.abs(a - b) > rel_jump * np.maximum(a, b)
        jump &= (a > 0) | (b > 0)
        edge[sa] |= jump
        edge[sb] |= jump
    return edge & (z > 0)


def edge_holes(z: np.ndarray, rng: np.random.Generator, rel_jump: float, band_px: int, prob: float) -> np.ndarray:
    """(H,W) bool: pixels lost at depth discontinuities, each with probability prob within
    band_px of one (the matching window straddles two depths)."""
    band = discontinuities(z, rel_jump)
    if band_px > 1:
        k = 2 * (band_px - 1) + 1
        band = cv2.dilate(band.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    return band & (rng.random(z.shape) < prob)


def apply_stereo_noise(depth: np.ndarray, rng: np.random.Generator, params: StereoNoise = StereoNoise(),
                       fx: float | None = None) -> np.ndarray:
    """Noise-free depth (H,W) float32 m -> OAK-D-like depth (H,W) float32 m, 0 = invalid.

    fx: colour focal (px) for the occlusion-shadow geometry (default: the stereo focal).
    """
    z = np.asarray(depth, dtype=np.float64)
    h, w = z.shape
    f = params.focal_at(w)
    B = params.baseline_m
    d = disparity(z, f, B)
    valid = d > 0
    noisy = d + rng.normal(0.0, 1.0, size=d.shape) * params.subpixel_sigma_px if params.subpixel_sigma_px > 0 else d
    if params.subpixel_levels > 0:
        noisy = np.round(noisy * params.subpixel_levels) / params.subpixel_levels
    valid &= (noisy <= params.max_disparity_px) & (noisy >= params.min_disparity_px) & (noisy > 0)
    if params.shadow:
        valid &= ~occlusion_shadow(disparity(z, f if fx is None else fx, B), params.shadow_side)
    if params.edge_drop_prob > 0:
        valid &= ~edge_holes(z, rng, params.edge_rel_jump, params.edge_band_px, params.edge_drop_prob)
    if params.dropout_prob > 0:
        valid &= rng.random(z.shape) >= params.dropout_prob
    if params.blob_rate > 0:
        n = rng.poisson(params.blob_rate)
        if n:
            blobs = np.zeros((h, w), np.uint8)
            for _ in range(n):
                c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                ax = tuple(int(round(a)) for a in rng.uniform(*params.blob_radius_px, size=2))
                cv2.ellipse(blobs, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            valid &= blobs == 0
    out = np.zeros_like(z)
    out[valid] = f * B / noisy[valid]
    if params.depth_step_m > 0:
        out = np.round(out / params.depth_step_m) * params.depth_step_m
    return out.astype(np.float32)


def to_uint16_mm(depth_m: np.ndarray, depth_scale: float = 1.0) -> np.ndarray:
    """Depth (m) -> uint16 raw with raw * depth_scale = mm (BOP); clipped to 65535, 0 stays 0."""
    raw = np.round(np.asarray(depth_m, dtype=np.float64) * 1000.0 / depth_scale)
    return np.clip(raw, 0, 65535).astype(np.uint16)


@dataclass(frozen=True)
class StructuredLightNoise:
    """Parameters of the structured-light model (lengths in m, disparities in px at camera_width)."""

    baseline_m: float = 0.075          # projector to IR camera
    focal_px: float = 580.0            # IR camera at 640x480
    camera_width: int = 640
    subpixel_levels: int = 8           # disparity reported in 1/8 px
    axial_a_m: float = KINECT_AXIAL_A_M  # sigma_z = a + b (Z - 0.4)^2, the edge's kinect model
    axial_b_per_m: float = KINECT_AXIAL_B_PER_M
    min_range_m: float = 0.4
    max_range_m: float = 4.0
    shadow: bool = True
    shadow_side: int = 1               # +1: projector at +x of the camera
    edge_band_px: int = 2
    edge_rel_jump: float = 0.03
    edge_drop_prob: float = 0.6
    dark_luminance: float = 0.06       # linear luminance x (1 m / Z)^2 below this: no return
    grazing_cos: float = 0.2           # |n . ray| below this: the pattern is smeared away
    specular_luminance: float = 0.97   # saturated highlights wash the pattern out
    hole_prob: float = 0.9             # chance that a dark / grazing / specular pixel is a hole
    dropout_prob: float = 0.002
    depth_step_m: float = 0.001

    def to_dict(self) -> dict:
        return asdict(self)

    def focal_at(self, width: int) -> float:
        return self.focal_px * width / self.camera_width

    def sigma_z(self, z: np.ndarray | float, width: int = 640) -> np.ndarray | float:
        """Axial depth std (m) at depth z (m)."""
        return self.axial_a_m + self.axial_b_per_m * (np.asarray(z) - 0.4) ** 2


SensorNoise = Union[StereoNoise, StructuredLightNoise]
SENSOR_NOISE: dict[str, SensorNoise] = {"oak-d": StereoNoise(), "kinect": StructuredLightNoise()}


def sensor_noise(name: str) -> SensorNoise:
    """The depth model of a sensor by name (oak-d, kinect); ValueError naming the choices."""
    if name not in SENSOR_NOISE:
        raise ValueError(f"sensor must be one of {', '.join(SENSOR_NOISE)}, got {name!r}")
    return SENSOR_NOISE[name]


def _linear_luminance(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 sRGB -> (H,W) linear luminance in [0, 1] (Rec. 709 weights)."""
    from .camera import srgb_to_linear

    return srgb_to_linear(np.asarray(rgb, np.float32) / 255.0) @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def apply_structured_light_noise(depth: np.ndarray, rng: np.random.Generator,
                                 params: StructuredLightNoise = StructuredLightNoise(), fx: float | None = None,
                                 rgb: np.ndarray | None = None, K: np.ndarray | None = None) -> np.ndarray:
    """Noise-free depth (H,W) float32 m -> Kinect-class depth (H,W) float32 m, 0 = invalid.

    fx: colour focal (px) for the shadow geometry (default the IR focal). rgb (H,W,3) uint8,
    the rendered colour: dark and specular holes (skipped without it). K (3,3): grazing
    holes from the clean depth's normals (skipped without it).
    """
    from edge.geometry import depth_normals

    z = np.asarray(depth, dtype=np.float64)
    h, w = z.shape
    f = params.focal_at(w)
    B = params.baseline_m
    valid = (z >= params.min_range_m) & (z <= params.max_range_m)
    noisy_z = z + rng.normal(0.0, 1.0, size=z.shape) * params.sigma_z(z)
    d = disparity(np.where(valid, noisy_z, 0), f, B)
    if params.subpixel_levels > 0:
        d = np.round(d * params.subpixel_levels) / params.subpixel_levels
    valid &= d > 0
    if params.shadow:
        valid &= ~occlusion_shadow(disparity(z, f if fx is None else fx, B), params.shadow_side)
    if params.edge_drop_prob > 0:
        valid &= ~edge_holes(z, rng, params.edge_rel_jump, params.edge_band_px, params.edge_drop_prob)
    weak = np.zeros(z.shape, bool)
    if rgb is not None:
        lum = _linear_luminance(rgb)
        weak |= (lum / np.maximum(z, 1e-3) ** 2 < params.dark_luminance) | (lum > params.specular_luminance)
    if K is not None:
        n = depth_normals(z.astype(np.float32), K, max_jump=0.5)  # grazing surfaces jump from pixel to pixel
        ray = np.stack(np.meshgrid((np.arange(w) - K[0, 2]) / K[0, 0], (np.arange(h) - K[1, 2]) / K[1, 1]), -1)
        ray = np.concatenate([ray, np.ones((h, w, 1))], -1)
        cos = np.abs((n * ray).sum(-1)) / np.linalg.norm(ray, axis=-1)
        weak |= (np.abs(n).sum(-1) > 0) & (cos < params.grazing_cos)
    valid &= ~(weak & (rng.random(z.shape) < params.hole_prob))
    if params.dropout_prob > 0:
        valid &= rng.random(z.shape) >= params.dropout_prob
    out = np.zeros_like(z)
    out[valid] = f * B / d[valid]
    if params.depth_step_m > 0:
        out = np.round(out / params.depth_step_m) * params.depth_step_m
    return out.astype(np.float32)


def apply_sensor_noise(depth: np.ndarray, rng: np.random.Generator, params: SensorNoise, fx: float | None = None,
                       rgb: np.ndarray | None = None, K: np.ndarray | None = None) -> np.ndarray:
    """Noise-free depth -> the named model's depth (dispatch on the parameter type)."""
    if isinstance(params, StructuredLightNoise):
        return apply_structured_light_noise(depth, rng, params, fx=fx, rgb=rgb, K=K)
    return apply_stereo_noise(depth, rng, params, fx=fx)
