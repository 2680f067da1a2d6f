"""Synthetic scenes and tiny bundles: ray-cast RGB-D frames of boxes, and REAL
ONNX bundles whose maps are baked from such a frame (tests; demo fallback).

A tiny bundle is a genuine ONNX graph (onnx.helper) with input "image" and
outputs "seg" and "radius". Its maps are constant initialisers baked from a
ray-cast of one known scene (seg = 1 on the object, radius = distance from
each output pixel's surface point to each keypoint), combined with the image
(times zero) so the graph depends on its input. Run through onnxruntime and
the estimator, it must give back the known pose: real accuracy, no mocks.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.bundle import MANIFEST, file_sha256, write_manifest

FRAME_W, FRAME_H = 640, 480
K_DEFAULT = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
EXTENT = np.array([0.08, 0.06, 0.05])  # box size, metres
BACKGROUND_Z = 0.9


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz Ry Rx, angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


R_DEFAULT = rotation(0.5, -0.6, 0.3)
T_DEFAULT = np.array([0.02, -0.01, 0.5])


@dataclass
class Box:
    extent: np.ndarray
    R: np.ndarray
    t: np.ndarray
    obj_id: int = 1


def box_points(extent: np.ndarray = EXTENT, n_side: int = 14) -> np.ndarray:
    """Points on the surface of a box centred at the origin (M,3) float32."""
    g = np.linspace(-0.5, 0.5, n_side)
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    faces = []
    for axis in range(3):
        for s in (-0.5, 0.5):
            p = np.zeros((len(a), 3))
            p[:, axis] = s
            o = [i for i in range(3) if i != axis]
            p[:, o[0]], p[:, o[1]] = a, b
            faces.append(p)
    return (np.unique(np.concatenate(faces), axis=0) * extent).astype(np.float32)


def raycast(boxes: list[Box], K: np.ndarray, u: np.ndarray, v: np.ndarray, background_z: float = BACKGROUND_Z):
    """Ray-cast pixel positions (u, v) (any shape, may be fractional).

    Returns depth (z in metres, background plane where no box), the index of
    the box hit (-1 = background) and the camera-frame hit points (...,3).
    """
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=np.float64)], -1)
    best = np.full(u.shape, background_z, np.float64)  # ray parameter == z since d_z = 1
    hit = np.full(u.shape, -1, np.int64)
    for i, bx in enumerate(boxes):
        o = -bx.R.T @ bx.t  # camera centre in the model frame
        dm = d @ bx.R  # R^T d
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-bx.extent / 2 - o) / dm
            t2 = (bx.extent / 2 - o) / dm
        tmin = np.nanmax(np.minimum(t1, t2), -1)
        tmax = np.nanmin(np.maximum(t1, t2), -1)
        ok = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best[ok] = tmin[ok]
        hit[ok] = i
    return best, hit, d * best[..., None]


def render(boxes: list[Box], K: np.ndarray = K_DEFAULT, size=(FRAME_W, FRAME_H), seed: int = 0):
    """RGB (H,W,3) uint8, depth uint16 mm (H,W), visible masks list[(H,W) bool]."""
    W, H = size
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z, hit, _ = raycast(boxes, K, u, v)
    rng = np.random.default_rng(seed)
    rgb = rng.integers(60, 120, (H, W, 3)).astype(np.uint8)
    for i in range(len(boxes)):
        rgb[hit == i] = (200, 40 + 60 * i, 30)
    depth = np.round(z * 1000).astype(np.uint16)
    return rgb, depth, [hit == i for i in range(len(boxes))]


def keypoints_of(extent: np.ndarray = EXTENT) -> np.ndarray:
    """The bundle keypoints of a box (edge.geometry.select_keypoints of its surface points)."""
    from edge.geometry import select_keypoints

    return select_keypoints(box_points(extent))


def baked_maps(boxes: list[Box], which: int, K: np.ndarray, keypoints: np.ndarray,
               resize=(160, 120), size=(FRAME_W, FRAME_H), radius_scale: float = 0.1, kp_pose=None,
               decoys: dict | None = None, seg_keep=None):
    """seg (h,w) in {0,1} and radius (3,h,w) in radius units on the output grid.

    kp_pose: (R, t) placing the keypoints (default: the box's own pose); another
    pose gives radius maps of a biased network, for ICP tests.
    decoys: {box index: (R, t) or None}, more boxes the seg map also covers (a network's
    false blobs); their radii are the distances to the keypoints placed at (R, t), or
    garbage (uniform 0..0.3 m, fixed seed) for None.
    seg_keep: (h,w) bool on the output grid, the seg map outside it is 0 (a network missing part of the object).
    """
    (w, h), (W, H) = resize, size
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    u = (uu + 0.5) * W / w - 0.5
    v = (vv + 0.5) * H / h - 0.5
    _, hit, pts = raycast(boxes, K, u, v)
    bx = boxes[which]
    R, t = kp_pose if kp_pose is not None else (bx.R, bx.t)
    kp_cam = keypoints @ np.asarray(R).T + np.asarray(t)
    seg = (hit == which).astype(np.float32)
    radius = np.stack([np.linalg.norm(pts - kp, axis=-1) for kp in kp_cam]) / radius_scale
    rng = np.random.default_rng(7)
    for i, pose in (decoys or {}).items():
        on = hit == i
        seg[on] = 1.0
        if pose is None:
            radius[:, on] = rng.uniform(0.0, 0.3, (len(kp_cam), int(on.sum()))) / radius_scale
        else:
            kp_d = keypoints @ np.asarray(pose[0]).T + np.asarray(pose[1])
            radius[:, on] = np.stack([np.linalg.norm(pts[on] - kp, axis=-1) for kp in kp_d]) / radius_scale
    if seg_keep is not None:
        seg[~seg_keep] = 0.0
    return seg, radius.astype(np.float32)


def onnx_constant_net(path: Path, seg: np.ndarray, radius: np.ndarray, in_hw=(128, 160)) -> Path:
    """An ONNX graph image -> (seg, radius) returning the baked maps (+ 0 * mean(image)).

    seg (h,w), or (S,h,w) for S seg channels (a multi-object network); radius (k,h,w)."""
    from onnx import helper, numpy_helper

    H, W = in_hw
    k = radius.shape[0]
    seg = seg[None] if seg.ndim == 2 else seg
    seg_p = np.zeros((1, seg.shape[0], H, W), np.float32)
    seg_p[0, :, :seg.shape[1], :seg.shape[2]] = seg
    rad_p = np.zeros((1, k, H, W), np.float32)
    rad_p[0, :, :radius.shape[1], :radius.shape[2]] = radius
    inits = [numpy_helper.from_array(seg_p, "seg_map"), numpy_helper.from_array(rad_p, "radius_map"),
             numpy_helper.from_array(np.zeros((), np.float32), "zero")]
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["m0"]),
             helper.make_node("Add", ["seg_map", "m0"], ["seg"]),
             helper.make_node("Add", ["radius_map", "m0"], ["radius"])]
    return _save_net(nodes, inits, "tiny", 3, H, W, k, path, seg_channels=seg_p.shape[1])


def make_multi_bundle(out: Path, objects: list[tuple[Box, str, dict | None]], boxes: list[Box],
                      K: np.ndarray = K_DEFAULT) -> Path:
    """A verified tiny schema-2 bundle: one network with a seg channel and 3 radius channels per
    object. objects: (the box whose pose the object's radii follow, name, decoys of baked_maps);
    every object is a box of EXTENT with its own obj_id (1, 2, ...); boxes: the scene."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts = box_points(EXTENT)
    kps = keypoints_of(EXTENT)
    np.save(out / "model_points.npy", pts)
    segs, radii = [], []
    for bx, _, decoys in objects:
        seg, radius = baked_maps(boxes, next(i for i, b in enumerate(boxes) if b is bx), K, kps, decoys=decoys)
        segs.append(seg)
        radii.append(radius)
    f = onnx_constant_net(out / "net.onnx", np.stack(segs), np.concatenate(radii))
    m = tiny_manifest("multi", 1, float(np.linalg.norm(EXTENT)), kps, [], out, len(pts))
    mp = m.pop("model_points")
    obj, kp = m.pop("object"), m.pop("keypoints")
    m["schema_version"] = 2
    m["objects"] = [dict(obj, name=name, obj_id=i + 1, keypoints=kp, model_points=mp)
                    for i, (_, name, _) in enumerate(objects)]
    m["networks"] = [{"file": f.name, "sha256": file_sha256(f), "precision": "fp32", "input_name": "image",
                      "outputs": {"seg": "seg", "radius": "radius"}}]
    write_manifest(out, m)
    return out


def edit_manifest(root: Path, fn) -> Path:
    """Bundle folder root with fn(manifest dict) applied to its manifest.json in place; returns root."""
    m = json.loads((Path(root) / MANIFEST).read_text())
    fn(m)
    write_manifest(root, m)
    return Path(root)


def tiny_manifest(name: str, obj_id: int, diameter: float, keypoints: np.ndarray, networks: list[dict],
                  out: Path, n_points: int, resize=(160, 120), note: str = "", symmetric: bool = True) -> dict:
    """The manifest of a test bundle in out (model_points.npy already there): dm radii, ImageNet
    normalisation, input = resize padded to multiples of 32. symmetric: as the test boxes are (a
    half-turn about any of a box's axes shows the same surface, so its right pose has no rival,
    EstimatorConfig.ok_unique)."""
    w, h = resize
    return {
        "schema_version": 1,
        "object": {"name": name, "obj_id": int(obj_id), "diameter": float(diameter), "symmetric": bool(symmetric),
                   "symmetries_discrete": [], "symmetries_continuous": []},
        "units": {"length": "m", "radius": "dm"}, "radius_scale": 0.1,
        "keypoints": np.asarray(keypoints, np.float64).tolist(),
        "input": {"width": -(-w // 32) * 32, "height": -(-h // 32) * 32, "resize": {"width": w, "height": h},
                  "pad": "bottom_right", "channel_order": "RGB",
                  "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
        "seg_threshold": 0.5,
        "networks": networks,
        "model_points": {"file": "model_points.npy", "sha256": file_sha256(out / "model_points.npy"),
                         "count": int(n_points)},
        "training": {"note": note}, "quantization": {},
    }


def _net_entry(f: Path, keypoints: list[int]) -> dict:
    return {"file": f.name, "sha256": file_sha256(f), "precision": "fp32", "keypoints": keypoints,
            "input_name": "image", "outputs": {"seg": "seg", "radius": "radius"}}


def make_bundle(out: Path, boxes: list[Box] | None = None, which: int = 0, K: np.ndarray = K_DEFAULT,
                shared: bool = True, obj_id: int | None = None, name: str = "box", kp_pose=None,
                decoys: dict | None = None, seg_keep=None, symmetric: bool = True) -> Path:
    """Write a verified tiny bundle for boxes[which] into out; returns out (decoys, seg_keep: see baked_maps).
    symmetric: see tiny_manifest."""
    boxes = boxes or [Box(EXTENT, R_DEFAULT, T_DEFAULT)]
    bx = boxes[which]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts = box_points(bx.extent)
    kps = keypoints_of(bx.extent)
    seg, radius = baked_maps(boxes, which, K, kps, kp_pose=kp_pose, decoys=decoys, seg_keep=seg_keep)
    nets = []
    groups = [[0, 1, 2]] if shared else [[0], [1], [2]]
    for i, g in enumerate(groups):
        nets.append(_net_entry(onnx_constant_net(out / f"kp{i}.onnx", seg, radius[g]), g))
    np.save(out / "model_points.npy", pts)
    manifest = tiny_manifest(name, bx.obj_id if obj_id is None else obj_id, float(np.linalg.norm(bx.extent)), kps,
                             nets, out, len(pts), note="test bundle: constant maps baked from a ray-cast",
                             symmetric=symmetric)
    write_manifest(out, manifest)
    return out


def bake_bundle_from_frame(out: Path, frame, gt_index: int, model_points: np.ndarray, diameter: float,
                           obj_id: int, name: str = "baked", mask: np.ndarray | None = None,
                           resize=(160, 120)) -> Path:
    """A tiny bundle whose maps are baked from a recorded frame's ground truth.

    seg = the visible mask on the output grid; radius = distance from each
    output pixel's back-projected depth point to the GT keypoints. It checks
    the recorded-data conventions (K, depth scale, GT units and frames) end
    to end; the estimate is only as good as the GT and the depth it reads.
    """
    from edge.geometry import backproject_image, select_keypoints
    from edge.infer import output_to_frame_pixels, scale_intrinsics

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    g = frame.gt[gt_index]
    mask = frame.mask_visib(gt_index) if mask is None else mask
    if mask is None:
        raise ValueError("frame has no mask_visib for this object")
    w, h = resize
    rows, cols = output_to_frame_pixels((h, w), mask.shape)
    depth = frame.depth_m()[rows][:, cols]
    seg = mask[rows][:, cols].astype(np.float32)
    Ks = scale_intrinsics(frame.K, (h, w), mask.shape)
    pts = backproject_image(depth, Ks)
    kps = select_keypoints(model_points)
    kp_cam = kps @ np.asarray(g.R).T + np.asarray(g.t)
    radius = np.stack([np.linalg.norm(pts - k, axis=-1) for k in kp_cam]) / 0.1
    f = onnx_constant_net(out / "kp0.onnx", seg, radius.astype(np.float32), in_hw=(-(-h // 32) * 32, -(-w // 32) * 32))
    np.save(out / "model_points.npy", np.asarray(model_points, np.float32))
    manifest = tiny_manifest(name, obj_id, diameter, kps, [_net_entry(f, [0, 1, 2])], out, len(model_points),
                             resize=(w, h), note=f"test bundle baked from scene {frame.scene_id} image {frame.im_id} GT",
                             symmetric=False)
    write_manifest(out, manifest)
    return out


# Radius-coded frames: the colour of each object pixel *is* its answer, and a tiny ONNX
# graph decodes it per pixel. Unlike the baked maps, this "network" follows the image, so it
# checks what moves the image on the grid (the zoom pass) with real onnxruntime runs.
RADIUS_CODE_MAX = 0.25  # metres coded by the colour value 255
RADIUS_CODE_MIN = 16  # colour value of radius 0; 0 is background


def radius_coded_frame(boxes: list[Box], which: int, K: np.ndarray, keypoints: np.ndarray,
                       size=(FRAME_W, FRAME_H)) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H,W,3) uint8 and depth uint16 mm of boxes; on boxes[which] channel k codes the distance
    r_k to keypoint k: c_k = 16 + 239 r_k / RADIUS_CODE_MAX; every other pixel is black."""
    W, H = size
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z, hit, pts = raycast(boxes, K, u, v)
    bx = boxes[which]
    kp_cam = keypoints @ bx.R.T + bx.t
    r = np.stack([np.linalg.norm(pts - k, axis=-1) for k in kp_cam], -1)
    code = RADIUS_CODE_MIN + (255 - RADIUS_CODE_MIN) * np.clip(r / RADIUS_CODE_MAX, 0, 1)
    rgb = np.zeros((H, W, 3), np.uint8)
    on = hit == which
    rgb[on] = np.round(code[on]).astype(np.uint8)
    return rgb, np.round(z * 1000).astype(np.uint16)


def onnx_radius_decoder_net(path: Path, mean, std, in_hw=(256, 320), radius_scale: float = 0.1) -> Path:
    """ONNX image -> (seg, radius) reading radius-coded frames back, pixel by pixel.

    c = image * std + mean (the colour in 0..1); seg = sigmoid(400 (c_0 - 8/255));
    radius_k = (255 c_k - 16) / 239 * RADIUS_CODE_MAX / radius_scale.
    """
    from onnx import helper, numpy_helper

    H, W = in_hw
    gain = 255.0 / (255 - RADIUS_CODE_MIN) * RADIUS_CODE_MAX / radius_scale
    inits = [numpy_helper.from_array(np.asarray(std, np.float32).reshape(1, 3, 1, 1), "std"),
             numpy_helper.from_array(np.asarray(mean, np.float32).reshape(1, 3, 1, 1), "mean"),
             numpy_helper.from_array(np.array([400.0, 0, 0], np.float32).reshape(1, 3, 1, 1), "w_seg"),
             numpy_helper.from_array(np.array([-400.0 * 8 / 255], np.float32), "b_seg"),
             numpy_helper.from_array((np.eye(3) * gain).astype(np.float32).reshape(3, 3, 1, 1), "w_rad"),
             numpy_helper.from_array(np.full(3, -RADIUS_CODE_MIN / 255.0 * gain, np.float32), "b_rad")]
    nodes = [helper.make_node("Mul", ["image", "std"], ["x1"]),
             helper.make_node("Add", ["x1", "mean"], ["c"]),
             helper.make_node("Conv", ["c", "w_seg", "b_seg"], ["logit"]),
             helper.make_node("Sigmoid", ["logit"], ["seg"]),
             helper.make_node("Conv", ["c", "w_rad", "b_rad"], ["radius"])]
    return _save_net(nodes, inits, "radius_decoder", 3, H, W, 3, path)


def make_decoder_bundle(out: Path, box: Box, zoom: dict | None = None, resize=(320, 240),
                        dynamic: bool = False) -> Path:
    """A verified bundle for box whose network decodes radius-coded frames (see radius_coded_frame);
    dynamic: its input height and width are symbolic (runs on any grid, as export.dynamic_grid's)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    w, h = resize
    f = onnx_radius_decoder_net(out / "decoder.onnx", [0.485, 0.456, 0.406], [0.229, 0.224, 0.225],
                                ("H", "W") if dynamic else (-(-h // 32) * 32, -(-w // 32) * 32))
    pts = box_points(box.extent)
    np.save(out / "model_points.npy", pts)
    manifest = tiny_manifest("box", box.obj_id, float(np.linalg.norm(box.extent)), keypoints_of(box.extent),
                             [_net_entry(f, [0, 1, 2])], out, len(pts), resize=resize,
                             note="test bundle: decodes radius-coded frames")
    if zoom is not None:
        manifest["zoom"] = zoom
    write_manifest(out, manifest)
    return out


# "rgbn" bundles: the network also takes the camera-frame surface normals of the depth
# (channels 3..5, edge.geometry.depth_normals). The baked maps are gated by the normals the
# edge feeds, so the graph answers only where it is given normals that face the camera.
NORMALS_GATE_GAIN = 10.0  # seg = baked seg * clip(-gain * n_z, 0, 1): 1 once n_z < -0.1


def onnx_normals_gated_net(path: Path, seg: np.ndarray, radius: np.ndarray, in_hw=(128, 160)) -> Path:
    """An ONNX graph image (1,6,H,W) -> (seg, radius): the baked maps, with
    seg = seg_map * clip(-NORMALS_GATE_GAIN * image[:, 5], 0, 1) (channel 5 = n_z) and
    radius = radius_map + 0 * mean(image). Without normals (zeros) seg is 0 everywhere."""
    from onnx import helper, numpy_helper

    H, W = in_hw
    k = radius.shape[0]
    seg_p = np.zeros((1, 1, H, W), np.float32)
    seg_p[0, 0, :seg.shape[0], :seg.shape[1]] = seg
    rad_p = np.zeros((1, k, H, W), np.float32)
    rad_p[0, :, :radius.shape[1], :radius.shape[2]] = radius
    inits = [numpy_helper.from_array(seg_p, "seg_map"), numpy_helper.from_array(rad_p, "radius_map"),
             numpy_helper.from_array(np.zeros((), np.float32), "zero"),
             numpy_helper.from_array(np.ones((), np.float32), "one"),
             numpy_helper.from_array(np.array(-NORMALS_GATE_GAIN, np.float32), "gain"),
             numpy_helper.from_array(np.array([5], np.int64), "nz_start"),
             numpy_helper.from_array(np.array([6], np.int64), "nz_end"),
             numpy_helper.from_array(np.array([1], np.int64), "nz_axis")]
    nodes = [helper.make_node("Slice", ["image", "nz_start", "nz_end", "nz_axis"], ["nz"]),
             helper.make_node("Mul", ["nz", "gain"], ["g0"]),
             helper.make_node("Clip", ["g0", "zero", "one"], ["gate"]),
             helper.make_node("Mul", ["seg_map", "gate"], ["seg"]),
             helper.make_node("ReduceMean", ["image"], ["m"], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["m0"]),
             helper.make_node("Add", ["radius_map", "m0"], ["radius"])]
    return _save_net(nodes, inits, "tiny_rgbn", 6, H, W, k, path)


def _save_net(nodes, inits, name: str, channels: int, H: int, W: int, k: int, path, seg_channels: int = 1):
    """A checked opset-17 model: input "image" (1,channels,H,W), outputs "seg" (1,seg_channels,H,W),
    "radius" (1,k,H,W)."""
    import onnx
    from onnx import TensorProto, helper
    graph = helper.make_graph(
        nodes, name, [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, channels, H, W])],
        [helper.make_tensor_value_info("seg", TensorProto.FLOAT, [1, seg_channels, H, W]),
         helper.make_tensor_value_info("radius", TensorProto.FLOAT, [1, k, H, W])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def make_normals_bundle(out: Path, boxes: list[Box] | None = None, which: int = 0, K: np.ndarray = K_DEFAULT,
                        name: str = "box") -> Path:
    """A verified tiny "rgbn" bundle (manifest input.channels rgbn) for boxes[which]: one shared
    network, onnx_normals_gated_net of the baked maps of make_bundle."""
    boxes = boxes or [Box(EXTENT, R_DEFAULT, T_DEFAULT)]
    bx = boxes[which]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts = box_points(bx.extent)
    kps = keypoints_of(bx.extent)
    seg, radius = baked_maps(boxes, which, K, kps)
    net = _net_entry(onnx_normals_gated_net(out / "kp0.onnx", seg, radius), [0, 1, 2])
    np.save(out / "model_points.npy", pts)
    manifest = tiny_manifest(name, bx.obj_id, float(np.linalg.norm(bx.extent)), kps, [net], out, len(pts),
                             note="test bundle: baked maps gated by the depth normals (rgbn)")
    manifest["input"]["channels"] = "rgbn"
    write_manifest(out, manifest)
    return out
