import os

# Never let depthai search the network for devices (see ARCHITECTURE.md).
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import sys
from pathlib import Path

# test-only builders live in tests/support (imported as tests.support.*), not in the product
_ROOT = str(Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
