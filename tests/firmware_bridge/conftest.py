"""Fixtures for the serial link tests: the built C decoder and a pty cable."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_bridge.pty_link import DECODER_PATH, PtyLink

C_DIR = DECODER_PATH.parent


@pytest.fixture(scope="session")
def decoder_bin() -> Path:
    """firmware_bridge/c/pose_decoder, built by its Makefile (-Wall -Wextra -Werror)."""
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.fail("make and cc are required to build firmware_bridge/c")
    res = subprocess.run(["make", "-s", "-C", str(C_DIR), "pose_decoder"], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return DECODER_PATH


@pytest.fixture(scope="session")
def quat_check_bin() -> Path:
    """firmware_bridge/c/quat_check: rcvl_quat_norm_ok on raw float32 quaternions."""
    res = subprocess.run(["make", "-s", "-C", str(C_DIR), "quat_check"], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return C_DIR / "quat_check"


@pytest.fixture
def link(decoder_bin):
    """A pty cable with the C decoder on the controller end."""
    lk = PtyLink(decoder_path=decoder_bin)
    yield lk
    lk.close()
