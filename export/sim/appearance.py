"""Procedural appearance: textures for backgrounds and distractors, lights, camera photometrics.

No image sets are downloaded; every texture is drawn from a seeded generator.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import linear_to_srgb, srgb_to_linear
from .render import Light

PATTERNS = ("noise", "checker", "stripes", "gradient", "blobs", "wood", "grid", "flat")


def _palette(rng: np.random.Generator, k: int) -> np.ndarray:
    """k random colours (k,3) float in [0,255], mixing saturated and greyish tones."""
    hsv = np.stack([rng.uniform(0, 180, k), rng.uniform(0, 255, k) * rng.uniform(0.2, 1.0),
                    rng.uniform(40, 255, k)], 1).astype(np.float32)
    return cv2.cvtColor(hsv[None].astype(np.uint8), cv2.COLOR_HSV2RGB)[0].astype(np.float32)


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise in [0,1], (size,size)."""
    out = np.zeros((size, size), np.float32)
    amp, tot = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 1) + 1
        g = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
        tot += amp
        amp *= 0.5
    out /= tot
    return np.clip((out - out.min()) / max(float(np.ptp(out)), 1e-6), 0, 1)


def procedural_texture(rng: np.random.Generator, size: int = 256, pattern: str | None = None) -> np.ndarray:
    """A random texture (size,size,3) uint8 RGB: noise, checker, stripes, gradient, blobs, wood, grid or flat."""
    pattern = pattern or PATTERNS[int(rng.integers(len(PATTERNS)))]
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if pattern == "noise":
        t = _value_noise(rng, size, int(rng.integers(2, 6)))
    elif pattern == "checker":
        n = int(rng.integers(2, 16))
        t = ((np.floor(xx * n) + np.floor(yy * n)) % 2).astype(np.float32)
    elif pattern == "stripes":
        a = rng.uniform(0, np.pi)
        t = (np.sin((np.cos(a) * xx + np.sin(a) * yy) * 2 * np.pi * rng.uniform(2, 20)) > 0).astype(np.float32)
    elif pattern == "gradient":
        a = rng.uniform(0, 2 * np.pi)
        t = np.cos(a) * xx + np.sin(a) * yy
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-6)
    elif pattern == "blobs":
        t = np.zeros((size, size), np.float32)
        for _ in range(int(rng.integers(5, 40))):
            c = (int(rng.integers(0, size)), int(rng.integers(0, size)))
            cv2.circle(t, c, int(rng.integers(2, size // 6)), float(rng.random()), -1)
    elif pattern == "wood":
        n = _value_noise(rng, size, 3)
        r = np.hypot(xx - rng.uniform(-1, 2), yy - rng.uniform(-1, 2))
        t = 0.5 + 0.5 * np.sin((r * rng.uniform(10, 40) + 4 * n) * 2 * np.pi * 0.25)
    elif pattern == "grid":
        n = int(rng.integers(4, 20))
        lw = rng.uniform(0.04, 0.2)
        t = (((xx * n) % 1 < lw) | ((yy * n) % 1 < lw)).astype(np.float32)
    else:
        t = np.zeros((size, size), np.float32)
    pal = _palette(rng, 2)
    img = pal[0] * (1 - t[..., None]) + pal[1] * t[..., None]
    img += rng.normal(0, rng.uniform(0, 6), img.shape).astype(np.float32)  # grain
    return np.clip(img, 0, 255).astype(np.uint8)


def texture_pool(rng: np.random.Generator, n: int, size: int = 256) -> list[np.ndarray]:
    return [procedural_texture(rng, size) for _ in range(n)]


def random_light(rng: np.random.Generator, up=(0.0, 0.0, 1.0)) -> Light:
    """Light from a random direction of the hemisphere about `up` with random colour and Phong terms."""
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    up = np.asarray(up, float)
    if v @ up < 0:
        v -= 2 * (v @ up) * up
    tint = rng.uniform(0.8, 1.0, 3)
    tint /= tint.max()
    return Light(direction=tuple(float(x) for x in v), color=tuple(float(x) for x in tint),
                 distance=2.0, ambient=float(rng.uniform(0.3, 0.7)), diffuse=float(rng.uniform(0.3, 0.8)),
                 specular=float(rng.uniform(0.0, 0.4)), shadow=False)


def photometric(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0,
                sensor_noise: bool = True) -> np.ndarray:
    """Camera-like variation: gain, offset, gamma, white balance, slight blur, sensor noise.

    strength scales every term (0 = identity). (H,W,3) uint8 -> (H,W,3) uint8.
    The recorded sim_inputs scenes are made with this one (their bytes are fixed);
    training frames go through camera_effects, which follows the physical order.
    """
    if strength <= 0:
        return rgb
    s = strength
    gamma = np.exp(rng.uniform(-0.25, 0.25) * s)
    lut = ((np.arange(256, dtype=np.float32) / 255.0) ** np.float32(gamma))  # gamma via a table
    wb = (1.0 + rng.uniform(-0.08, 0.08, 3) * s) * (1.0 + rng.uniform(-0.25, 0.2) * s)
    img = lut[rgb] * wb.astype(np.float32) + np.float32(rng.uniform(-0.05, 0.05) * s)
    if rng.random() < 0.3 * s:
        k = float(rng.uniform(0.3, 1.0))
        img = cv2.GaussianBlur(img, (0, 0), k)
    sigma = np.float32(rng.uniform(0.002, 0.015) * s)
    if sensor_noise:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * sigma
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


_SRGB_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)
_TONE_LEVELS = 4096


def camera_effects(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A camera's image formation, in physical order, on a rendered frame (H,W,3) uint8 RGB -> uint8 RGB.

    The render is taken as scene radiance (sRGB-encoded); then, with every range scaled by strength
    (0 = identity):
      1. exposure      linear radiance x 2^EV, EV in [-1.0, 0.7]
      2. white balance per-channel gains of an imperfectly corrected illuminant (+-10%)
      3. optics        Gaussian blur (defocus, sigma 0.3-1.2 px) in 40% of frames, a short
                       motion-blur line (3-7 px, any direction) in 15%
      4. sensor        photo-electrons e = x full_well (full well 1500-12000 e-): shot noise
                       N(e, e), read noise N(0, 2-8 e-), clipped at the full well (saturation)
      5. ISP           back to sRGB with a tone-curve gamma 0.85-1.15, 8-bit quantisation
      6. compression   JPEG at quality 60-95 in half of the frames (MJPEG / encoded streams)
    """
    if strength <= 0:
        return rgb
    s = float(strength)
    x = _SRGB_TO_LINEAR[np.asarray(rgb, np.uint8)]  # a table: the input has 256 levels
    x *= np.float32(2.0 ** (rng.uniform(-1.0, 0.7) * s))
    x *= (1.0 + rng.uniform(-0.1, 0.1, 3) * s).astype(np.float32)
    if rng.random() < 0.4 * s:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.2)))
    if rng.random() < 0.15 * s:
        n = int(rng.integers(3, 8))
        k = np.zeros((n, n), np.float32)
        a = rng.uniform(0, np.pi)
        c = (n - 1) / 2
        cv2.line(k, (int(round(c - c * np.cos(a))), int(round(c - c * np.sin(a)))),
                 (int(round(c + c * np.cos(a))), int(round(c + c * np.sin(a)))), 1.0, 1)
        x = cv2.filter2D(x, -1, k / k.sum())
    full_well = float(np.exp(rng.uniform(np.log(1500.0), np.log(12000.0))))
    e = np.clip(x, 0.0, None, out=x)
    e *= np.float32(full_well)
    read = float(rng.uniform(2.0, 8.0))
    noise = rng.standard_normal(e.shape, dtype=np.float32)
    noise *= np.sqrt(e + np.float32(read * read))
    e += noise * np.float32(s)
    # back to 8-bit sRGB with the tone curve: a table over 4096 linear levels (finer than the output's)
    gamma = float(np.exp(rng.uniform(np.log(0.85), np.log(1.15)) * s))
    levels = np.clip(e * np.float32((_TONE_LEVELS - 1) / full_well), 0, _TONE_LEVELS - 1).astype(np.int32)
    curve = np.clip(linear_to_srgb(np.linspace(0.0, 1.0, _TONE_LEVELS, dtype=np.float32)) ** gamma * 255.0 + 0.5,
                    0, 255).astype(np.uint8)
    out = curve[levels]
    if rng.random() < 0.5 * s:
        q = int(rng.integers(60, 96))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out
