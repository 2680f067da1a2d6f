"""`rcvpose-edge devices`: the listing, and a clean one-line answer when no camera is there.

The subprocess keeps DEPTHAI_PROTOCOL=usb (no network search in tests); the rest
feeds real dai.DeviceInfo objects built on the host, no device searched for.
"""
import json
import os
import subprocess
import sys
import time

import pytest

dai = pytest.importorskip("depthai")
oak = pytest.importorskip("edge.sources.oak")
devices = pytest.importorskip("edge.devices")


def _info(name, device_id, protocol, state, platform, status="X_LINK_SUCCESS"):
    return dai.DeviceInfo(name, device_id, getattr(dai.XLinkDeviceState, state), getattr(dai.XLinkProtocol, protocol),
                          getattr(dai.XLinkPlatform, platform), getattr(dai.XLinkError_t, status))


USB = _info("1.2.4", "14442C10D13EABCE00", "X_LINK_USB_VSC", "X_LINK_UNBOOTED", "X_LINK_MYRIAD_X")
POE = _info("192.168.1.44", "19443010A1B2C3D400", "X_LINK_TCP_IP", "X_LINK_BOOTLOADER", "X_LINK_MYRIAD_X")
OAK4 = _info("10.0.0.9", "2a1b3c4d", "X_LINK_TCP_IP", "X_LINK_BOOTED", "X_LINK_RVC4")


def _our_lines(stderr: str) -> list[str]:
    """stderr without depthai's own log lines ("[date] [depthai] [warning] ...")."""
    return [ln for ln in stderr.splitlines() if ln.strip() and "[depthai]" not in ln]


def test_no_camera_is_one_line_and_exit_3_quickly():
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "edge.cli", "devices"], capture_output=True, text=True, env=env,
                       timeout=60)
    assert time.perf_counter() - t0 < 10
    assert p.returncode == 3, p.stderr
    lines = _our_lines(p.stderr)
    assert len(lines) == 1 and lines[0].startswith("rcvpose-edge devices: no OAK camera found"), p.stderr
    assert "USB only" in lines[0] and "Traceback" not in p.stderr
    assert _our_lines(p.stdout) == []  # depthai's own log lines go to stdout


def test_no_camera_in_json_is_an_empty_list():
    env = {k: v for k, v in os.environ.items() if k != "DEPTHAI_LEVEL"}
    env.update(DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    p = subprocess.run([sys.executable, "-m", "edge.cli", "devices", "--json"], capture_output=True, text=True,
                       env=env, timeout=60)
    assert p.returncode == 3 and json.loads(p.stdout) == []  # parseable: no depthai warning mixed in
    assert len(_our_lines(p.stderr)) == 1


def test_describe_device_in_words():
    assert oak.describe_device(USB) == {"id": "14442C10D13EABCE00", "name": "1.2.4", "protocol": "USB",
                                        "state": "available", "platform": "RVC2", "status": "ok"}
    d = oak.describe_device(OAK4)
    assert (d["protocol"], d["state"], d["platform"]) == ("PoE/TCP", "in use", "RVC4")
    assert oak.describe_device(POE)["state"] == "available (bootloader)"


def test_listing(monkeypatch, capsys):
    monkeypatch.setattr(oak, "list_devices", lambda include_in_use=True: [USB, POE, OAK4])
    assert devices.main([]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["ID", "NAME", "PROTOCOL", "STATE", "PLATFORM"]
    assert out[1].split() == ["14442C10D13EABCE00", "1.2.4", "USB", "available", "RVC2"]
    assert out[2].split()[:3] == ["19443010A1B2C3D400", "192.168.1.44", "PoE/TCP"]
    assert len(out) == 4 and "in use" in out[3]


def test_listing_shows_a_status_column_for_a_device_with_a_problem():
    bad = _info("1.1", "", "X_LINK_USB_VSC", "X_LINK_UNBOOTED", "X_LINK_MYRIAD_X", "X_LINK_INSUFFICIENT_PERMISSIONS")
    table = devices.format_table([oak.describe_device(USB), oak.describe_device(bad)])
    head, ok, perm = table.splitlines()
    assert head.split()[-1] == "STATUS" and ok.split()[-1] == "ok"
    assert perm.split()[0] == "-" and perm.endswith("X_LINK_INSUFFICIENT_PERMISSIONS")


def test_json_listing(monkeypatch, capsys):
    monkeypatch.setattr(oak, "list_devices", lambda include_in_use=True: [POE])
    assert devices.main(["--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["id"] == "19443010A1B2C3D400" and row["name"] == "192.168.1.44" and row["protocol"] == "PoE/TCP"


def test_empty_listing_says_so(monkeypatch, capsys):
    monkeypatch.setattr(oak, "list_devices", lambda include_in_use=True: [])
    assert devices.main([]) == 3
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "no OAK camera found (searched" in err


def test_a_search_error_is_one_line(monkeypatch, capsys):
    def fail(include_in_use=True):
        raise oak.OakError("no OAK camera found: searching USB only (DEPTHAI_PROTOCOL=usb) failed: status 12")

    monkeypatch.setattr(oak, "list_devices", fail)
    assert devices.main(["--json"]) == 3
    out, err = capsys.readouterr()
    assert json.loads(out) == [] and err.count("\n") == 1 and "searching USB only" in err


def test_xlink_status_is_named():
    msg = oak.xlink_reason("Couldn't retrieve all connected devices - status 12")
    assert "X_LINK_INIT_USB_ERROR" in msg and "/dev/bus/usb" in msg
    assert oak.xlink_reason("something else") == "something else"
