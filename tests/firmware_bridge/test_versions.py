"""Protocol versions (PROTOCOL.md section 6).

Version 2 receivers (Python Decoder, rcvlink.h) refuse version 1 frames as bad_version.
A controller still running version 1 is the frozen v1 parser, tests/firmware_bridge/v1/
rcvlink_v1.h (rcvlink.h as released for v1), built here: it refuses every version 2
frame, a POSE as bad_too_long (63 encoded bytes, one more than v1 allows, refused
before its CRC), everything else as bad_version, and keeps decoding after them.
"""
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_bridge import protocol as P
from firmware_bridge.cobs import cobs_decode
from firmware_bridge.vector_set import V1_MAX_ENCODED, load, v1_decoder_verdict

V1_DIR = Path(__file__).resolve().parent / "v1"
MESSAGES = load("messages.json")
V1_MESSAGES = load("v1_messages.json")


@pytest.fixture(scope="module")
def v1_decode(tmp_path_factory):
    """Run the frozen v1 parser on bytes: (one verdict per non-empty frame, (frames_ok, frames_bad))."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("a C compiler is required (as for firmware_bridge/c)")
    exe = tmp_path_factory.mktemp("v1") / "v1_decode"
    res = subprocess.run([cc, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off",
                          "-I", str(V1_DIR), "-o", str(exe), str(V1_DIR / "v1_decode.c")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr

    def run(data: bytes):
        out = subprocess.run([str(exe)], input=data, capture_output=True, timeout=30, check=True)
        lines = out.stdout.decode().splitlines()
        assert lines[-1].startswith("counters ")
        ok, bad = map(int, lines[-1].split()[1:])
        return lines[:-1], (ok, bad)

    return run


def test_the_frozen_parser_is_version_1():
    src = (V1_DIR / "rcvlink_v1.h").read_text()
    assert "#define RCVL_VERSION 1u" in src and "#define RCVL_MAX_ENCODED 62u" in src
    assert "case RCVL_POSE: return 49;" in src and "uint8_t frame;" not in src and "RCVL_FRAME_CAMERA" not in src
    assert V1_MAX_ENCODED == 62 and V1_MESSAGES["protocol_version"] == 1 and MESSAGES["protocol_version"] == 2


def test_the_frozen_parser_decodes_the_version_1_vectors(v1_decode):
    vectors = V1_MESSAGES["vectors"]
    verdicts, (ok, bad) = v1_decode(b"".join(bytes.fromhex(v["hex"]) for v in vectors))
    assert ok == len(vectors) and bad == 0
    assert [int(line.split()[2]) for line in verdicts] == [v["message"]["seq"] for v in vectors]


def test_a_version_1_controller_refuses_every_version_2_frame(v1_decode):
    """Each messages.json vector's recorded v1_decoder verdict is what the v1 parser does."""
    vectors = MESSAGES["vectors"]
    verdicts, (ok, bad) = v1_decode(b"".join(bytes.fromhex(v["hex"]) for v in vectors))
    assert ok == 0 and bad == len(vectors)
    assert verdicts == [v["v1_decoder"] for v in vectors]
    for v in vectors:
        frame = bytes.fromhex(v["hex"])
        assert v["v1_decoder"] == v1_decoder_verdict(frame)
        # the rule in words: a POSE grew past v1's length limit, everything else is refused by its version byte
        want = "bad_too_long" if v["message"]["type"] == "POSE" else "bad_version"
        assert v["v1_decoder"] == want, v["name"]
        assert (len(frame) == P.MAX_FRAME) == (want == "bad_too_long")


def test_a_version_1_controller_keeps_decoding_after_version_2_frames(v1_decode):
    """Mixed traffic (a v2 host, then a v1 one on the same line): the v1 frames after the v2 ones decode."""
    v2 = b"".join(bytes.fromhex(v["hex"]) for v in MESSAGES["vectors"])
    v1 = b"".join(bytes.fromhex(v["hex"]) for v in V1_MESSAGES["vectors"])
    verdicts, (ok, bad) = v1_decode(v2 + v1 + v2[:200] + v1)
    assert ok == 2 * len(V1_MESSAGES["vectors"])
    assert bad >= len(MESSAGES["vectors"]) + 1
    assert all(line.startswith("ok ") for line in verdicts[-len(V1_MESSAGES["vectors"]):])


def test_version_2_decoder_refuses_every_version_1_frame():
    """The frozen v1 vectors through the Python decoder: bad_version each, nothing delivered, resumes after."""
    for v in V1_MESSAGES["vectors"]:
        d = P.Decoder()
        after = P.encode(P.Ping(3, seq=3))
        assert d.feed(bytes.fromhex(v["hex"]) + after) == [P.Ping(3, seq=3)], v["name"]
        assert d.counters["bad_version"] == d.frames_bad == 1, (v["name"], d.last_error)
        assert "version 1, this decoder speaks 2 only" in d.last_error


def test_version_1_and_2_frames_differ_only_where_the_protocol_changed():
    """Same messages, both versions: the header's version byte and, for POSE, one more payload byte (frame)."""
    v1 = {v["name"]: v for v in V1_MESSAGES["vectors"]}
    for v in MESSAGES["vectors"]:
        if v["name"] not in v1:
            continue
        b1 = cobs_decode(bytes.fromhex(v1[v["name"]]["hex"]).strip(b"\x00"))
        b2 = cobs_decode(bytes.fromhex(v["hex"]).strip(b"\x00"))
        assert (b1[0], b2[0]) == (1, 2)
        if v["message"]["type"] == "POSE":
            assert len(b2) == len(b1) + 1 and b2[1:-5] == b1[1:-4] and b2[-5] == v["message"]["frame"]
        else:
            assert len(b2) == len(b1) and b2[1:-4] == b1[1:-4]
        assert {k: x for k, x in v["message"].items() if k != "frame"} == v1[v["name"]]["message"]
