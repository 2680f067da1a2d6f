"""`rcvpose-edge service install | uninstall`: run the pose loop as a systemd service.

    rcvpose-edge service install --config /etc/rcvpose/cell.toml [--user] [--name rcvpose-edge]
    rcvpose-edge service uninstall [--user] [--name rcvpose-edge]
    rcvpose-edge service print --config cell.toml        # the unit, to look at

The unit is Type=notify with a watchdog: `run` sends READY=1 once the camera
streams and the networks are warm, WATCHDOG=1 from its frame loop (also while
it waits for a camera to come back), and STOPPING=1 on SIGTERM; a loop that
hangs is restarted by systemd (WatchdogSec), as is a run that fails
(Restart=on-failure). The sd_notify datagram protocol (sd_notify(3)) is a few
lines over an AF_UNIX socket, so it is spoken here rather than through a
library: the maintained one (systemd-python) needs libsystemd headers to build.
"""
from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

from edge.loop import Sink

WATCHDOG_S = 20  # WatchdogSec: the loop pings every frame; warm-up and reconnects stay well under this
SYSTEM_UNIT_DIR = Path("/etc/systemd/system")


def notify(message: str) -> bool:
    """Send one sd_notify message (e.g. "READY=1"); False when not run by systemd ($NOTIFY_SOCKET unset)."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):  # abstract namespace
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(message.encode())
        return True
    except OSError:
        return False


class WatchdogSink(Sink):
    """READY=1 at the first frame, WATCHDOG=1 at most every interval_s from the loop, STOPPING=1 at the end."""

    name = "watchdog"

    def __init__(self, interval_s: float | None = None, clock=time.monotonic):
        usec = os.environ.get("WATCHDOG_USEC", "")
        self.interval_s = interval_s if interval_s is not None else (
            int(usec) / 2e6 if usec.isdigit() else WATCHDOG_S / 2)
        self.clock = clock
        self.ready = False
        self.last = -1e18
        self.sent = 0

    def tick(self) -> None:
        now = self.clock()
        if now - self.last >= self.interval_s:
            self.last = now
            self.sent += notify("WATCHDOG=1")

    def frame(self, rec) -> None:
        if not self.ready:
            self.ready = True
            notify("READY=1\nSTATUS=estimating poses")
        self.tick()

    def failure(self, f) -> None:
        self.tick()

    def close(self, outcome=None) -> None:
        notify("STOPPING=1")


def executable() -> str:
    """The rcvpose-edge entry point of this installation (the venv's, not whatever PATH finds first)."""
    here = Path(sys.executable).parent / "rcvpose-edge"
    return str(here) if here.is_file() else (shutil.which("rcvpose-edge") or f"{sys.executable} -m edge.cli")


def render_unit(config: Path, user: bool = False, exe: str | None = None, name: str = "rcvpose-edge") -> str:
    """The systemd unit text for `rcvpose-edge run --config CONFIG`."""
    exe = exe or executable()
    lines = [
        "[Unit]",
        f"Description={name}: OAK-D object poses to the controller (rcvpose-edge run)",
        "Documentation=file://" + str(Path(__file__).resolve().parent.parent / "README.md"),
        "Wants=network-online.target",
        "After=network-online.target",
        "StartLimitIntervalSec=300",
        "StartLimitBurst=10",
        "",
        "[Service]",
        "Type=notify",
        "NotifyAccess=main",
        f"ExecStart={exe} run --config {config}",
        "Restart=on-failure",
        "RestartSec=3",
        f"WatchdogSec={WATCHDOG_S}",
        "TimeoutStartSec=120",
        "TimeoutStopSec=10",
        "KillSignal=SIGTERM",
        "Environment=PYTHONUNBUFFERED=1",
        f"WorkingDirectory={config.parent}",
    ]
    if not user:
        lines.append("SupplementaryGroups=dialout plugdev")
    lines += ["", "[Install]", f"WantedBy={'default.target' if user else 'multi-user.target'}", ""]
    return "\n".join(lines)


def unit_dir(user: bool) -> Path:
    if user:
        base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        return Path(base) / "systemd" / "user"
    return SYSTEM_UNIT_DIR


def _systemctl(user: bool, *args: str) -> str | None:
    """Run systemctl; None when it worked, else the one-line reason (no systemd here, no permission)."""
    cmd = ["systemctl", *(["--user"] if user else []), *args]
    if shutil.which("systemctl") is None:
        return "systemctl not found"
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        return str(e)
    return None if p.returncode == 0 else " ".join((p.stderr or p.stdout).split())[:200]


def main(argv: list[str]) -> int:
    prog = "rcvpose-edge service"
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    for what in ("install", "print"):
        s = sub.add_parser(what)
        s.add_argument("--config", required=True, help="the run configuration (TOML) the service uses")
        s.add_argument("--user", action="store_true", help="a user unit (~/.config/systemd/user)")
        s.add_argument("--name", default="rcvpose-edge")
        s.add_argument("--unit-dir", help="write the unit here instead of the systemd folder (packaging, tests)")
        s.add_argument("--no-enable", action="store_true", help="write the unit only; no systemctl calls")
    u = sub.add_parser("uninstall")
    u.add_argument("--user", action="store_true")
    u.add_argument("--name", default="rcvpose-edge")
    u.add_argument("--unit-dir")
    u.add_argument("--no-enable", action="store_true", help="remove the unit only; no systemctl calls")
    a = p.parse_args(argv)

    if a.what in ("install", "print"):
        from edge.config import ConfigError, resolve

        config = Path(a.config).resolve()
        try:
            resolve(config, {})
        except ConfigError as e:
            print(f"{prog}: refusing: {e}", file=sys.stderr)
            return 2
        text = render_unit(config, a.user, name=a.name)
        if a.what == "print":
            sys.stdout.write(text)
            return 0
    folder = Path(a.unit_dir) if a.unit_dir else unit_dir(a.user)
    path = folder / f"{a.name}.service"
    if a.what == "install":
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
        except OSError as e:
            print(f"{prog}: cannot write {path}: {e.strerror or e} (system units need root; or --user)",
                  file=sys.stderr)
            return 2
        print(f"wrote {path}")
        if not a.no_enable and not a.unit_dir:
            for args in (("daemon-reload",), ("enable", "--now", path.name)):
                err = _systemctl(a.user, *args)
                if err:
                    print(f"{prog}: systemctl {' '.join(args)}: {err}", file=sys.stderr)
                    return 1
            print(f"enabled and started {path.name}; logs: journalctl {'--user ' if a.user else ''}-u {a.name} -f")
        return 0
    # uninstall
    if not a.no_enable and not a.unit_dir:
        err = _systemctl(a.user, "disable", "--now", path.name)
        if err:
            print(f"{prog}: systemctl disable: {err}", file=sys.stderr)
    if not path.exists():
        print(f"{prog}: no unit at {path}", file=sys.stderr)
        return 3
    path.unlink()
    if not a.no_enable and not a.unit_dir:
        _systemctl(a.user, "daemon-reload")
    print(f"removed {path}")
    return 0
