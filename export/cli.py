"""`rcvpose-export` command line: each step is a subcommand in its own module."""
from __future__ import annotations

import importlib
import sys

# name -> (module, function taking argv, one-line help). Modules are imported
# lazily so that `verify` works without torch or pybullet installed.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "render": ("export.sim.generate", "main", "render synthetic RGB-D scenes (BOP format)"),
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
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
