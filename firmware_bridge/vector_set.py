"""Shared test vectors: firmware_bridge/vectors/*.json, checked by Python and C.

messages.json  valid messages: fields (PROTOCOL.md names) and the exact frame (hex)
rejected.json  single frames every receiver must refuse, with the counter they go to
streams.json   byte streams (frames, garbage, damage) with the messages (fields; and
               their seqs) and counters expected
quat_edge.json POSE frames whose |q|^2 - 1 sits at the tolerance edge, accepted or not
               by the binary32 rule of PROTOCOL.md section 4 (where a double or
               reordered computation would decide otherwise)
v1_messages.json, v2_messages.json  the version 1 and version 2 messages.json, frozen
               (never rebuilt): real v1 / v2 frames, which every version 3 receiver
               refuses as bad_version

The JSON files are the reference; `python -m firmware_bridge.vector_set --write`
rebuilds the first four from the definitions below (only on a deliberate protocol
change). Each messages.json vector also records ``v1_decoder`` and ``v2_decoder``:
the counter a version 1 / version 2 receiver puts it in (PROTOCOL.md section 6;
checked against the frozen parsers in tests/firmware_bridge/v1 and v2).
"""
from __future__ import annotations

import argparse
import json
import math
import struct
from pathlib import Path

from . import protocol as P
from .cobs import cobs_encode
from .crc import CRC32C_CHECK, crc32c

VECTOR_DIR = Path(__file__).resolve().parent / "vectors"
V = P.VERSION
FROZEN_MESSAGES = {1: "v1_messages.json", 2: "v2_messages.json"}  # older versions' messages.json, frozen
# Older receivers refuse a longer COBS block (bad_too_long) before its CRC.
OLD_MAX_ENCODED = {1: 62, 2: 63}
V1_POSE_FORMAT = "<HBHIQI3f4f"  # version 1 POSE payload (49 bytes): no frame byte
V2_POSE_FORMAT = "<HBHIQI3f4fB"  # version 2 POSE payload (50 bytes): no instance byte
V2_STATUS_FORMAT = "<HBHIQ"  # version 2 STATUS payload (17 bytes): no instance byte


def f32(x: float) -> float:
    """x rounded to float32, as a Python float (so JSON holds the exact wire value)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def f32_step(x: float, k: int) -> float:
    """The float32 k steps (ulps) from float32 x, for x > 0."""
    u = struct.unpack("<I", struct.pack("<f", x))[0]
    return struct.unpack("<f", struct.pack("<I", u + k))[0]


def message_from_fields(d: dict) -> P.Message:
    """Inverse of protocol.message_fields."""
    d = dict(d)
    cls = P.MESSAGE_CLASSES[P.MsgType[d.pop("type")]]
    if "status" in d:
        d["status"] = P.Status(d["status"])
    if "state" in d and cls is P.Heartbeat:
        d["state"] = P.LinkState(d["state"])
    if "frame" in d:
        d["frame"] = P.TargetFrame(d["frame"])
    for k in ("t", "q", "obj_ids"):
        if k in d:
            d[k] = tuple(d[k])
    return cls(**d)


def _frame_from_body(body: bytes) -> bytes:
    return b"\x00" + cobs_encode(body) + b"\x00"


def _raw_frame(version: int, mtype: int, seq: int, ts: int, payload: bytes, crc_ok: bool = True) -> bytes:
    body = struct.pack("<BBHI", version, mtype, seq, ts) + payload
    crc = crc32c(body) ^ (0 if crc_ok else 0x00000100)
    return _frame_from_body(body + struct.pack("<I", crc))


def _quat(axis, angle_deg):
    a = math.radians(angle_deg) / 2
    n = math.sqrt(sum(c * c for c in axis))
    return tuple(f32(v) for v in (math.cos(a), *(math.sin(a) * c / n for c in axis)))


def valid_messages() -> list[tuple[str, P.Message]]:
    """The canonical valid messages (floats already float32-exact)."""
    c = lambda q16: q16 / 65535.0  # noqa: E731 - confidences exact on the wire
    S, L, F = P.Status, P.LinkState, P.TargetFrame
    return [
        ("pose_identity", P.Pose(1, S.OK, 1.0, 0, 0, 0, (0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), F.CAMERA,
                                 seq=0, timestamp_us=0)),
        ("pose_typical", P.Pose(5, S.OK, c(58982), 1234, 98765432101, 41250,
                                tuple(f32(v) for v in (0.0412, -0.0731, 0.6123)), _quat((0.3, -0.5, 0.8), 37.0),
                                F.CAMERA, seq=513, timestamp_us=98765473351 & 0xFFFFFFFF)),
        ("pose_typical_base", P.Pose(5, S.OK, c(58982), 1234, 98765432101, 41250,
                                     tuple(f32(v) for v in (0.4512, 0.1203, 0.0815)), _quat((0.3, -0.5, 0.8), 37.0),
                                     F.BASE, seq=514, timestamp_us=98765473400 & 0xFFFFFFFF)),
        ("pose_near_180deg", P.Pose(21, S.LOW_CONFIDENCE, c(19660), 4294967295, 2**64 - 1, 4294967295,
                                    (f32(-1.5), f32(2.25), f32(-0.001)), _quat((1.0, 1.0, 0.0), 179.9), F.BASE,
                                    seq=65535, timestamp_us=4294967295)),
        ("pose_zero_bytes", P.Pose(256, S.OK, 0.0, 256, 2**32, 65536, (0.0, -0.0, 1.0), (0.0, 0.0, 1.0, 0.0),
                                   F.CAMERA, seq=256, timestamp_us=65536)),
        ("pose_not_found", P.Pose(3, S.NOT_FOUND, 0.0, 77, 1_000_000, 0, seq=2, timestamp_us=1_000_500)),
        ("pose_not_found_base", P.Pose(3, S.NOT_FOUND, 0.0, 78, 1_033_333, 0, frame=F.BASE, seq=3,
                                       timestamp_us=1_034_000)),
        ("status_not_found", P.ObjectStatus(3, S.NOT_FOUND, c(1234), 78, 1_033_333, seq=3, timestamp_us=1_034_000)),
        ("status_error", P.ObjectStatus(65535, S.ERROR, 0.0, 0, 0, seq=4, timestamp_us=5)),
        *instances_of_one_object(),
        ("pose_instance_max", P.Pose(7, S.OK, c(40000), 9, 900_000, 20000, (f32(0.25), 0.0, f32(0.75)),
                                     _quat((0.0, 0.0, 1.0), -90.0), F.CAMERA, P.MAX_INSTANCE,
                                     seq=24, timestamp_us=920_000)),
        ("status_instance_max", P.ObjectStatus(7, S.NOT_FOUND, 0.0, 9, 900_000, P.MAX_INSTANCE,
                                               seq=25, timestamp_us=920_001)),
        ("heartbeat_running", P.Heartbeat(L.RUNNING, 0, 30.0, f32(29.5), 0, seq=10, timestamp_us=2_000_000)),
        ("heartbeat_degraded", P.Heartbeat(L.DEGRADED, int(P.ErrorFlag.QUEUE_OVERFLOW | P.ErrorFlag.CAMERA | 0x8000),
                                           0.0, f32(151.25), 123456, seq=11, timestamp_us=3_000_000)),
        ("heartbeat_stopping", P.Heartbeat(L.STOPPING, 0, 10.0, 0.0, 7, seq=12, timestamp_us=4_000_000)),
        ("pong", P.Pong(0xDEADBEEF, 123456, seq=13, timestamp_us=123999)),
        ("ping", P.Ping(0xDEADBEEF, seq=1, timestamp_us=123456)),
        ("ping_zero", P.Ping(0, seq=0, timestamp_us=0)),
        ("set_rate_30", P.SetRate(30.0, seq=2, timestamp_us=200)),
        ("set_rate_pause", P.SetRate(0.0, seq=3, timestamp_us=300)),
        ("select_all", P.SelectObjects((), seq=4, timestamp_us=400)),
        ("select_two", P.SelectObjects((5, 21), seq=5, timestamp_us=500)),
        ("select_max", P.SelectObjects(tuple(range(1, 25)), seq=6, timestamp_us=600)),
    ]


def instances_of_one_object() -> list[tuple[str, P.Message]]:
    """Three poses of obj_id 5 in one camera frame (instances 0, 1, 2) and a STATUS for a fourth (3, ERROR)."""
    c = lambda q16: q16 / 65535.0  # noqa: E731
    S, F = P.Status, P.TargetFrame
    common = dict(frame_seq=2000, capture_ts_us=66_700_000)
    poses = [(f"pose_obj5_instance_{i}", P.Pose(5, st, c(conf), latency_us=38000 + 500 * i,
                                                 t=tuple(f32(v) for v in t), q=_quat(axis, angle), frame=F.BASE,
                                                 instance=i, seq=20 + i, timestamp_us=66_740_000 + 10 * i, **common))
             for i, (st, conf, t, axis, angle) in enumerate([
                 (S.OK, 61000, (0.412, -0.105, 0.031), (0.0, 0.0, 1.0), 30.0),
                 (S.OK, 59000, (0.455, 0.082, 0.031), (0.0, 0.0, 1.0), 95.0),
                 (S.LOW_CONFIDENCE, 21000, (0.398, 0.201, 0.064), (1.0, 0.2, 0.0), 170.0)])]
    status = ("status_obj5_instance_3", P.ObjectStatus(5, S.ERROR, 0.0, instance=3, seq=23, timestamp_us=66_740_030,
                                                       **common))
    return [*poses, status]


def _pose_payload(obj_id=5, status=0, conf=65535, t=(0.0, 0.0, 0.5), q=(1.0, 0.0, 0.0, 0.0), frame=0,
                  instance=0) -> bytes:
    return struct.pack(P.Pose.FORMAT, obj_id, status, conf, 1, 2, 3, *t, *q, frame, instance)


def _v1_pose_payload() -> bytes:
    """A valid version 1 POSE payload (49 bytes, no frame)."""
    return struct.pack(V1_POSE_FORMAT, 5, 0, 65535, 1, 2, 3, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0)


def _v2_pose_payload(frame=0) -> bytes:
    """A valid version 2 POSE payload (50 bytes, no instance)."""
    return struct.pack(V2_POSE_FORMAT, 5, 0, 65535, 1, 2, 3, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, frame)


def rejected_frames() -> list[tuple[str, bytes, str]]:
    """Frames every receiver refuses: (name, wire bytes, counter)."""
    good = P.encode(P.Pose(5, P.Status.OK, 1.0, 1, 2, 3, (0.0, 0.0, 0.5), seq=9, timestamp_us=10))
    body = bytearray(P.encode_body(P.Pose(5, P.Status.OK, 1.0, 1, 2, 3, (0.0, 0.0, 0.5), seq=9, timestamp_us=10)))
    flipped = bytearray(body)
    flipped[30] ^= 0x04
    bad_crc_field = bytearray(body)
    bad_crc_field[-1] ^= 0x80
    nan = float("nan")
    return [
        ("payload_bit_flip", _frame_from_body(bytes(flipped)), "bad_crc"),
        ("crc_bit_flip", _frame_from_body(bytes(bad_crc_field)), "bad_crc"),
        ("crc_off_by_one_bit", _raw_frame(V, 0x10, 1, 2, struct.pack("<I", 7), crc_ok=False), "bad_crc"),
        ("version_1_pose", _raw_frame(1, 0x02, 1, 2, _v1_pose_payload()), "bad_version"),
        ("version_1_ping", _raw_frame(1, 0x10, 1, 2, struct.pack("<I", 7)), "bad_version"),
        ("version_1_with_v2_pose_layout", _raw_frame(1, 0x02, 1, 2, _v2_pose_payload()), "bad_version"),
        ("version_2_pose", _raw_frame(2, 0x02, 1, 2, _v2_pose_payload()), "bad_version"),
        ("version_2_status", _raw_frame(2, 0x03, 1, 2, struct.pack(V2_STATUS_FORMAT, 5, 1, 0, 1, 2)), "bad_version"),
        ("version_2_ping", _raw_frame(2, 0x10, 1, 2, struct.pack("<I", 7)), "bad_version"),
        ("version_2_with_v3_pose_layout", _raw_frame(2, 0x02, 1, 2, _pose_payload()), "bad_version"),
        ("version_4", _raw_frame(4, 0x02, 1, 2, _pose_payload()), "bad_version"),
        ("version_255", _raw_frame(255, 0x10, 1, 2, struct.pack("<I", 7)), "bad_version"),
        ("version_0", _raw_frame(0, 0x10, 1, 2, struct.pack("<I", 7)), "bad_version"),
        ("version_3_with_v1_pose_layout", _raw_frame(V, 0x02, 1, 2, _v1_pose_payload()), "bad_length"),
        ("version_3_with_v2_pose_layout", _raw_frame(V, 0x02, 1, 2, _v2_pose_payload(frame=1)), "bad_length"),
        ("version_3_with_v2_status_layout", _raw_frame(V, 0x03, 1, 2, struct.pack(V2_STATUS_FORMAT, 5, 1, 0, 1, 2)),
         "bad_length"),
        ("unknown_type", _raw_frame(V, 0x7F, 1, 2, b"\x01\x02"), "bad_type"),
        ("pose_short_payload", _raw_frame(V, 0x02, 1, 2, _pose_payload()[:-1]), "bad_length"),
        ("ping_long_payload", _raw_frame(V, 0x10, 1, 2, struct.pack("<IB", 7, 0)), "bad_length"),
        ("select_count_mismatch", _raw_frame(V, 0x12, 1, 2, struct.pack("<B2H", 3, 1, 2)), "bad_length"),
        ("select_empty_payload", _raw_frame(V, 0x12, 1, 2, b""), "bad_length"),
        ("body_11_bytes", _frame_from_body(bytes([V]) + b"\x10\x00\x00\x00\x00\x00\x00\x01\x02\x03"), "bad_too_short"),
        ("single_byte", b"\x00\x05\x00", "bad_cobs"),
        (f"{P.MAX_ENCODED + 1}_encoded_bytes", b"\x00" + b"\xff" * (P.MAX_ENCODED + 1) + b"\x00", "bad_too_long"),
        ("truncated_pose", good[:-5] + b"\x00", "bad_cobs"),
        ("pose_nan_t", _raw_frame(V, 0x02, 1, 2, _pose_payload(t=(nan, 0.0, 0.5))), "bad_value"),
        ("pose_inf_q", _raw_frame(V, 0x02, 1, 2, _pose_payload(q=(float("inf"), 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_not_unit_q", _raw_frame(V, 0x02, 1, 2, _pose_payload(q=(0.9, 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_zero_q", _raw_frame(V, 0x02, 1, 2, _pose_payload(q=(0.0, 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_status_9", _raw_frame(V, 0x02, 1, 2, _pose_payload(status=9)), "bad_value"),
        ("pose_frame_2", _raw_frame(V, 0x02, 1, 2, _pose_payload(frame=2)), "bad_value"),
        ("pose_frame_255", _raw_frame(V, 0x02, 1, 2, _pose_payload(frame=255)), "bad_value"),
        ("pose_instance_255", _raw_frame(V, 0x02, 1, 2, _pose_payload(instance=255)), "bad_value"),
        ("status_status_4", _raw_frame(V, 0x03, 1, 2, struct.pack(P.ObjectStatus.FORMAT, 1, 4, 0, 0, 0, 0)),
         "bad_value"),
        ("status_instance_255", _raw_frame(V, 0x03, 1, 2, struct.pack(P.ObjectStatus.FORMAT, 1, 1, 0, 0, 0, 255)),
         "bad_value"),
        ("heartbeat_state_6", _raw_frame(V, 0x01, 1, 2, struct.pack(P.Heartbeat.FORMAT, 6, 0, 1.0, 1.0, 0)), "bad_value"),
        ("heartbeat_negative_rate", _raw_frame(V, 0x01, 1, 2, struct.pack(P.Heartbeat.FORMAT, 1, 0, -1.0, 1.0, 0)), "bad_value"),
        ("set_rate_negative", _raw_frame(V, 0x11, 1, 2, struct.pack("<f", -5.0)), "bad_value"),
        ("set_rate_nan", _raw_frame(V, 0x11, 1, 2, struct.pack("<f", nan)), "bad_value"),
        ("set_rate_inf", _raw_frame(V, 0x11, 1, 2, struct.pack("<f", float("inf"))), "bad_value"),
    ]


# |q|^2 - 1 just inside / outside the binary32 tolerance: float32 d = n2 - 1 is a multiple
# of 2^-23 above 1 and of 2^-24 below; TOL = 0.002 (binary32) = 16777.22 x 2^-23 = 33554.43 x 2^-24.
QUAT_EDGE_D = {"edge_high_accepted": 16777 * 2.0**-23, "edge_high_refused": 16778 * 2.0**-23,
               "edge_low_accepted": -33554 * 2.0**-24, "edge_low_refused": -33555 * 2.0**-24}
QUAT_EDGE_PER_KIND = 3


def norm2_error_f32(q: tuple[float, ...], order: tuple[int, ...] = (0, 1, 2, 3)) -> float:
    """(((a*a + b*b) + c*c) + d*d) - 1 with binary32 rounding after each step, q in ``order``.

    Computed in double and rounded with struct, independently of protocol.py's
    numpy version: double rounding is harmless for + - * since 53 >= 2*24 + 2.
    """
    a, b, c, d = (q[i] for i in order)
    n2 = f32(f32(a * a) + f32(b * b))
    n2 = f32(n2 + f32(c * c))
    n2 = f32(n2 + f32(d * d))
    return f32(n2 - 1.0)


def _norm_ok_f32(q, order=(0, 1, 2, 3)) -> bool:
    tol = f32(P.QUAT_NORM2_TOLERANCE)
    return -tol <= norm2_error_f32(q, order) <= tol


def _norm_ok_f64(q) -> bool:
    """What a double computation with tolerance 0.002 decides (protocol.py before the rule named binary32)."""
    return abs(sum(v * v for v in q) - 1.0) <= 0.002


def quat_edge_cases() -> list[tuple[str, tuple[float, float, float, float], bool]]:
    """(kind, q, accepted): QUAT_EDGE_PER_KIND float32 quaternions of each kind.

    Deterministic scan: x, y, z = (k - 2^23) / 2^24 (exact in float32) from a
    64-bit LCG, w stepped ulp by ulp around sqrt(1 +- 0.002 - x^2 - y^2 - z^2).
    Kinds: QUAT_EDGE_D's four exact edge values, then where a double
    computation disagrees with binary32 ("double_accepts_refused",
    "double_refuses_accepted") and where summing z, y, x, w first would
    ("order_matters_accepted", "order_matters_refused").
    """
    want = {k: QUAT_EDGE_PER_KIND for k in (*QUAT_EDGE_D, "double_accepts_refused", "double_refuses_accepted",
                                          "order_matters_accepted", "order_matters_refused")}
    out: list[tuple[str, tuple[float, float, float, float], bool]] = []
    state = 12345

    def lcg24() -> int:
        nonlocal state
        state = (state * 6364136223846793005 + 1442695040888963407) % 2**64
        return state >> 40

    while any(want.values()):
        x, y, z = ((lcg24() - 2**23) / 2**24 for _ in range(3))
        for sign in (1, -1):
            w0 = f32(math.sqrt(1 + sign * 0.002 - x * x - y * y - z * z))
            for k in range(-6, 7):
                q = (f32_step(w0, k), x, y, z)
                ok = _norm_ok_f32(q)
                kinds = [kind for kind, d in QUAT_EDGE_D.items() if norm2_error_f32(q) == d]
                if _norm_ok_f64(q) != ok:
                    kinds.append("double_refuses_accepted" if ok else "double_accepts_refused")
                if _norm_ok_f32(q, (3, 2, 1, 0)) != ok:
                    kinds.append("order_matters_accepted" if ok else "order_matters_refused")
                kind = next((kd for kd in reversed(kinds) if want[kd]), None)  # the rarer kinds first
                if kind is not None:
                    want[kind] -= 1
                    out.append((kind, q, ok))
    return sorted(out, key=lambda c: c[0])


def quat_edge_frames() -> list[dict]:
    """quat_edge.json vectors: a POSE frame (seq = frame_seq = index) per quat_edge_cases() entry."""
    out, count = [], {}
    for i, (kind, q, ok) in enumerate(quat_edge_cases()):
        n = count[kind] = count.get(kind, -1) + 1
        frame = _raw_frame(V, 0x02, i, 0, struct.pack(P.Pose.FORMAT, 7, 0, 65535, i, 0, 0, 0.0, 0.0, 0.5, *q, 0, 0))
        out.append({"name": f"{kind}_{n}", "q": list(q), "norm2_error_f32": norm2_error_f32(q), "accepted": ok,
                    "reason": None if ok else "bad_value", "hex": frame.hex()})
    return out


def streams() -> list[dict]:
    """Byte streams with the messages (fields, and by seq) and counters a receiver must report."""
    pings = [P.Ping(i, seq=i, timestamp_us=1000 * i) for i in range(6)]
    m = [P.encode(p) for p in pings]
    pose_msg = P.Pose(2, seq=100, timestamp_us=5)
    pose = P.encode(pose_msg)
    out = []

    def add(name, data, msgs, **bad):
        counters = {"frames_ok": len(msgs), "frames_bad": sum(bad.values())}
        counters.update({r: bad.get(r, 0) for r in P.BAD_REASONS})
        out.append({"name": name, "hex": data.hex(), "seqs": [x.seq for x in msgs],
                    "messages": [P.message_fields(P.decode(P.encode(x))) for x in msgs], "counters": counters})

    add("back_to_back", b"".join(m), pings)
    add("single_delimiters", b"\x00" + b"".join(f[1:] for f in m), pings)
    add("garbage_between", m[0] + b"\x13\x37\xff\x42" + m[1] + b"\x00\x00\x00" + m[2], pings[:3], bad_cobs=1)
    add("leading_garbage_no_delimiter", b"\x99\x98\x97" + m[0][1:], [], bad_cobs=1)
    add("dropped_byte", m[0] + m[1][:5] + m[1][6:] + m[2], [pings[0], pings[2]], bad_cobs=1)
    add("inserted_byte", m[0] + m[1][:5] + b"\x55" + m[1][5:] + m[2], [pings[0], pings[2]], bad_cobs=1)
    add("lost_delimiter_between", m[0][:-1] + m[1][1:] + m[2], [pings[2]], bad_crc=1)
    add("long_garbage", m[3] + b"\x01" * 200 + m[4], [pings[3], pings[4]], bad_too_long=1)
    add("pose_then_truncated_then_pose", pose + pose[:40] + pose, [pose_msg, pose_msg], bad_crc=1)
    add("empty_frames_only", b"\x00" * 10, [])
    other = [_raw_frame(v, 0x10, i, 1000 * i, struct.pack("<I", i)) for v, i in ((1, 1), (2, 3), (4, 5))]
    add("other_versions_between", m[0] + other[0] + m[2] + other[1] + m[4] + other[2],
        [pings[0], pings[2], pings[4]], bad_version=3)
    # several poses of one object in one camera frame, told apart by instance; a version 2 POSE of the
    # same object (no instance) and a damaged copy of instance 1 between them are refused
    inst = [msg for _, msg in instances_of_one_object()]
    f = [P.encode(x) for x in inst]
    v2_pose = _raw_frame(2, 0x02, 30, 0, _v2_pose_payload())
    damaged = f[1][:20] + bytes([f[1][20] ^ 0x10]) + f[1][21:]
    add("instances_of_one_object", f[0] + v2_pose + f[1] + damaged + f[2] + f[3], inst, bad_version=1, bad_crc=1)
    return out


def old_decoder_verdict(frame: bytes, version: int) -> str:
    """The counter a receiver of an older version (1 or 2) puts a current frame in (PROTOCOL.md section 6):
    bad_too_long when its COBS block is longer than that version's limit (OLD_MAX_ENCODED; a v3 POSE: 64),
    checked before the CRC; otherwise the CRC passes and the version byte (3) is refused."""
    return "bad_too_long" if len(frame.strip(b"\x00")) > OLD_MAX_ENCODED[version] else "bad_version"


def build() -> dict[str, dict]:
    messages = [{"name": n, "message": P.message_fields(msg), "hex": P.encode(msg).hex(),
                 **{f"v{k}_decoder": old_decoder_verdict(P.encode(msg), k) for k in sorted(OLD_MAX_ENCODED)}}
                for n, msg in valid_messages()]
    rejected = [{"name": n, "hex": data.hex(), "reason": reason} for n, data, reason in rejected_frames()]
    header = {"protocol_version": P.VERSION,
              "crc": {"name": "CRC-32C", "check_input": "123456789", "check": f"0x{CRC32C_CHECK:08X}"}}
    return {
        "messages.json": {**header, "vectors": messages},
        "rejected.json": {**header, "vectors": rejected},
        "streams.json": {**header, "vectors": streams()},
        "quat_edge.json": {**header, "quat_norm2_tolerance_f32": f32(P.QUAT_NORM2_TOLERANCE),
                           "vectors": quat_edge_frames()},
    }


def load(name: str) -> dict:
    """Read vectors/<name> (e.g. "messages.json")."""
    return json.loads((VECTOR_DIR / name).read_text())


def write(directory: Path = VECTOR_DIR) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name, content in build().items():
        (directory / name).write_text(json.dumps(content, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="rewrite firmware_bridge/vectors/*.json")
    args = ap.parse_args()
    if args.write:
        write()
        print(f"wrote {', '.join(build())} in {VECTOR_DIR}")
    else:
        for name, content in build().items():
            print(name, len(content["vectors"]), "vectors")


if __name__ == "__main__":
    main()
