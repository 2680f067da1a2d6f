"""PoseStreamer over a real pty cable into the C decoder (the controller simulator)."""
import math
import threading
import time

import numpy as np
import pytest

from firmware_bridge import protocol as P
from firmware_bridge.streamer import (LATENCY_MAX_MS, PONG_BURST, STATS_COUNTERS, LatencyHistogram, PoseStreamer,
                                      monotonic_us, pong_rate_hz)
from firmware_bridge.transform import TransformError, matrix_from_quat, pose_from_rt


def poses(n, obj_id=1, start=0):
    return [P.Pose(obj_id, P.Status.OK, 0.9, start + i, 1000 * (start + i), 500, (0.01 * i, 0.0, 0.5)) for i in range(n)]


def is_pose(m):
    return m["type"] == "POSE"


def wait_until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_streams_poses_heartbeats_and_closes_cleanly(link):
    s = PoseStreamer(link.port, heartbeat_hz=20.0).start()
    for p in poses(10):
        assert s.submit(p)
    got = link.wait_for(is_pose, 10)
    assert [m["frame_seq"] for m in got] == list(range(10))
    time.sleep(0.15)
    s.close()
    counters = link.close()
    hb = [m for m in link.messages if m["type"] == "HEARTBEAT"]
    assert len(hb) >= 2 and hb[0]["state"] == P.LinkState.RUNNING
    assert hb[-1]["state"] == P.LinkState.STOPPING  # clean close announces itself
    seqs = [m["seq"] for m in link.messages]
    assert seqs == list(range(len(seqs)))  # one counter for all frames, none lost
    st = s.stats()
    assert st["sent"] == st["poses_written"] == 10 and st["dropped"] == 0 and st["unsent_at_close"] == 0
    assert st["ever_connected"] and not st["connected"] and st["last_error"] is None
    assert st["heartbeats"] == len(hb) and st["frames_written"] == len(link.messages)
    assert counters["frames_ok"] == len(link.messages) and counters["frames_bad"] == 0
    assert st["bytes_written"] == counters["bytes"]


def test_queue_drops_the_oldest_and_sends_the_newest(link):
    link.unplug()  # no port yet: everything waits in the queue
    s = PoseStreamer(link.port, queue_size=8, heartbeat_hz=0).start()
    t0 = time.monotonic()
    for p in poses(100):
        s.submit(p)
    assert time.monotonic() - t0 < 1.0  # never waits for the port
    st = s.stats()
    assert st["dropped"] == 92 and st["queue_len"] == 8 and not st["connected"]
    assert wait_until(lambda: s.stats()["open_failures"] >= 1) and "open" in s.stats()["last_error"]
    link.replug()
    got = link.wait_for(is_pose, 8)
    assert [m["frame_seq"] for m in got] == list(range(92, 100))
    s.close()


def test_rate_limit_spaces_poses(link):
    rate = 40.0
    s = PoseStreamer(link.port, rate_hz=rate, heartbeat_hz=0, queue_size=64).start()
    for p in poses(12):
        s.submit(p)
    got = link.wait_for(is_pose, 12, timeout=10)
    s.close()
    assert len(got) == 12
    ts = np.array([m["timestamp_us"] for m in got], dtype=np.int64)
    # token bucket of one: 11 gaps take at least 11 / rate (load only makes it slower)
    assert (ts[-1] - ts[0]) >= 0.9 * 11 / rate * 1e6


def test_ping_set_rate_select_objects_from_the_controller(link):
    s = PoseStreamer(link.port, heartbeat_hz=0).start()
    assert wait_until(lambda: s.stats()["connected"])
    link.send_to_host(P.encode(P.Ping(0xC0FFEE, seq=1, timestamp_us=4242)))
    (pong,) = link.wait_for(lambda m: m["type"] == "PONG", 1)
    assert pong["nonce"] == 0xC0FFEE and pong["ping_timestamp_us"] == 4242

    link.send_to_host(P.encode(P.SelectObjects((2,), seq=2)))
    assert wait_until(lambda: s.stats()["selected"] == [2])
    assert not s.submit(poses(1, obj_id=1)[0])
    assert s.submit(poses(1, obj_id=2)[0])
    (p2,) = link.wait_for(is_pose, 1)
    assert p2["obj_id"] == 2 and s.stats()["filtered"] == 1

    link.send_to_host(P.encode(P.SetRate(0.0, seq=3)))  # pause
    assert wait_until(lambda: s.stats()["paused"])
    s.submit(poses(1, obj_id=2, start=50)[0])
    time.sleep(0.1)
    assert s.stats()["queue_len"] == 1 and len(link.wait_for(is_pose, 2, timeout=0.05)) == 1
    link.send_to_host(P.encode(P.SetRate(25.0, seq=4)))  # resume at 25 Hz
    got = link.wait_for(is_pose, 2)
    assert got[-1]["frame_seq"] == 50
    assert s.stats()["rate_hz"] == 25.0 and not s.stats()["paused"]

    link.send_to_host(b"\x00\x42\x42\x42\x00")  # line noise from the controller
    assert wait_until(lambda: s.stats()["rx"]["frames_bad"] == 1)
    assert s.stats()["rx"]["frames_ok"] == 4 and s.stats()["commands"] == 4
    s.close()


def test_camera_to_base_applied_before_sending(link):
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z
    T[:3, 3] = [0.5, 0.0, 0.2]
    s = PoseStreamer(link.port, camera_to_base=T, heartbeat_hz=0).start()
    s.submit(pose_from_rt(3, np.eye(3), [0.1, 0.2, 0.3]))
    s.submit(P.Pose(4, P.Status.NOT_FOUND))  # no pose: sent as is, not moved to t_bc
    m, nf = link.wait_for(is_pose, 2)
    with pytest.raises(ValueError, match="camera-frame poses"):  # camera_to_base must not apply twice
        s.submit(pose_from_rt(3, np.eye(3), [0.1, 0.2, 0.3], frame=P.TargetFrame.BASE))
    s.close()
    assert np.allclose(m["t"], [0.5 - 0.2, 0.1, 0.5], atol=1e-6)
    assert np.allclose(matrix_from_quat(m["q"]), T[:3, :3], atol=1e-6)
    assert nf["obj_id"] == 4 and nf["t"] == [0, 0, 0] and nf["q"] == [1, 0, 0, 0]
    assert m["frame"] == nf["frame"] == P.TargetFrame.BASE == 1  # the wire says which frame (protocol v2)


def test_several_instances_of_one_object_reach_the_controller_apart(link):
    """Three poses and a STATUS of obj_id 5 in one camera frame, through camera_to_base, over the pty into the
    C decoder: each arrives with its instance, moved to the base frame on its own."""
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.2]
    s = PoseStreamer(link.port, camera_to_base=T, heartbeat_hz=0).start()
    for i in range(3):
        assert s.submit(pose_from_rt(5, np.eye(3), [0.1 * i, 0.0, 0.6], frame_seq=42, instance=i))
    assert s.submit(P.ObjectStatus(5, P.Status.ERROR, frame_seq=42, instance=3))
    got = link.wait_for(lambda m: m["type"] in ("POSE", "STATUS"), 4)
    s.close()
    assert [(m["type"], m["obj_id"], m["frame_seq"], m["instance"]) for m in got] == \
        [("POSE", 5, 42, 0), ("POSE", 5, 42, 1), ("POSE", 5, 42, 2), ("STATUS", 5, 42, 3)]
    assert [m["t"][0] for m in got[:3]] == [np.float32(0.5 + 0.1 * i) for i in range(3)]
    assert all(m["frame"] == P.TargetFrame.BASE for m in got[:3])


def test_without_camera_to_base_poses_say_camera_frame(link):
    s = PoseStreamer(link.port, heartbeat_hz=0).start()
    s.submit(pose_from_rt(3, np.eye(3), [0.1, 0.2, 0.3]))
    s.submit(P.Pose(4, P.Status.NOT_FOUND))
    s.submit(pose_from_rt(5, np.eye(3), [0.1, 0.2, 0.3], frame=P.TargetFrame.BASE))  # moved by the caller: as is
    got = link.wait_for(is_pose, 3)
    s.close()
    assert [(m["obj_id"], m["frame"]) for m in got] == [(3, 0), (4, 0), (5, 1)]
    assert got[0]["t"] == [np.float32(v) for v in (0.1, 0.2, 0.3)]


def test_bad_configuration_and_bad_poses_are_refused_clearly(tmp_path):
    with pytest.raises(TransformError, match="det"):
        PoseStreamer("/dev/null", camera_to_base=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(TransformError, match="cannot read"):
        PoseStreamer("/dev/null", camera_to_base=str(tmp_path / "missing.json"))
    with pytest.raises(ValueError, match="queue_size"):
        PoseStreamer("/dev/null", queue_size=0)
    with pytest.raises(ValueError, match="rate_hz"):
        PoseStreamer("/dev/null", rate_hz=-1)
    s = PoseStreamer(str(tmp_path / "no_such_port"), heartbeat_hz=0)
    with pytest.raises(ValueError, match="q="):
        s.submit(P.Pose(1, q=(2.0, 0.0, 0.0, 0.0)))
    for bad in (0, 65536, -1):
        with pytest.raises(ValueError, match=rf"obj_id={bad} is outside .*\[1, 65535\]"):
            s.submit(P.Pose(bad))
    with pytest.raises(ValueError, match=r"instance=255 is outside the instance numbers \[0, 254\]"):
        s.submit(P.Pose(1, instance=255))
    assert s.stats()["submitted"] == 0
    with pytest.raises(TypeError):
        s.submit(P.Ping(1))
    s.start()
    s.close()
    with pytest.raises(RuntimeError, match="closed"):
        s.submit(P.Pose(1))


def test_ping_flood_leaves_the_line_to_poses(link):
    """The controller floods PING as fast as the pty takes them. A PONG (23 bytes) is longer
    than a PING (19): answering all would fill the line. PONGs stay within their bucket, the
    other PINGs are counted, and poses keep reaching the controller during the flood."""
    s = PoseStreamer(link.port, heartbeat_hz=0).start()
    assert wait_until(lambda: s.stats()["connected"])
    t0 = time.monotonic()
    block = b"".join(P.encode(P.Ping(i, seq=i, timestamp_us=i)) for i in range(100))
    stop = threading.Event()

    def controller_floods():
        while not stop.is_set():
            link.send_to_host(block)

    def vision_loop():
        i = 0
        while not stop.is_set():
            s.submit(P.Pose(1, frame_seq=i, t=(0.0, 0.0, 0.5)))
            i += 1
            time.sleep(0.002)

    flood = threading.Thread(target=controller_floods, daemon=True)
    flood.start()
    try:
        assert wait_until(lambda: s.stats()["pings_unanswered"] > 100)  # the flood is on and over budget
        pings_before = s.stats()["pings"]
        vision = threading.Thread(target=vision_loop, daemon=True)
        vision.start()
        during = link.wait_for(is_pose, 50, timeout=20)
        still_flooding = flood.is_alive() and s.stats()["pings"] > pings_before
    finally:
        stop.set()
        flood.join(10)
    vision.join(10)
    s.close()
    elapsed = time.monotonic() - t0
    st = s.stats()
    counters = link.close()
    assert len(during) >= 50 and still_flooding  # poses got through while the PINGs kept coming
    assert st["pings"] == st["pongs"] + st["pings_unanswered"] and st["pings_unanswered"] > st["pongs"]
    assert st["pongs"] == sum(m["type"] == "PONG" for m in link.messages) > 0
    assert st["pong_rate_hz"] == pong_rate_hz(115200) and 50 < st["pong_rate_hz"] < 51  # 10% of 11 520 B/s
    assert st["pongs"] <= PONG_BURST + st["pong_rate_hz"] * elapsed  # the bucket, whatever the machine's speed
    frame_seqs = [m["frame_seq"] for m in link.messages if m["type"] == "POSE"]
    assert frame_seqs == sorted(set(frame_seqs)) and st["poses_written"] == len(frame_seqs)
    assert counters["frames_bad"] == 0


def test_a_port_that_never_opens_is_reported(tmp_path):
    """What the app needs to tell "serial never delivered": never connected, nothing written, why."""
    port = str(tmp_path / "no_such_dir" / "ttyACM9")
    s = PoseStreamer(port, queue_size=4, heartbeat_hz=10.0, reconnect_min_s=0.01, reconnect_max_s=0.02).start()
    for p in poses(10):
        s.submit(p)
    assert wait_until(lambda: s.stats()["open_failures"] >= 2)
    s.close()
    st = s.stats()
    assert set(STATS_COUNTERS) | {"ever_connected", "connected", "last_error", "queue_len"} <= set(st)
    assert st["ever_connected"] is False and st["connected"] is False
    assert st["poses_written"] == st["sent"] == st["frames_written"] == st["bytes_written"] == st["heartbeats"] == 0
    assert st["submitted"] == 10 and st["dropped"] == 6 and st["unsent_at_close"] == 4 and st["queue_len"] == 0
    assert st["last_error"].startswith(f"open {port}:") and "\n" not in st["last_error"]


def test_closed_without_start_counts_what_never_went_out(tmp_path):
    s = PoseStreamer(str(tmp_path / "ttyX"), heartbeat_hz=0)
    s.submit(poses(1)[0])
    s.close()
    st = s.stats()
    assert st["unsent_at_close"] == 1 and st["poses_written"] == 0 and not st["ever_connected"]


# ------------------------------------------------------------ capture-to-serial latency
def test_latency_histogram_percentiles_and_constant_memory():
    h = LatencyHistogram()
    assert h.as_dict() is None and h.percentile(50) is None
    for us in [200] * 50 + [1500] * 45 + [250_400] * 4 + [7_300_000]:  # 0.2 ms x50, 1.5 ms x45, 250.4 ms x4, 7.3 s
        h.add_us(us)
    # nearest rank; upper edge of the 1 ms bin; beyond LATENCY_MAX_MS the largest seen
    assert h.as_dict() == {"p50": 1.0, "p95": 2.0, "p99": 251.0}
    assert h.percentile(100) == 7300.0 and h.n == 100 and h.max_us == 7_300_000
    assert len(h.bins) == LATENCY_MAX_MS + 1 == 5001
    for _ in range(3):
        h.add_us(10**12)  # 11.6 days: still one counter
    assert len(h.bins) == 5001 and h.percentile(99) == 1e9


def test_stats_latency_keys_before_anything_is_written(tmp_path):
    s = PoseStreamer(str(tmp_path / "ttyNone"), heartbeat_hz=0)
    st = s.stats()
    assert st["latency_ms"] is None and st["latency_n"] == 0 and st["latency_max_ms"] is None
    assert st["latency_unknown"] == 0


def test_capture_to_serial_latency_over_a_pty(link):
    """Poses and statuses captured a known time ago: 90 at 100 ms, 10 at 400 ms. stats() reports
    p50 just above 100 ms and p95, p99 just above 400 ms; and the controller's own view (header
    timestamp_us, stamped just before the write, minus capture_ts_us) agrees to the bin."""
    s = PoseStreamer(link.port, heartbeat_hz=20.0, queue_size=256).start()
    assert wait_until(lambda: s.stats()["connected"])
    ages_ms = [400 if i % 10 == 3 else 100 for i in range(100)]
    for i, age in enumerate(ages_ms):
        cap = monotonic_us() - age * 1000
        if i % 4 == 0:
            assert s.submit(P.ObjectStatus(2, P.Status.NOT_FOUND, 0.0, i, cap))
        else:
            assert s.submit(P.Pose(1, P.Status.OK, 0.9, i, cap, 0, (0.0, 0.0, 0.5)))
    s.submit(P.Pose(1, frame_seq=100, capture_ts_us=0, t=(0.0, 0.0, 0.5)))  # unset: not a latency
    s.submit(P.Pose(1, frame_seq=101, capture_ts_us=monotonic_us() + 10**9, t=(0.0, 0.0, 0.5)))  # another clock
    got = link.wait_for(lambda m: m["type"] in ("POSE", "STATUS"), 102, timeout=20)
    time.sleep(0.1)  # a few heartbeats more: they are not latencies
    s.close()
    st = s.stats()
    assert len(got) == 102 and st["poses_written"] == 102 and st["heartbeats"] >= 2
    assert st["latency_n"] == 100 and st["latency_unknown"] == 2
    lat = st["latency_ms"]
    assert set(lat) == {"p50", "p95", "p99"}
    slack = 150.0  # queueing + writing on a loaded machine; still far from the other group
    assert 100 < lat["p50"] <= 100 + slack
    assert 400 < lat["p95"] <= 400 + slack and 400 < lat["p99"] <= 400 + slack
    assert 400 < st["latency_max_ms"] <= 400 + slack
    # the decoder's view of the same frames, by the same nearest-rank rule
    wire_ms = sorted(((m["timestamp_us"] - m["capture_ts_us"]) % 2**32) / 1000.0 for m in got[:100])
    assert wire_ms[0] >= 100
    for q in (50, 95, 99):
        w = wire_ms[math.ceil(q / 100 * len(wire_ms)) - 1]
        assert w < lat[f"p{q}"] <= w + 1 + 50, (q, w, lat)  # written after the stamp; + the 1 ms bin
