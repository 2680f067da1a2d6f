"""The work folder of one object: what every export step reads and writes.

    WORK/object.json       name, obj_id, mesh, scale, diameter (m), keypoints
                           (3,3 model frame, m), radius_scale, symmetry
    WORK/model_points.npy  float32 (M,3) metres, surface samples of the mesh
    WORK/cache/            rendered training frames (export.dataset)
    WORK/nets/NAME/        checkpoints and summaries (export.train)
    WORK/onnx/             fp32 and int8 ONNX files + reports (export.onnx_export, export.quantize)

A work folder of several objects behind one network (a schema-2 bundle) holds
WORK/objects.json instead of object.json: {"objects": [FOLDER, ...]}, each
FOLDER (relative to WORK, or absolute) a single-object work folder with its own
object.json, model points and cache; nets/ and onnx/ are WORK's. Either kind may hold

    WORK/bins/cache/       heaps of its objects, several copies touching and the types
                           hiding each other (export.sim.bin_scene, export.samples.render_bins),
                           every instance labelled; trained on beside the objects' frames

No pickle: JSON and .npy (allow_pickle=False) only.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

OBJECT_JSON = "object.json"
OBJECTS_JSON = "objects.json"
MODEL_POINTS = "model_points.npy"
BINS = "bins"


def mirror_planes(vertices: np.ndarray, tolerance: float = 0.03) -> list[int]:
    """Axes a whose plane x_a = bbox centre_a mirrors the shape onto itself.

    Mean distance from the mirrored vertices to the nearest vertex below
    tolerance * diameter (the duck: z at 1.7% of its diameter; x, y at 8-9%).
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    c = (v.min(0) + v.max(0)) / 2
    tree, d = cKDTree(v), diameter(v)
    out = []
    for a in range(3):
        w = v.copy()
        w[:, a] = 2 * c[a] - w[:, a]
        if tree.query(w)[0].mean() < tolerance * d:
            out.append(a)
    return out


def mirror_plane_keypoints(vertices: np.ndarray, keypoints: np.ndarray, axis: int) -> np.ndarray:
    """keypoints moved onto the mirror plane x_axis = bbox centre (still 3 non-collinear points).

    Why: on a mirror-symmetric object the two mirror-image surface points look
    alike, but their radii to an off-plane keypoint differ (the duck: 0.06 dm
    L1 floor); to a keypoint on the plane they are equal.
    """
    v = np.asarray(vertices, np.float64)
    k = np.array(keypoints, np.float64, copy=True)
    k[:, axis] = (v[:, axis].min() + v[:, axis].max()) / 2
    return k


def diameter(points: np.ndarray) -> float:
    """Largest distance between two points (over the convex hull's vertices), metres."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    p = np.asarray(points, np.float64)
    try:
        p = p[ConvexHull(p).vertices]
    except Exception:  # noqa: BLE001 - flat point sets: use them all
        pass
    return float(pdist(p).max())


def define_object(work: str | Path, obj, radius_unit: str = "dm", points: int = 2000,
                  keypoints: str = "corners", keypoint_scale: float = 2.0, symmetry: str = "auto") -> dict:
    """Write WORK/object.json and WORK/model_points.npy for a mesh object; returns the object dict.

    obj: an export.sim.objects.MeshObject (name, obj_id, vertices in metres in
    the model frame, diameter, model_points(n), symmetries). keypoints:
    edge.geometry.select_keypoints of the vertices (the documented 3 corners
    of the x2 bounding box); keypoints="mirror-plane" moves them onto a mirror
    plane of the mesh when it has one (see mirror_plane_keypoints).
    keypoint_scale: the box scale of those corners (2 = the design's default,
    outside the surface). Voting amplifies radius errors by about the keypoint's
    distance over the visible extent: with the same simulated radius errors
    (~6 mm) on sim_inputs/duck/000001, ADD<10%d was 38% with x2 corners, 67%
    with x1 and 96% with x0.5 corners.
    symmetry: "auto" looks for the mesh's rotational symmetries (export.symmetry) when obj declares
    none; "none" keeps the declared ones only. They are written as BOP's models_info fields (4x4
    with mm translation, continuous axis and mm offset), and make the object symmetric (ADD-S).
    """
    from edge.geometry import select_keypoints

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    verts = np.asarray(obj.vertices, np.float64)
    pts = np.asarray(obj.model_points(points), np.float32)
    scale_m = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}[radius_unit]
    sym_d = [list(map(float, np.asarray(x).ravel())) for x in getattr(obj, "symmetries_discrete", [])]
    sym_c = list(getattr(obj, "symmetries_continuous", []))
    source = "declared" if sym_d or sym_c else "none"
    if symmetry == "auto" and source == "none":
        from export import symmetry as sym

        found_d, found_c = sym.find(obj.model_points(sym.SURFACE_POINTS), float(obj.diameter))
        sym_d = [sym.bop_discrete(T) for T in found_d]
        sym_c = [sym.bop_continuous(c) for c in found_c]
        source = "detected (export.symmetry)" if sym_d or sym_c else "none found (export.symmetry)"
    elif symmetry not in ("auto", "none"):
        raise ValueError(f"symmetry must be auto or none, got {symmetry!r}")
    if not 0 < keypoint_scale <= 4:
        raise ValueError(f"keypoint_scale must be in (0, 4], got {keypoint_scale}")
    kps = select_keypoints(verts, keypoint_scale)
    choice = f"x{keypoint_scale:g} bounding-box corners (edge.geometry.select_keypoints)"
    if keypoints == "mirror-plane":
        planes = mirror_planes(verts)
        if planes:
            kps = mirror_plane_keypoints(verts, kps, planes[0])
            choice = f"x{keypoint_scale:g} bounding-box corners moved onto the mirror plane {'xyz'[planes[0]]} = bbox centre"
    elif keypoints != "corners":
        raise ValueError(f"keypoints must be corners or mirror-plane, got {keypoints!r}")
    out = {"name": obj.name, "obj_id": int(obj.obj_id), "mesh": str(getattr(obj, "source", "")),
           "scale": float(getattr(obj, "scale", 1.0)), "diameter": float(obj.diameter),
           "symmetric": bool(sym_d or sym_c), "symmetries_discrete": sym_d, "symmetries_continuous": sym_c,
           "symmetry_source": source,
           "keypoints": kps.tolist(), "keypoint_choice": choice, "radius_unit": radius_unit, "radius_scale": scale_m,
           "model_points": MODEL_POINTS}
    if getattr(obj, "colour_known", False):  # the real object's colour, sRGB 0-255
        out["colour"] = [int(round(x * 255)) for x in obj.rgba[:3]]
    np.save(work / MODEL_POINTS, pts, allow_pickle=False)
    (work / OBJECT_JSON).write_text(json.dumps(out, indent=2) + "\n")
    return out


def load_object_mesh(obj_def: dict):
    """The MeshObject of an object.json (re-loaded from its mesh file with its scale, in its colour
    when object.json has one)."""
    from export.sim.objects import colour_rgba, load_mesh_object, with_colour

    obj = load_mesh_object(obj_def["mesh"], scale=obj_def["scale"], name=obj_def["name"], obj_id=obj_def["obj_id"])
    if "colour" in obj_def:
        try:
            with_colour(obj, colour_rgba(obj_def["colour"]))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{obj_def['name']} {OBJECT_JSON}: colour: {e}") from None
    # BOP mm entries, as the rendered scenes' models_info.json carries them
    obj.symmetries_discrete = list(obj_def.get("symmetries_discrete", []))
    obj.symmetries_continuous = list(obj_def.get("symmetries_continuous", []))
    return obj


def read_object(work: str | Path) -> dict:
    p = Path(work) / OBJECT_JSON
    if not p.is_file():
        raise FileNotFoundError(f"{p} missing: run `rcvpose-export new-object` (or define the object) first")
    obj = json.loads(p.read_text())
    obj["keypoints"] = np.asarray(obj["keypoints"], np.float64)
    return obj


def read_model_points(work: str | Path) -> np.ndarray:
    return np.load(Path(work) / MODEL_POINTS, allow_pickle=False).astype(np.float32)


def define_objects(work: str | Path, folders: list[str | Path]) -> list[dict]:
    """Write WORK/objects.json: one network for the objects of these single-object work folders
    (each already defined; relative paths are relative to WORK). Returns their object dicts."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    if (work / OBJECT_JSON).exists():
        raise ValueError(f"{work / OBJECT_JSON} exists: {work} is a single-object work folder")
    where = work / OBJECTS_JSON
    objs = [read_object(object_folder(work, f)) for f in folders]
    if len(objs) < 2:
        raise ValueError(f"{where}: objects: a multi-object work folder needs 2 or more, got {len(objs)}")
    for key in ("name", "obj_id"):
        vals = [o[key] for o in objs]
        if len(set(vals)) != len(vals):
            raise ValueError(f"{where}: objects' {key}s must differ, got {vals}")
    if len({o["radius_scale"] for o in objs}) != 1:
        raise ValueError(f"{where}: objects' radius_scale must be the same (one network's radius unit)")
    (work / OBJECTS_JSON).write_text(json.dumps({"objects": [str(f) for f in folders]}, indent=2) + "\n")
    return objs


def object_folder(work: str | Path, folder: str | Path) -> Path:
    f = Path(folder)
    return f if f.is_absolute() else Path(work) / f


def object_folders(work: str | Path) -> list[Path]:
    """The single-object work folders of WORK: [WORK] for a single-object one, those objects.json
    lists for a multi-object one."""
    work = Path(work)
    p = work / OBJECTS_JSON
    if not p.is_file():
        return [work]
    return [object_folder(work, f) for f in json.loads(p.read_text())["objects"]]


def read_objects(work: str | Path) -> list[dict]:
    """object.json of every object of WORK, in network channel order."""
    return [read_object(f) for f in object_folders(work)]


def work_cache(work: str | Path):
    """The training frames of WORK: its cache, or the objects' caches concatenated (frames marked
    with their object: export.dataset.concat_caches), then its heaps (WORK/bins/cache) when it has
    some, each pose canonical under its object's symmetries (canonicalize)."""
    from export.dataset import concat_caches, load_cache

    folders = object_folders(work)
    single = folders == [Path(work)]
    caches = [load_cache(Path(work) / "cache")] if single else [load_cache(f / "cache") for f in folders]
    bins = Path(work) / BINS / "cache"
    if any(bins.glob("shard_*.npz")):
        caches.append(load_cache(bins))
    cache = caches[0] if len(caches) == 1 else concat_caches(caches)
    canonicalize(cache, read_objects(work))
    return cache


def canonicalize(cache, objs: list[dict]) -> None:
    """Each frame's pose replaced, in place, by its symmetric equivalent nearest the camera's axes
    (export.symmetry.canonical_poses, with the frame's object's symmetries from objs, in the
    cache's object order): the same ground truth for a symmetric object, and radius targets that
    are a function of the image."""
    from edge.sources.bop_scene import model_symmetries
    from export.symmetry import canonical_poses

    for o, obj in enumerate(objs):
        discrete, continuous = model_symmetries(obj)
        if not (discrete or continuous):
            continue
        idx = np.arange(len(cache)) if cache.obj is None else np.flatnonzero(cache.obj == o)
        cache.R[idx], cache.t[idx] = canonical_poses(cache.R[idx], cache.t[idx], discrete, continuous)
        if cache.more_obj is not None:  # the other instances of heap frames
            f, j = np.nonzero(cache.more_obj == o)
            cache.more_R[f, j], cache.more_t[f, j] = canonical_poses(cache.more_R[f, j], cache.more_t[f, j],
                                                                     discrete, continuous)
