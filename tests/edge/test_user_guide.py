"""docs/user-guide.md: the commands marked (tested) run, and its controller example in C
compiles against rcvlink.h and acts on real frames from the Python codec."""
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
GUIDE = (ROOT / "docs" / "user-guide.md").read_text()


def _tested_commands() -> list[str]:
    return [line.split("#")[0].strip() for line in GUIDE.splitlines()
            if line.startswith("rcvpose-edge ") and "# (tested)" in line]


def test_the_guide_marks_commands_as_tested():
    assert len(_tested_commands()) >= 2


@pytest.mark.parametrize("command", _tested_commands())
def test_a_tested_command_of_the_guide_runs(command):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    args = shlex.split(command)[1:]
    p = subprocess.run([sys.executable, "-m", "edge.cli", *args], capture_output=True, text=True, env=env,
                       timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")
def test_the_controller_example_compiles_and_acts_on_ok_poses(tmp_path):
    from firmware_bridge import protocol as P
    from firmware_bridge.transform import pose_from_rt

    example = re.search(r"```c\n(.*?)```", GUIDE, re.S).group(1)
    frames = b"".join(P.encode(pose_from_rt(7, np.eye(3), [0.1, -0.2, 0.8], status=s, confidence=0.9,
                                            frame_seq=i, capture_ts_us=1000 + i, latency_us=40000))
                      for i, s in enumerate([P.Status.OK, P.Status.LOW_CONFIDENCE, P.Status.OK]))
    frames += b"\x00\x13\x37garbage\x00"  # a refused frame: counted, not acted on
    main = "\n".join([
        "#include <stdio.h>",
        "static int n_ok;",
        "void on_pose(const rcvl_pose_t *p) { n_ok++; printf(\"obj %u t %.3f %.3f %.3f\\n\", "
        "(unsigned)p->obj_id, p->t[0], p->t[1], p->t[2]); }",
        f"static const unsigned char bytes[] = {{{', '.join(str(b) for b in frames)}}};",
        "int main(void) { serial_setup(); for (size_t i = 0; i < sizeof bytes; i++) serial_byte(bytes[i]);",
        "  printf(\"ok %d bad %u\\n\", n_ok, (unsigned)parser.counters.frames_bad); return 0; }",
    ])
    src = tmp_path / "controller.c"
    src.write_text(example + "\n" + main + "\n")
    exe = tmp_path / "controller"
    cc = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-I", str(ROOT / "firmware_bridge" / "c"),
                         str(src), "-o", str(exe)], capture_output=True, text=True, timeout=60)
    assert cc.returncode == 0, cc.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=10).stdout.splitlines()
    assert out[-1] == "ok 2 bad 1"
    assert out[0] == "obj 7 t 0.100 -0.200 0.800"
