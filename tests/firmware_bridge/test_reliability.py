"""Reliability over a real pty cable (os.openpty + pyserial) into the C decoder:
1000 poses exact; injected corruption; the port vanishing and coming back."""
import dataclasses
import threading
import time

import numpy as np
import serial
from scipy.spatial.transform import Rotation

from firmware_bridge import protocol as P
from firmware_bridge.streamer import PoseStreamer
from firmware_bridge.transform import pose_from_rt

N = 1000


def random_poses(n, seed):
    rng = np.random.default_rng(seed)
    Rs = Rotation.random(n, random_state=seed).as_matrix()
    return [pose_from_rt(int(rng.integers(1, 30)), Rs[i], rng.uniform(-1, 1, 3), P.Status(int(rng.integers(0, 4))),
                         float(rng.uniform()), i, int(rng.integers(0, 2**63)), int(rng.integers(0, 2**32)))
            for i in range(n)]


def same(c: dict, py: P.Message) -> bool:
    """C JSON line == Python message (floats compared as the float32 they were on the wire)."""
    want = P.message_fields(py)
    for k, v in want.items():
        if k in ("t", "q"):
            if not np.array_equal(np.float32(c[k]), np.float32(v)):
                return False
        elif c[k] != v:
            return False
    return c.keys() == want.keys()


def test_1000_poses_through_the_streamer_decode_exactly(link):
    sent = random_poses(N, seed=1)
    s = PoseStreamer(link.port, heartbeat_hz=2.0, queue_size=N + 24).start()
    for p in sent:
        assert s.submit(p)
    got = link.wait_for(lambda m: m["type"] == "POSE", N, timeout=30)
    s.close()
    counters = link.close()
    assert len(got) == N
    for c, p in zip(got, sent):
        want = dataclasses.replace(P.decode(P.encode(p)), seq=c["seq"], timestamp_us=c["timestamp_us"])
        assert same(c, want), (c, want)
    assert counters["frames_bad"] == 0 and counters["frames_ok"] == len(link.messages)
    assert s.stats()["sent"] == N and s.stats()["dropped"] == 0


def corrupt_stream(frames, seed):
    """Damage ~15% of the frames (bit flip / dropped byte / inserted byte) and put garbage
    between ~5% of them. Returns (stream, intact indices, delimiter-only-damaged indices)."""
    rng = np.random.default_rng(seed)
    out = bytearray()
    intact, delim_only = set(), set()
    for i, f in enumerate(frames):
        f = bytearray(f)
        r = rng.random()
        if r < 0.05:  # bit flip anywhere, delimiters included
            pos = int(rng.integers(0, len(f)))
            f[pos] ^= 1 << int(rng.integers(0, 8))
            (delim_only if pos in (0, len(f) - 1) else set()).add(i)
        elif r < 0.10:  # a lost byte
            pos = int(rng.integers(0, len(f)))
            del f[pos]
            (delim_only if pos in (0, len(f)) else set()).add(i)
        elif r < 0.15:  # an extra byte inside the frame
            pos = int(rng.integers(1, len(f)))
            f.insert(pos, int(rng.integers(0, 256)))
        else:
            intact.add(i)
        out += f
        if rng.random() < 0.05:  # garbage between frames, zeros included
            out += rng.integers(0, 256, int(rng.integers(1, 150)), dtype=np.uint8).tobytes()
    return bytes(out), intact, delim_only


def test_corruption_intact_frames_all_decoded_corrupted_none_accepted(link):
    msgs = [dataclasses.replace(p, seq=i, timestamp_us=7 * i) for i, p in enumerate(random_poses(N, seed=2))]
    expected = [P.decode(P.encode(m)) for m in msgs]  # as the wire rounds them
    stream, intact, delim_only = corrupt_stream([P.encode(m) for m in msgs], seed=3)
    assert 100 < N - len(intact) < 220

    rng = np.random.default_rng(4)
    with serial.Serial(link.port, 115200, write_timeout=10) as port:  # the host end of the cable
        i = 0
        while i < len(stream):
            n = int(rng.integers(1, 300))
            port.write(stream[i:i + n])
            i += n
        port.flush()
        counters = link.close()
    decoded = [m for m in link.messages if m["type"] == "POSE"]
    seqs = [m["seq"] for m in decoded]
    assert len(set(seqs)) == len(seqs)  # nothing twice
    assert intact <= set(seqs)  # every intact frame decoded
    assert set(seqs) <= intact | delim_only  # no frame with damaged content accepted
    for m in decoded:
        assert same(m, expected[m["seq"]]), m  # and what was accepted is exactly what was sent
    assert counters["frames_ok"] == len(decoded)
    assert counters["frames_bad"] >= N - len(set(seqs)) - len(delim_only)
    assert counters["bytes"] == len(stream)

    # the Python decoder agrees with the C decoder frame for frame, counter for counter
    d = P.Decoder()
    py = [m for k in range(0, len(stream), 97) for m in d.feed(stream[k:k + 97])]
    assert [m.seq for m in py] == seqs
    assert {k: d.counters[k] for k in d.counters} == {k: counters[k] for k in d.counters}


def test_port_disappears_and_returns_producer_never_blocks(link):
    s = PoseStreamer(link.port, heartbeat_hz=10.0, queue_size=64, reconnect_min_s=0.02,
                     reconnect_max_s=0.2).start()
    worst = [0.0]
    submitted = [0]
    stop = threading.Event()

    def vision_loop():  # 200 poses/s, like a camera loop that must never stall
        i = 0
        while not stop.is_set():
            t0 = time.perf_counter()
            s.submit(P.Pose(1, P.Status.OK, 1.0, i, i, 0, (0.0, 0.0, 0.5)))
            worst[0] = max(worst[0], time.perf_counter() - t0)
            i += 1
            submitted[0] = i
            time.sleep(0.005)

    th = threading.Thread(target=vision_loop)
    th.start()
    try:
        assert link.wait_for(lambda m: m["type"] == "POSE", 20)
        link.unplug()
        time.sleep(0.8)
        mid = s.stats()
        assert not mid["connected"] and mid["disconnects"] >= 1 and mid["open_failures"] >= 1
        at_replug = submitted[0]
        link.replug()
        assert link.wait_for(lambda m: m["type"] == "POSE" and m["frame_seq"] > at_replug + 20, 1)
    finally:
        stop.set()
        th.join()
    s.close()
    st = s.stats()
    counters = link.close()
    assert worst[0] < 0.3  # the outage lasted 0.8 s; submit never waited for it (slack for a loaded CPU)
    assert st["reconnects"] >= 1 and st["dropped"] > 0  # the queue overflowed while unplugged
    frame_seqs = [m["frame_seq"] for m in link.messages if m["type"] == "POSE"]
    assert frame_seqs == sorted(set(frame_seqs))  # in order, nothing twice
    assert frame_seqs[-1] == submitted[0] - 1  # the last pose made it after the outage
    flags = [m["error_flags"] for m in link.messages if m["type"] == "HEARTBEAT"]
    assert any(f & P.ErrorFlag.LINK_RESTORED for f in flags)
    assert any(f & P.ErrorFlag.QUEUE_OVERFLOW for f in flags)
    assert counters["frames_bad"] <= 1  # at most the frame cut by the unplug
