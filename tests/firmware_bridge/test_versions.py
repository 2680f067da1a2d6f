"""Protocol versions (PROTOCOL.md section 6).

Version 3 receivers (Python Decoder, rcvlink.h) refuse version 1 and 2 frames as bad_version.
A controller still running version 1 or 2 is the frozen parser of that version,
tests/firmware_bridge/v1/rcvlink_v1.h or v2/rcvlink_v2.h (rcvlink.h as released), built here
with frozen_decode.c: it refuses every version 3 frame, a POSE as bad_too_long (64 encoded bytes,
more than v1's 62 or v2's 63, refused before its CRC), everything else as bad_version, and keeps
decoding after them.
"""
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_bridge import protocol as P
from firmware_bridge.cobs import cobs_decode
from firmware_bridge.vector_set import FROZEN_MESSAGES, OLD_MAX_ENCODED, load, old_decoder_verdict

HERE = Path(__file__).resolve().parent
MESSAGES = load("messages.json")
OLD_MESSAGES = {k: load(name) for k, name in FROZEN_MESSAGES.items()}
OLD = sorted(FROZEN_MESSAGES)  # 1, 2


@pytest.fixture(scope="module")
def frozen_decode(tmp_path_factory):
    """frozen_decode(version)(bytes) -> (one verdict per non-empty frame, (frames_ok, frames_bad))."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("a C compiler is required (as for firmware_bridge/c)")
    exes = {}

    def build(version: int) -> Path:
        if version not in exes:
            exe = tmp_path_factory.mktemp(f"v{version}") / "frozen_decode"
            res = subprocess.run([cc, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off",
                                  f'-DFROZEN_HEADER="rcvlink_v{version}.h"', "-I", str(HERE / f"v{version}"),
                                  "-o", str(exe), str(HERE / "frozen_decode.c")],
                                 capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, res.stderr
            exes[version] = exe
        return exes[version]

    def for_version(version: int):
        exe = build(version)

        def run(data: bytes):
            out = subprocess.run([str(exe)], input=data, capture_output=True, timeout=30, check=True)
            lines = out.stdout.decode().splitlines()
            assert lines[-1].startswith("counters ")
            ok, bad = map(int, lines[-1].split()[1:])
            return lines[:-1], (ok, bad)

        return run

    return for_version


def frames(vectors) -> bytes:
    return b"".join(bytes.fromhex(v["hex"]) for v in vectors)


def test_the_frozen_parsers_are_versions_1_and_2():
    v1 = (HERE / "v1" / "rcvlink_v1.h").read_text()
    assert "#define RCVL_VERSION 1u" in v1 and "#define RCVL_MAX_ENCODED 62u" in v1
    assert "case RCVL_POSE: return 49;" in v1 and "uint8_t frame;" not in v1 and "RCVL_FRAME_CAMERA" not in v1
    v2 = (HERE / "v2" / "rcvlink_v2.h").read_text()
    assert "#define RCVL_VERSION 2u" in v2 and "#define RCVL_MAX_ENCODED 63u" in v2
    assert "case RCVL_POSE: return 50;" in v2 and "case RCVL_STATUS: return 17;" in v2 and "instance" not in v2
    assert OLD_MAX_ENCODED == {1: 62, 2: 63} and MESSAGES["protocol_version"] == P.VERSION == 3
    assert {k: m["protocol_version"] for k, m in OLD_MESSAGES.items()} == {1: 1, 2: 2}


@pytest.mark.parametrize("version", OLD)
def test_each_frozen_parser_decodes_its_own_vectors(frozen_decode, version):
    vectors = OLD_MESSAGES[version]["vectors"]
    verdicts, (ok, bad) = frozen_decode(version)(frames(vectors))
    assert ok == len(vectors) and bad == 0
    assert [int(line.split()[2]) for line in verdicts] == [v["message"]["seq"] for v in vectors]


@pytest.mark.parametrize("version", OLD)
def test_an_older_controller_refuses_every_version_3_frame(frozen_decode, version):
    """Each messages.json vector's recorded v1_decoder / v2_decoder verdict is what that parser does."""
    vectors = MESSAGES["vectors"]
    verdicts, (ok, bad) = frozen_decode(version)(frames(vectors))
    key = f"v{version}_decoder"
    assert ok == 0 and bad == len(vectors)
    assert verdicts == [v[key] for v in vectors]
    for v in vectors:
        frame = bytes.fromhex(v["hex"])
        assert v[key] == old_decoder_verdict(frame, version)
        # the rule in words: a POSE grew past the old length limit, everything else is refused by its version byte
        want = "bad_too_long" if v["message"]["type"] == "POSE" else "bad_version"
        assert v[key] == want, v["name"]
        assert (len(frame) == P.MAX_FRAME) == (want == "bad_too_long")


@pytest.mark.parametrize("version", OLD)
def test_an_older_controller_keeps_decoding_after_version_3_frames(frozen_decode, version):
    """Mixed traffic (a v3 host, then an older one on the same line): the older frames after the v3 ones decode."""
    new, old = frames(MESSAGES["vectors"]), frames(OLD_MESSAGES[version]["vectors"])
    n_old = len(OLD_MESSAGES[version]["vectors"])
    verdicts, (ok, bad) = frozen_decode(version)(new + old + new[:200] + old)
    assert ok == 2 * n_old
    assert bad >= len(MESSAGES["vectors"]) + 1
    assert all(line.startswith("ok ") for line in verdicts[-n_old:])


def test_a_version_2_controller_never_sees_an_instance():
    """Several instances of one object from a v3 host: a v2 controller delivers none of them (no pose is
    taken for another instance's), counting the POSEs as bad_too_long and the STATUS as bad_version."""
    inst = [v for v in MESSAGES["vectors"] if v["name"].startswith(("pose_obj5_instance_", "status_obj5_instance_"))]
    assert [v["message"]["instance"] for v in inst] == [0, 1, 2, 3]
    assert [v["v2_decoder"] for v in inst] == ["bad_too_long"] * 3 + ["bad_version"]


def test_version_3_decoder_refuses_every_older_frame():
    """The frozen v1 and v2 vectors through the Python decoder: bad_version each, nothing delivered, resumes after."""
    for version, old in OLD_MESSAGES.items():
        for v in old["vectors"]:
            d = P.Decoder()
            after = P.encode(P.Ping(3, seq=3))
            assert d.feed(bytes.fromhex(v["hex"]) + after) == [P.Ping(3, seq=3)], v["name"]
            assert d.counters["bad_version"] == d.frames_bad == 1, (v["name"], d.last_error)
            assert f"version {version}, this decoder speaks 3 only" in d.last_error


@pytest.mark.parametrize("old, new, added", [
    (1, 2, {"POSE": "frame"}),
    (2, 3, {"POSE": "instance", "STATUS": "instance"}),
])
def test_consecutive_versions_differ_only_where_the_protocol_changed(old, new, added):
    """Same messages, both versions: the header's version byte and, for the messages that gained a field,
    one more payload byte (the field, appended after the others)."""
    a = {v["name"]: v for v in OLD_MESSAGES[old]["vectors"]}
    b_vectors = (OLD_MESSAGES[new] if new in OLD_MESSAGES else MESSAGES)["vectors"]
    common = [v for v in b_vectors if v["name"] in a]
    assert len(common) >= 15
    for v in common:
        b1 = cobs_decode(bytes.fromhex(a[v["name"]]["hex"]).strip(b"\x00"))
        b2 = cobs_decode(bytes.fromhex(v["hex"]).strip(b"\x00"))
        assert (b1[0], b2[0]) == (old, new)
        field = added.get(v["message"]["type"])
        if field:
            assert len(b2) == len(b1) + 1 and b2[1:-5] == b1[1:-4] and b2[-5] == v["message"][field], v["name"]
        else:
            assert len(b2) == len(b1) and b2[1:-4] == b1[1:-4], v["name"]
        assert {k: x for k, x in v["message"].items() if k != field} == a[v["name"]]["message"]
