"""`rcvpose-export` command line: each step is a subcommand in its own module."""
from __future__ import annotations

import importlib
import sys

# name -> (module, function taking argv, one-line help). Modules are imported
# lazily so that `verify` works without torch or pybullet installed.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "render": ("export.sim.generate", "main", "render synthetic RGB-D scenes (BOP format)"),
    "samples": ("export.samples", "main", "render an object's training frames into WORK/cache"),
    "train": ("export.train", "main", "train the RCVPose networks (progress, checkpoints, resume)"),
    "onnx": ("export.onnx_export", "main", "export trained networks to ONNX (opset 17) with parity check"),
    "quantize": ("export.quantize", "main", "static INT8 (U8S8 QDQ) quantization + accuracy gate vs fp32"),
    "requantize": ("export.requantize", "main", "re-quantize a bundle's INT8 networks (7-bit weights), no work folder"),
    "dynamic-grid": ("export.dynamic_grid", "main", "let a bundle's networks take any multiple-of-32 grid (zoom pass)"),
    "bundle": ("export.bundle_writer", "main", "write the verified object bundle (manifest + ONNX + points)"),
    "confidence": ("export.confidence", "main", "choose a bundle's ok threshold on held-out rendered frames"),
    "verify": ("export.verify", "main", "verify a bundle folder (exit 0 when sound)"),
    "new-object": ("export.new_object", "main", "mesh -> verified INT8 bundle, end to end"),
    "evaluate": ("export.evaluate", "main", "ADD accuracy of a bundle on recorded BOP scenes"),
    "trial": ("export.trial", "main", "benchmark: new-object with its defaults on a mesh, ADD on unseen scenes"),
}


def _usage() -> str:
    lines = ["usage: rcvpose-export COMMAND [options]", "", "commands:"]
    lines += [f"  {n:<11} {h}" for n, (_, _, h) in sorted(COMMANDS.items())]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"rcvpose-export: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    try:
        return int(getattr(importlib.import_module(module), func)(rest) or 0)
    except (ValueError, FileNotFoundError) as e:  # a refused input or setting: one line, not a traceback
        print(f"rcvpose-export {name}: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rcvpose-export {name}: interrupted (checkpoints are resumable)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
