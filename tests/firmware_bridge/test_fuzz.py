"""Fuzzing: hypothesis on the Python decoder, libFuzzer (clang) on the C parser.

Longer runs: make -C firmware_bridge/c fuzz FUZZ_SECONDS=600, or
FB_FUZZ_SECONDS=600 FB_FUZZ_EXAMPLES=20000 pytest tests/firmware_bridge/test_fuzz.py.
"""
import math
import os
import shlex
import shutil
import subprocess

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from firmware_bridge import protocol as P
from firmware_bridge.pty_link import DECODER_PATH
from firmware_bridge.vector_set import load

C_DIR = DECODER_PATH.parent
FUZZ_SECONDS = int(os.environ.get("FB_FUZZ_SECONDS", "3"))
REPLAY_MUTATIONS = int(os.environ.get("FB_FUZZ_REPLAY_MUTATIONS", "2000"))  # per seed, fuzz_replay (any cc)
EXAMPLES = int(os.environ.get("FB_FUZZ_EXAMPLES", "300"))  # hypothesis examples per fuzz test

u = lambda bits: st.integers(0, 2**bits - 1)  # noqa: E731
obj_id = st.integers(P.MIN_SENT_OBJ_ID, 2**16 - 1)  # what a sender may send
instance = st.integers(0, P.MAX_INSTANCE)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
rate = st.floats(0, 1e4, width=32)


@st.composite
def unit_quats(draw):
    v = draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4))
    n = math.sqrt(sum(x * x for x in v))
    return (1.0, 0.0, 0.0, 0.0) if n < 1e-3 else tuple(x / n for x in v)


header = dict(seq=u(16), timestamp_us=u(32))
messages = st.one_of(
    st.builds(P.Pose, obj_id, st.sampled_from(P.Status), st.floats(0, 1), u(32), u(64), u(32),
              st.tuples(f32, f32, f32), unit_quats(), st.sampled_from(P.TargetFrame), instance, **header),
    st.builds(P.ObjectStatus, obj_id, st.sampled_from(P.Status), st.floats(0, 1), u(32), u(64), instance, **header),
    st.builds(P.Heartbeat, st.sampled_from(P.LinkState), u(16), rate, rate, u(32), **header),
    st.builds(P.Pong, u(32), u(32), **header),
    st.builds(P.Ping, u(32), **header),
    st.builds(P.SetRate, rate, **header),
    st.builds(P.SelectObjects, st.lists(u(16), max_size=24).map(tuple), **header),
)


def check_decoder_invariants(d: P.Decoder, out: list, n_bytes: int) -> None:
    assert d.counters["bytes"] == n_bytes
    assert d.frames_ok == len(out)
    assert d.frames_bad == sum(d.counters[r] for r in P.BAD_REASONS)
    assert len(d._buf) <= P.MAX_ENCODED
    for m in out:
        P.validate(m)  # everything delivered obeys the field rules
        assert P.decode(P.encode(m)) == m


@given(messages)
def test_any_valid_message_round_trips_in_max_frame_bytes(msg):
    frame = P.encode(msg)
    assert len(frame) <= P.MAX_FRAME
    d = P.decode(frame)
    assert type(d) is type(msg) and d.seq == msg.seq
    assert P.encode(d) == frame  # decoding loses nothing the wire carries


@settings(max_examples=EXAMPLES, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(st.lists(st.one_of(messages.map(lambda m: (m, P.encode(m))), st.binary(max_size=80).map(lambda b: (None, b))),
                max_size=12),
       st.lists(st.integers(1, 70), min_size=1, max_size=8))
def test_decoder_never_raises_on_any_stream(parts, chunks):
    data = b"".join(b for _, b in parts)
    d = P.Decoder()
    out, i, k = [], 0, 0
    while i < len(data):
        n = chunks[k % len(chunks)]
        out += d.feed(data[i:i + n])
        i, k = i + n, k + 1
    check_decoder_invariants(d, out, len(data))
    # every encoded message came out, in order, whatever garbage surrounds it
    sent = [P.decode(b) for m, b in parts if m is not None]
    it = iter(out)
    assert all(any(m == o for o in it) for m in sent)


@settings(max_examples=EXAMPLES, deadline=None)
@given(messages, st.lists(st.tuples(st.sampled_from(["flip", "drop", "insert"]), st.integers(1, 62),
                                    st.integers(0, 255)), min_size=1, max_size=4))
def test_damaged_frame_is_never_accepted_as_something_else(msg, edits):
    frame = bytearray(P.encode(msg))
    for op, pos, val in edits:
        pos = 1 + pos % max(len(frame) - 2, 1)
        if op == "flip":
            frame[pos] ^= 1 << (val % 8)
        elif op == "drop" and len(frame) > 3:
            del frame[pos]
        else:
            frame.insert(pos, val)
    d = P.Decoder()
    out = d.feed(bytes(frame) + P.encode(msg))
    check_decoder_invariants(d, out, len(frame) + len(P.encode(msg)))
    wire = P.decode(P.encode(msg))  # msg as the wire rounds it
    assert out[-1] == wire  # resynchronised on the intact copy
    assert all(m == wire for m in out)  # a damaged frame is refused (or was damaged back to itself)


@pytest.mark.slow
def test_c_fuzz_target_replayed_without_libfuzzer(tmp_path):
    """fuzz_parser.c's invariants with any C compiler (gcc + ASan + UBSan): fuzz_replay.c feeds it every
    vector and FB_FUZZ_REPLAY_MUTATIONS (default 2000) deterministic mutations of each."""
    exe = tmp_path / "fuzz_replay"
    res = subprocess.run(["make", "-s", "-C", str(C_DIR), f"BUILD={tmp_path}", str(exe)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    corpus = tmp_path / "corpus"
    subprocess.run(["python3", str(C_DIR / "gen_vectors.py"), str(C_DIR.parent / "vectors"), "--corpus", str(corpus)],
                   check=True)
    seeds = sorted(str(p) for p in corpus.iterdir())
    run = subprocess.run([str(exe), "-m", str(REPLAY_MUTATIONS), *seeds], capture_output=True, text=True, timeout=600)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]
    assert "runtime error" not in log and "AddressSanitizer" not in log
    assert f"fuzz_replay: ok {len(seeds) * (REPLAY_MUTATIONS + 1)} inputs" in run.stdout


def test_c_parser_libfuzzer_bounded_run(tmp_path):
    """libFuzzer + ASan + UBSan on rcvl_parse_byte for FB_FUZZ_SECONDS (default 3) seconds."""
    if shutil.which("clang") is None:
        pytest.skip("clang not installed (apt-get install -y clang; .ci/run does it): libFuzzer run skipped")
    exe = tmp_path / "fuzz_parser"
    res = subprocess.run(["make", "-s", "-C", str(C_DIR), f"BUILD={tmp_path}", str(exe)], capture_output=True, text=True)
    if res.returncode != 0 and "fuzzer" in res.stderr and "cannot find" in res.stderr:
        pytest.skip(f"clang has no libFuzzer runtime: {res.stderr.strip()[-200:]}")
    assert res.returncode == 0, res.stderr
    corpus = tmp_path / "corpus"
    subprocess.run(["python3", str(C_DIR / "gen_vectors.py"), str(C_DIR.parent / "vectors"), "--corpus", str(corpus)],
                   check=True)
    names = ("messages.json", "rejected.json", "streams.json", "quat_edge.json", "v1_messages.json", "v2_messages.json")
    raw = [p for p in corpus.iterdir() if not p.name.endswith("-bodies")]
    assert len(raw) == sum(len(load(n)["vectors"]) for n in names)  # one raw seed per vector, and body seeds
    # libFuzzer's rss limit reads ru_maxrss, which a child inherits across exec from its parent (this
    # pytest process, often > 2 GB after the export tests): a shell that forks the fuzzer starts it afresh
    cmd = shlex.join([str(exe), f"-max_total_time={FUZZ_SECONDS}", "-print_final_stats=1", "-max_len=2048",
                      str(corpus)])
    run = subprocess.run(["sh", "-c", f"{cmd}; exit $?"], capture_output=True, text=True, timeout=FUZZ_SECONDS + 120)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]
    assert "runtime error" not in log and "ERROR: AddressSanitizer" not in log and "deadly signal" not in log
    execs = [line for line in log.splitlines() if line.startswith("stat::number_of_executed_units")]
    assert execs and int(execs[0].split(":")[-1]) > 1000, log[-2000:]
