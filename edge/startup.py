"""What is loaded and checked before the first frame of any command: bundles, the extrinsic, the camera.

Each refusal is one line naming the file and the field (edge.bundle, firmware_bridge.transform).
"""
from __future__ import annotations

import sys

import numpy as np

from edge.bundle import Bundle, BundleError, load_objects


def load_bundles(dirs: list[str]) -> list[Bundle]:
    """Load and verify every bundle, one Bundle per object (a schema-2 bundle holds several);
    BundleError (with the folder) on the first bad one."""
    out = []
    for d in dirs:
        try:
            out.extend(load_objects(d))
        except BundleError as e:  # the message starts with "bundle DIR:"
            raise BundleError(f"refusing {e}" if str(e).startswith("bundle ") else f"refusing bundle {d}: {e}") from None
    ids = [b.obj_id for b in out]
    if len(set(ids)) != len(ids):
        raise BundleError(f"two bundles for the same obj_id: {ids}")
    return out


def load_extrinsic(path: str | None) -> np.ndarray | None:
    """camera-to-base 4x4 (metres) from .json ({"camera_to_base": 4x4} or a bare 4x4) or .npy.

    Checked as the serial link checks it (firmware_bridge.transform.CameraToBase:
    finite, rigid, orthonormal, det +1), so a bad file is refused before start.
    """
    if not path:
        return None
    from firmware_bridge.transform import CameraToBase

    return CameraToBase.load(path).matrix()


def load_startup(prog: str, bundle_dirs: list[str], extrinsic: str | None
                 ) -> tuple[list[Bundle], np.ndarray | None] | None:
    """What is refused before start (bundles, extrinsic): the pair, or None after printing why."""
    try:
        return load_bundles(bundle_dirs), load_extrinsic(extrinsic)
    except (BundleError, ValueError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def open_oak(prog: str, width: int, height: int, fps: float, device: str | None = None, reconnect: bool = False,
             ir_dots: float | None = None):
    """The live OAK source (a ReconnectingSource with reconnect), or None after printing why (no camera,
    bad settings). device: MXID, name or IP; None = the first found, over USB or PoE."""
    from edge.sources import oak

    kw = {} if ir_dots is None else {"ir_dots": ir_dots}
    try:
        return oak.OakSource.open(size=(width, height), fps=fps, device=device or None, reconnect=reconnect, **kw)
    except oak.OakError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
