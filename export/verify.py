"""`rcvpose-export verify DIR`: the edge's own bundle check, as a command.

Exit 0 and a one-line summary when the bundle is sound; exit 1 and the
reason (missing file, wrong sha256, inconsistent manifest, unloadable or
mis-shaped network) otherwise.
"""
from __future__ import annotations

import argparse

from edge.bundle import BundleError, load_objects


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export verify", description=__doc__.splitlines()[0])
    p.add_argument("bundle", help="bundle folder (manifest.json + ONNX files + model_points.npy)")
    p.add_argument("--no-onnx", action="store_true", help="skip opening the networks with onnxruntime")
    a = p.parse_args(argv)
    try:
        objs = load_objects(a.bundle, check_onnx=not a.no_onnx)
    except BundleError as e:
        print(f"INVALID: {e}")
        return 1
    for b in objs:
        print(f"OK: {b.summary()}")
    return 0
