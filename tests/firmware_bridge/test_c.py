"""The C side: build, unit tests under ASan/UBSan, pose_decoder on the shared vectors."""
import json
import os
import re
import signal
import struct
import subprocess
import time

import numpy as np

from firmware_bridge import protocol as P
from firmware_bridge.vector_set import FROZEN_MESSAGES, _raw_frame, load
from firmware_bridge.pty_link import DECODER_PATH

C_DIR = DECODER_PATH.parent


def run_decoder(decoder_bin, data: bytes, *args, timeout=10):
    res = subprocess.run([str(decoder_bin), *args], input=data, capture_output=True, timeout=timeout)
    assert res.returncode == 0, res.stderr.decode()
    lines = [json.loads(line) for line in res.stdout.decode().splitlines()]
    assert lines and lines[-1]["type"] == "COUNTERS"
    return lines[:-1], lines[-1]


def same_fields(c: dict, py: dict) -> bool:
    """C prints float32 with 9 significant digits: compare floats after float32 rounding."""
    if c.keys() != py.keys():
        return False
    for k, v in py.items():
        if k in ("t", "q", "rate_limit_hz", "pose_rate_hz", "rate_hz"):
            if not np.array_equal(np.float32(c[k]), np.float32(v)):
                return False
        elif c[k] != v:
            return False
    return True


def test_makefile_builds_with_warnings_as_errors(decoder_bin):
    text = (C_DIR / "Makefile").read_text()
    assert "-Wall -Wextra -Werror" in text and "-std=c99" in text
    assert decoder_bin.exists() and os.access(decoder_bin, os.X_OK)


def test_header_is_malloc_free_c99():
    src = (C_DIR / "rcvlink.h").read_text()
    includes = set(re.findall(r"#include\s*<([^>]+)>", src))
    assert includes == {"stddef.h", "stdint.h", "string.h"}
    for banned in ("malloc", "calloc", "realloc", "free", "printf"):
        assert not re.search(rf"\b{banned}\s*\(", src), banned


def test_c_unit_tests_with_sanitizers(tmp_path):
    """`make check`: test_rcvlink.c against the vectors, then the fuzz target replayed on the vectors and
    mutations of them (fuzz_replay.c: no libFuzzer needed), both built with -fsanitize=address,undefined."""
    assert "-fsanitize=address,undefined -fno-sanitize-recover=all" in (C_DIR / "Makefile").read_text()
    res = subprocess.run(["make", "-s", "-C", str(C_DIR), "check", f"BUILD={tmp_path}"], capture_output=True,
                         text=True, timeout=180)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert (tmp_path / "test_rcvlink").exists()
    assert "ok " in res.stdout and "FAIL" not in res.stdout
    assert re.search(r"fuzz_replay: ok \d{4,} inputs", res.stdout), res.stdout[-2000:]
    assert "runtime error" not in res.stderr and "AddressSanitizer" not in res.stderr


def test_pose_decoder_decodes_every_message_vector(decoder_bin):
    vectors = load("messages.json")["vectors"]
    data = b"".join(bytes.fromhex(v["hex"]) for v in vectors)
    msgs, counters = run_decoder(decoder_bin, data)
    assert len(msgs) == len(vectors)
    for got, v in zip(msgs, vectors):
        assert same_fields(got, v["message"]), (v["name"], got)
    assert counters["frames_ok"] == len(vectors) and counters["frames_bad"] == 0
    assert counters["bytes"] == len(data) and counters["exit"] == "eof"


def test_pose_decoder_prints_the_frame_of_a_pose(decoder_bin):
    data = b"".join(P.encode(P.Pose(i + 1, frame=f, t=(0.0, 0.0, 0.5))) for i, f in enumerate(P.TargetFrame))
    msgs, _ = run_decoder(decoder_bin, data)
    assert [(m["obj_id"], m["frame"]) for m in msgs] == [(1, 0), (2, 1)]


def test_pose_decoder_tells_the_instances_of_one_object_apart(decoder_bin):
    """Stream vector instances_of_one_object through the C decoder: instances 0, 1, 2 (POSE) and 3 (STATUS) of
    obj_id 5 in camera frame 2000, each with its own fields; the v2 POSE and the damaged copy between refused."""
    v = next(v for v in load("streams.json")["vectors"] if v["name"] == "instances_of_one_object")
    msgs, counters = run_decoder(decoder_bin, bytes.fromhex(v["hex"]))
    assert [(m["type"], m["obj_id"], m["frame_seq"], m["instance"]) for m in msgs] == \
        [("POSE", 5, 2000, 0), ("POSE", 5, 2000, 1), ("POSE", 5, 2000, 2), ("STATUS", 5, 2000, 3)]
    assert all(same_fields(got, want) for got, want in zip(msgs, v["messages"]))
    assert {k: counters[k] for k in v["counters"]} == v["counters"]
    assert counters["bad_version"] == counters["bad_crc"] == 1


def test_pose_decoder_on_every_instance_number(decoder_bin):
    """Instances 0..254 of one object in one camera frame all come out; instance 255 (CRC correct) is bad_value."""
    sent = [P.Pose(5, frame_seq=7, t=(0.001 * i, 0.0, 0.5), instance=i, seq=i) for i in range(P.MAX_INSTANCE + 1)]
    reserved = _raw_frame(P.VERSION, P.MsgType.POSE, 999, 0, struct.pack(
        P.Pose.FORMAT, 5, 0, 65535, 7, 0, 0, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0, 255))
    msgs, counters = run_decoder(decoder_bin, b"".join(P.encode(m) for m in sent) + reserved + P.encode(sent[3]))
    assert [m["instance"] for m in msgs] == [*range(P.MAX_INSTANCE + 1), 3]
    assert all(same_fields(got, P.message_fields(want)) for got, want in zip(msgs, sent))
    assert counters["bad_value"] == counters["frames_bad"] == 1


def test_pose_decoder_refuses_every_version_1_and_2_frame(decoder_bin):
    """The frozen v1 and v2 vectors (vectors/v1_messages.json, v2_messages.json): bad_version, one each,
    nothing delivered (a v2 POSE, 63 encoded bytes, fits the v3 length limit: its version byte decides)."""
    for version, name in FROZEN_MESSAGES.items():
        vectors = load(name)["vectors"]
        assert load(name)["protocol_version"] == version and len(vectors) >= 10
        msgs, counters = run_decoder(decoder_bin, b"".join(bytes.fromhex(v["hex"]) for v in vectors))
        assert msgs == []
        assert counters["bad_version"] == counters["frames_bad"] == len(vectors) and counters["frames_ok"] == 0


def test_pose_decoder_refuses_every_rejected_vector(decoder_bin):
    for v in load("rejected.json")["vectors"]:
        msgs, counters = run_decoder(decoder_bin, bytes.fromhex(v["hex"]))
        assert msgs == [], v["name"]
        assert counters["frames_bad"] == 1 and counters[v["reason"]] == 1, (v["name"], counters)


def test_pose_decoder_streams(decoder_bin):
    for v in load("streams.json")["vectors"]:
        msgs, counters = run_decoder(decoder_bin, bytes.fromhex(v["hex"]))
        assert [m["seq"] for m in msgs] == v["seqs"], v["name"]
        assert len(msgs) == len(v["messages"]) and all(map(same_fields, msgs, v["messages"])), v["name"]
        assert {k: counters[k] for k in v["counters"]} == v["counters"], v["name"]


def test_pose_decoder_counter_names_match_python(decoder_bin):
    _, counters = run_decoder(decoder_bin, b"")
    assert set(counters) - {"type", "exit"} == set(P.Decoder().counters)


def test_pose_decoder_max_frames(decoder_bin):
    data = b"".join(P.encode(P.Ping(i, seq=i)) for i in range(10))
    msgs, counters = run_decoder(decoder_bin, data, "--max-frames", "3")
    assert [m["seq"] for m in msgs] == [0, 1, 2] and counters["exit"] == "max_frames"


def test_pose_decoder_idle_exit_and_sigterm(decoder_bin):
    r, w = os.pipe()
    p = subprocess.Popen([str(decoder_bin), "--idle-exit", "0.3"], stdin=r, stdout=subprocess.PIPE)
    os.close(r)
    os.write(w, P.encode(P.Ping(5, seq=5)))
    out, _ = p.communicate(timeout=10)
    os.close(w)
    lines = [json.loads(x) for x in out.decode().splitlines()]
    assert p.returncode == 0 and lines[0]["nonce"] == 5 and lines[-1]["exit"] == "idle"

    for sig in (signal.SIGTERM, signal.SIGINT):
        r, w = os.pipe()
        p = subprocess.Popen([str(decoder_bin)], stdin=r, stdout=subprocess.PIPE)
        os.close(r)
        os.write(w, P.encode(P.Ping(6, seq=6)))
        time.sleep(0.2)
        p.send_signal(sig)
        out, _ = p.communicate(timeout=10)
        os.close(w)
        lines = [json.loads(x) for x in out.decode().splitlines()]
        assert p.returncode == 0 and lines[0]["seq"] == 6 and lines[-1]["exit"] == "signal", sig


def test_pose_decoder_reads_a_tty_path_until_hangup(decoder_bin):
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.close(slave)
    p = subprocess.Popen([str(decoder_bin), path], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(0.3)  # let it open the tty and set it raw
    frames = b"".join(P.encode(P.Pose(i, seq=i, t=(0.0, 0.0, 0.5))) for i in range(1, 21))
    os.write(master, frames)
    time.sleep(0.3)
    os.close(master)  # hang up -> EIO -> counters line
    out, err = p.communicate(timeout=10)
    lines = [json.loads(x) for x in out.decode().splitlines()]
    assert p.returncode == 0, err
    assert [m["obj_id"] for m in lines[:-1]] == list(range(1, 21))
    assert lines[-1]["frames_ok"] == 20 and lines[-1]["frames_bad"] == 0


def test_pose_decoder_bad_usage(decoder_bin):
    assert subprocess.run([str(decoder_bin), "--max-frames", "x"], capture_output=True).returncode == 2
    assert subprocess.run([str(decoder_bin), "--bogus"], capture_output=True).returncode == 2
    res = subprocess.run([str(decoder_bin), "/nonexistent/tty"], capture_output=True)
    assert res.returncode == 1 and b"cannot open" in res.stderr


def test_pose_decoder_on_the_quat_edge_vectors(decoder_bin):
    """Every POSE at the |q|^2 edge goes through the real parser: the accepted ones out, the others bad_value."""
    vectors = load("quat_edge.json")["vectors"]
    msgs, counters = run_decoder(decoder_bin, b"".join(bytes.fromhex(v["hex"]) for v in vectors))
    assert [m["frame_seq"] for m in msgs] == [i for i, v in enumerate(vectors) if v["accepted"]]
    refused = sum(not v["accepted"] for v in vectors)
    assert counters["bad_value"] == counters["frames_bad"] == refused > 0
    for m in msgs:
        assert np.array_equal(np.float32(m["q"]), np.float32(vectors[m["frame_seq"]]["q"]))


def edge_quaternions(n: int, seed: int = 0, spread: float = 3e-7) -> np.ndarray:
    """(n, 4) float32 quaternions with |q|^2 - 1 = +-0.002 + U(-spread, spread): a few ulps of the edge."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 4))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    norm2 = 1.0 + rng.choice([-2e-3, 2e-3], n) + rng.uniform(-spread, spread, n)
    return (d * np.sqrt(norm2)[:, None]).astype(np.float32)


def test_c_and_python_quat_rule_agree_on_200k_edge_quaternions(quat_check_bin):
    q = edge_quaternions(200_000)
    res = subprocess.run([str(quat_check_bin)], input=q.astype("<f4").tobytes(), capture_output=True, timeout=30)
    assert res.returncode == 0, res.stderr.decode()
    c = np.frombuffer(res.stdout, np.uint8)
    assert c.shape == (len(q),) and set(np.unique(c)) <= {0, 1}
    py = P.quat_norm_ok(q)
    assert np.array_equal(c.astype(bool), py)
    assert 0.3 < py.mean() < 0.7  # the sample straddles the edge
    # ... closely enough that a double computation would decide thousands differently
    double = np.abs((q.astype(np.float64) ** 2).sum(axis=1) - 1.0) <= 2e-3
    assert np.count_nonzero(double != py) > 1000
    # the one-quaternion path (validate, Decoder) is the same rule
    for v, ok in zip(q[:2000], py[:2000]):
        assert P.quat_norm_ok(tuple(float(x) for x in v)) == ok


def test_quat_check_refuses_a_partial_quaternion(quat_check_bin):
    one = np.array([1, 0, 0, 0], "<f4").tobytes()
    res = subprocess.run([str(quat_check_bin)], input=one + b"\0" * 4, capture_output=True, timeout=10)
    assert res.returncode == 1 and b"16-byte" in res.stderr and res.stdout == b"\1"  # the whole one still judged
