"""Serial link benchmark: prints numbers, asserts nothing.

    python -m firmware_bridge.bench [--poses 2000]

- Python encode / decode cost per POSE frame,
- C pose_decoder throughput (stdin, JSON output to /dev/null),
- PoseStreamer -> pty -> C decoder, unlimited rate: poses/s end to end,
- the same at 115200 baud's budget: frames/s a real UART would carry.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import time

import numpy as np
from scipy.spatial.transform import Rotation

from . import protocol as P
from .pty_link import PtyLink, build_decoder
from .streamer import PoseStreamer
from .transform import pose_from_rt


def make_poses(n: int) -> list[P.Pose]:
    rng = np.random.default_rng(0)
    Rs = Rotation.random(n, random_state=0).as_matrix()
    return [pose_from_rt(1 + i % 5, Rs[i], rng.uniform(-1, 1, 3), P.Status.OK, 0.9, i, 1000 * i, 20000)
            for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=2000)
    args = ap.parse_args()
    poses = make_poses(args.poses)
    out: dict[str, float] = {}

    t0 = time.perf_counter()
    frames = [P.encode(p) for p in poses]
    out["py_encode_us_per_pose"] = (time.perf_counter() - t0) / len(poses) * 1e6
    stream = b"".join(frames)
    t0 = time.perf_counter()
    d = P.Decoder()
    n = len(d.feed(stream))
    out["py_decode_us_per_frame"] = (time.perf_counter() - t0) / n * 1e6

    exe = build_decoder()
    big = stream * max(1, 200_000 // len(frames))
    t0 = time.perf_counter()
    res = subprocess.run([str(exe)], input=big, stdout=subprocess.PIPE, check=True)
    dt = time.perf_counter() - t0
    counters = json.loads(res.stdout.splitlines()[-1])
    out["c_decoder_frames_per_s_with_json"] = counters["frames_ok"] / dt
    out["c_decoder_MB_per_s_with_json"] = len(big) / dt / 1e6

    with PtyLink(decoder_path=exe) as link:
        s = PoseStreamer(link.port, heartbeat_hz=1.0, queue_size=len(poses) + 8).start()
        t0 = time.perf_counter()
        for p in poses:
            s.submit(p)
        submit_s = time.perf_counter() - t0
        got = link.wait_for(lambda m: m["type"] == "POSE", len(poses), timeout=60)
        dt = time.perf_counter() - t0
        s.close()
    out["submit_us_per_pose"] = submit_s / len(poses) * 1e6
    out["pty_end_to_end_poses_per_s"] = len(got) / dt
    out["pose_frame_bytes"] = len(frames[0])
    out["uart_115200_8N1_poses_per_s"] = 115200 / 10 / len(frames[0])
    for k, v in out.items():
        print(f"{k:36s} {v:12.1f}")


if __name__ == "__main__":
    main()
