"""Tiny synthetic work folders for the export tests (no renderer needed).

The 'object' is a flat square patch (6 cm) with a colour gradient in its
model frame, facing the camera at a random in-plane rotation and distance in
front of a noisy background: its depth, mask and pose are exact, so the
radius targets are exact too.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

H, W = 48, 64
HALF = 0.03


def synthetic_frames(n: int, seed: int = 0, blue: float = 230.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    out = {k: [] for k in ("rgb", "depth", "mask", "R", "t", "K")}
    for _ in range(n):
        th = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        z = rng.uniform(0.45, 0.6)
        t = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), z])
        P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, np.full(u.shape, z)], -1)
        m = (P - t) @ R  # model coordinates, R^T (P - t)
        mask = (np.abs(m[..., 0]) < HALF) & (np.abs(m[..., 1]) < HALF)
        rgb = rng.integers(0, 255, (H, W, 3)).astype(np.float64) * 0.5
        grad = np.stack([(m[..., 0] / HALF + 1) * 120, (m[..., 1] / HALF + 1) * 120, np.full(u.shape, blue)], -1)
        rgb[mask] = grad[mask]
        depth = np.where(mask, z, 1.0)
        out["rgb"].append(rgb.astype(np.uint8))
        out["depth"].append(np.round(depth / 1e-4).astype(np.uint16))
        out["mask"].append(mask.astype(np.uint8))
        out["R"].append(R)
        out["t"].append(t)
        out["K"].append(K)
    return {k: np.stack(v) for k, v in out.items()}


def make_work(work: Path, n: int = 24, seed: int = 0, name: str = "square", obj_id: int = 7,
              blue: float = 230.0) -> Path:
    """object.json + model_points.npy + cache/ for the square patch (blue: its gradient's blue, which
    tells two such objects apart)."""
    from edge.geometry import select_keypoints

    work.mkdir(parents=True, exist_ok=True)
    g = np.linspace(-HALF, HALF, 12)
    pts = np.array([[x, y, z] for x in g for y in g for z in (-0.005, 0.005)], np.float32)
    diameter = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    obj = {"name": name, "obj_id": obj_id, "mesh": "", "scale": 1.0, "diameter": diameter, "symmetric": False,
           "keypoints": select_keypoints(pts).tolist(), "radius_unit": "dm", "radius_scale": 0.1,
           "model_points": "model_points.npy"}
    (work / "object.json").write_text(json.dumps(obj))
    np.save(work / "model_points.npy", pts, allow_pickle=False)
    (work / "cache").mkdir(exist_ok=True)
    np.savez(work / "cache" / "shard_000000_0000.npz", **synthetic_frames(n, seed, blue))
    (work / "cache" / "cache_000000.json").write_text(json.dumps({"part": 0, "count": n, "width": W, "height": H, "ms_per_frame": 0.0}))
    return work


@pytest.fixture
def work_factory():
    """make_work, for tests that need their own work folder."""
    return make_work


@pytest.fixture
def work(tmp_path: Path) -> Path:
    return make_work(tmp_path / "work")


@pytest.fixture(scope="module")
def trained_work(tmp_path_factory) -> Path:
    """A work folder with a tiny shared network trained a few epochs, exported to ONNX at 64x64."""
    pytest.importorskip("torch", reason="torch (the train extra) is not installed")
    from export.onnx_export import export_all
    from export.train import TrainConfig, train_all

    w = make_work(tmp_path_factory.mktemp("trained") / "work", n=32)
    cfg = TrainConfig(epochs=4, batch=4, crop=32, lr=3e-3, val_fraction=0.125, lr_decay_epochs=[3])
    train_all(w, "shared", cfg, depth=18, width=0.125, progress=False)
    export_all(w, height=64, width=64)
    return w
