"""The systemd service: the unit (checked by systemd-analyze where the machine has it),
install / uninstall into a folder, sd_notify over a real AF_UNIX socket, the watchdog sink;
the log set-up (journald priority prefixes) and the periodic status line."""
import logging
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from edge import logs, service
from edge.estimator import OK, PoseResult
from edge.loop import FrameRecord
from edge.sinks import LatencyHistogram, StatusSink

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "cell.example.toml"


def test_the_unit_runs_the_config_with_a_watchdog():
    text = service.render_unit(EXAMPLE.resolve(), exe="/opt/rcv/bin/rcvpose-edge")
    assert f"ExecStart=/opt/rcv/bin/rcvpose-edge run --config {EXAMPLE.resolve()}" in text
    for line in ("Type=notify", "Restart=on-failure", f"WatchdogSec={service.WATCHDOG_S}", "KillSignal=SIGTERM",
                 "WantedBy=multi-user.target", "SupplementaryGroups=dialout plugdev"):
        assert line in text.splitlines()
    user = service.render_unit(EXAMPLE.resolve(), user=True, exe="/x")
    assert "WantedBy=default.target" in user and "SupplementaryGroups" not in user


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze on this machine")
def test_systemd_analyze_verifies_the_unit(tmp_path):
    exe = Path(sys.executable).parent / "rcvpose-edge"
    unit = tmp_path / "rcvpose-edge.service"
    unit.write_text(service.render_unit(EXAMPLE.resolve(), user=True, exe=str(exe)))
    p = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)], capture_output=True, text=True,
                       timeout=60)
    problems = [x for x in (p.stderr + p.stdout).splitlines() if "rcvpose-edge.service" in x]
    assert p.returncode == 0 and not problems, p.stderr + p.stdout


def _cli(*args):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    return subprocess.run([sys.executable, "-m", "edge.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=60, cwd=ROOT)


def test_install_and_uninstall_into_a_folder(tmp_path):
    p = _cli("service", "install", "--config", EXAMPLE, "--unit-dir", tmp_path, "--name", "cell1")
    assert p.returncode == 0, p.stderr
    unit = tmp_path / "cell1.service"
    assert f"run --config {EXAMPLE.resolve()}" in unit.read_text()
    p = _cli("service", "uninstall", "--unit-dir", tmp_path, "--name", "cell1")
    assert p.returncode == 0 and not unit.exists()
    assert _cli("service", "uninstall", "--unit-dir", tmp_path, "--name", "cell1").returncode == 3


def test_install_refuses_a_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[run]\nbundles = ["a"]\n[estimator]\nthreads = 0\n')
    p = _cli("service", "install", "--config", bad, "--unit-dir", tmp_path)
    assert p.returncode == 2 and "estimator.threads must be in [1, 64], got 0" in p.stderr
    assert not list(tmp_path.glob("*.service"))


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    path = tmp_path / "notify"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    yield s
    s.close()


def test_sd_notify_reaches_the_socket(notify_socket, monkeypatch):
    assert service.notify("READY=1")
    assert notify_socket.recv(256) == b"READY=1"
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert service.notify("READY=1") is False  # not under systemd: nothing to do


def _rec(seq=0, latency=0.03):
    return FrameRecord(seq, 0, seq, None, [PoseResult(1, "duck", OK)], 0.0, 0.02, 0.0, latency)


def test_the_watchdog_sink_pings_from_the_loop(notify_socket):
    t = [0.0]
    w = service.WatchdogSink(interval_s=5, clock=lambda: t[0])
    w.frame(_rec())
    assert notify_socket.recv(256).startswith(b"READY=1")
    assert notify_socket.recv(256) == b"WATCHDOG=1"
    t[0] = 3.0
    w.tick()  # too soon
    t[0] = 6.0
    w.tick()  # a source waiting for its camera still ticks the loop
    assert notify_socket.recv(256) == b"WATCHDOG=1" and w.sent == 2
    w.close()
    assert notify_socket.recv(256) == b"STOPPING=1"


def test_status_line_every_n_seconds_with_latency_percentiles():
    lines = []

    class H(logging.Handler):
        def emit(self, r):
            lines.append(r.getMessage())

    log = logging.getLogger("rcvpose.test-status")
    log.addHandler(H())
    log.setLevel(logging.INFO)
    t = [0.0]
    s = StatusSink(log, 10.0, clock=lambda: t[0])
    for i in range(100):
        t[0] = i * 0.1
        s.frame(_rec(i, latency=0.030 if i % 10 else 0.080))
    t[0] = 10.0
    s.tick()
    assert len(lines) == 1
    assert lines[0].startswith("status: 10.0 fps, latency p50/p95/p99 31/81/81 ms, ok 100")


def test_latency_percentiles_in_1_ms_bins():
    h = LatencyHistogram(max_ms=100)
    assert h.as_dict() is None
    for ms in range(1, 101):
        h.add((ms - 0.5) / 1000)
    assert h.as_dict() == {"p50": 50.0, "p95": 95.0, "p99": 99.0}
    h.add(7.0)  # beyond the last bin: counted there
    assert h.percentile(100) == 101.0


def test_logs_carry_journald_priorities_under_systemd(tmp_path, monkeypatch):
    f = open(tmp_path / "journal", "w")
    st = os.fstat(f.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    log = logs.setup("info", f)
    log.getChild("run").warning("frame failed: x")
    log.getChild("run").debug("hidden")
    f.close()
    assert (tmp_path / "journal").read_text() == "<4>rcvpose.run: frame failed: x\n"
    monkeypatch.delenv("JOURNAL_STREAM")
    assert not logs.under_journald(sys.stderr)
