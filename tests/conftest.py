import os

# Never let depthai search the network for devices (see ARCHITECTURE.md).
os.environ.setdefault("DEPTHAI_PROTOCOL", "usb")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
