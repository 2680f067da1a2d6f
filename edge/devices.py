"""`rcvpose-edge devices`: list the OAK cameras this host sees, over USB and PoE.

One row per camera: id (MXID, what --device takes), name (USB port path or IP),
protocol, state (available / in use / bootloader), platform (RVC2, RVC4).
With none found it says so in one line and exits 3. The search covers what
$DEPTHAI_PROTOCOL allows (unset: USB and the network, a UDP broadcast).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

PROG = "rcvpose-edge devices"
COLUMNS = ("id", "name", "protocol", "state", "platform")
NO_DEVICE = 3  # edge.exitcodes.ExitCode.NO_FRAMES: no camera


def format_table(rows: list[dict[str, str]]) -> str:
    """Rows (edge.sources.oak.describe_device) as aligned text columns with a header;
    a status column only when some camera reports a problem (permissions, ...)."""
    cols = list(COLUMNS) + (["status"] if any(r.get("status", "ok") != "ok" for r in rows) else [])
    cells = [[c.upper() for c in cols]] + [[r.get(c, "") or "-" for c in cols] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(cols))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(line, widths)).rstrip() for line in cells)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print a JSON list (one object per camera)")
    a = p.parse_args(argv)
    if a.json and "depthai" not in sys.modules:
        # depthai logs to stdout (spdlog); keep its warnings out of the JSON unless the user asked
        os.environ.setdefault("DEPTHAI_LEVEL", "error")
    from edge.sources import oak

    try:
        rows = [oak.describe_device(i) for i in oak.list_devices(include_in_use=True)]
    except oak.OakError as e:
        if a.json:
            print("[]")
        print(f"{PROG}: {e}", file=sys.stderr)
        return NO_DEVICE
    if a.json:
        print(json.dumps(rows, indent=1))
    elif rows:
        print(format_table(rows))
    if not rows:
        print(f"{PROG}: no OAK camera found (searched {oak.search_scope()})", file=sys.stderr)
        return NO_DEVICE
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
