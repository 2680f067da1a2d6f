"""`rcvpose-edge` command line: each subcommand lives in its own module.

Subcommands are looked up lazily so that `bench voting` does not import
onnxruntime and `replay` does not import depthai.
"""
from __future__ import annotations

import importlib
import sys

# name -> (module, function taking argv, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "bench": ("edge.bench", "main", "benchmarks: voting | replay"),
    "replay": ("edge.replay", "main", "recorded BOP frames -> poses, metrics, CSV, overlays, serial"),
    "run": ("edge.app", "run_main", "live OAK-D -> poses -> serial"),
    "record": ("edge.record", "main", "live OAK-D frames -> BOP scene folder"),
    "devices": ("edge.devices", "main", "list the OAK cameras this host sees (USB and PoE)"),
    "calibrate": ("edge.calibrate", "main", "hand-eye calibration from ChArUco views -> extrinsic JSON"),
    "colour": ("edge.measure_colour", "main", "the parts' colour as the cell's camera sees it, from recorded frames"),
    "config": ("edge.config", "main", "config check FILE: validate a run config (TOML), print the settings"),
    "service": ("edge.service", "main", "service install | uninstall: a systemd unit for `run --config`"),
}


def register(name: str, module: str, func: str, help_: str) -> None:
    COMMANDS[name] = (module, func, help_)


def _usage() -> str:
    lines = ["usage: rcvpose-edge COMMAND [options]", "", "commands:"]
    lines += [f"  {n:<10} {h}" for n, (_, _, h) in sorted(COMMANDS.items())]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"rcvpose-edge: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    try:
        return int(getattr(importlib.import_module(module), func)(rest) or 0)
    except KeyboardInterrupt as e:  # a second Ctrl-C (edge.stop), or one before the handlers were set
        print(f"rcvpose-edge {name}: interrupted{f' ({e})' if str(e) else ''}; stopped at once", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
