"""Which dataset object a bundle's object is scored against.

A bundle's obj_id is what goes on the wire; a recorded dataset numbers its
objects its own way (LM-O's obj_id 1 is the ape). `--obj-map B=D` scores bundle
object B against dataset object D. Before a replay starts, the bundle's diameter
is checked against the dataset's models_info.json (BOP: DATASET/models/, beside
the split folder or the scene folder) for the object it will be scored against:

    | d_bundle - d_models | <= DIAMETER_TOLERANCE * d_models

otherwise the run is refused (a different object, or a mesh in other units):
the same mesh gives the same diameter up to the model-point sampling (< 1%).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Iterable

DIAMETER_TOLERANCE = 0.03


def parse_obj_map(items: Iterable[str] | None) -> dict[int, int]:
    """["B=D", ...] -> {B: D} (bundle obj_id -> dataset obj_id); ValueError naming the bad item."""
    out: dict[int, int] = {}
    for item in items or []:
        b, sep, d = str(item).partition("=")
        try:
            if not sep:
                raise ValueError
            bi, di = int(b), int(d)
            if not (1 <= bi <= 65535 and 1 <= di <= 65535):
                raise ValueError
        except ValueError:
            raise ValueError(f"--obj-map {item!r}: expected BUNDLE_ID=DATASET_ID, obj_ids in 1..65535") from None
        if bi in out:
            raise ValueError(f"--obj-map maps bundle obj_id {bi} twice")
        out[bi] = di
    if len(set(out.values())) != len(out):
        raise ValueError(f"--obj-map maps two bundle objects to one dataset object: {out}")
    return out


def models_info_path(scene: Path) -> Path | None:
    """models_info.json of the dataset a BOP scene folder belongs to, if there is one."""
    scene = Path(scene)
    for root in (scene.parent, scene.parent.parent):
        p = root / "models" / "models_info.json"
        if p.is_file():
            return p
    return None


def check_diameters(bundles, scenes: Iterable[Path], obj_map: dict[int, int]) -> list[str]:
    """ValueError (one line, naming the file and the object) when a bundle's diameter contradicts the
    dataset's models_info.json for the object it is scored against; returns notes on what was
    checked or could not be (no models_info.json, object not in it)."""
    from edge import files

    notes, seen = [], set()
    for scene in scenes:
        p = models_info_path(scene)
        if p is None or p in seen:
            continue
        seen.add(p)
        try:
            info = files.read_json(p, str(p), 1 << 24)
        except files.FileRefused as e:
            raise ValueError(str(e)) from None
        for b in bundles:
            d_id = obj_map.get(b.obj_id, b.obj_id)
            entry = info.get(str(d_id)) if isinstance(info, dict) else None
            if not isinstance(entry, dict) or not isinstance(entry.get("diameter"), (int, float)):
                notes.append(f"{p}: no diameter for obj_id {d_id}: bundle {b.name!r} not checked")
                continue
            d_mm, mine = float(entry["diameter"]), b.diameter * 1000
            if abs(mine - d_mm) > DIAMETER_TOLERANCE * d_mm:
                raise ValueError(f"{p}: obj_id {d_id} diameter {d_mm:.1f} mm, bundle {b.name!r} (obj_id {b.obj_id}) "
                                 f"{mine:.1f} mm ({abs(mine - d_mm) / d_mm:.0%} off): not the same object; "
                                 f"--obj-map {b.obj_id}=DATASET_ID names the one to score against")
            notes.append(f"{p}: obj_id {d_id} diameter {d_mm:.1f} mm matches bundle {b.name!r}")
    return notes


def bundle_id(dataset_id: int, obj_map: dict[int, int]) -> int:
    """The bundle obj_id a dataset object is scored as: the one mapped to it; 0 (no bundle) for a
    dataset object whose number a mapped bundle object gave up; else the same number."""
    for b, d in obj_map.items():
        if d == dataset_id:
            return b
    return 0 if dataset_id in obj_map else dataset_id


def to_bundle_ids(frames, obj_map: dict[int, int]):
    """The frames with their ground truth renumbered from dataset to bundle obj_ids (bundle_id)."""
    for f in frames:
        gt = getattr(f, "gt", None)
        if obj_map and gt:
            f = replace(f, gt=[replace(g, obj_id=bundle_id(g.obj_id, obj_map)) for g in gt])
        yield f
