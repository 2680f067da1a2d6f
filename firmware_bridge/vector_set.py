"""Shared test vectors: firmware_bridge/vectors/*.json, checked by Python and C.

messages.json  valid messages: fields (PROTOCOL.md names) and the exact frame (hex)
rejected.json  single frames every receiver must refuse, with the counter they go to
streams.json   byte streams (frames, garbage, damage) with the seqs and counters expected

The JSON files are the reference; `python -m firmware_bridge.vector_set --write`
rebuilds them from the definitions below (only on a deliberate protocol change).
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


def f32(x: float) -> float:
    """x rounded to float32, as a Python float (so JSON holds the exact wire value)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def message_from_fields(d: dict) -> P.Message:
    """Inverse of protocol.message_fields."""
    d = dict(d)
    cls = P.MESSAGE_CLASSES[P.MsgType[d.pop("type")]]
    if "status" in d:
        d["status"] = P.Status(d["status"])
    if "state" in d and cls is P.Heartbeat:
        d["state"] = P.LinkState(d["state"])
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
    S, L = P.Status, P.LinkState
    return [
        ("pose_identity", P.Pose(1, S.OK, 1.0, 0, 0, 0, (0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), seq=0, timestamp_us=0)),
        ("pose_typical", P.Pose(5, S.OK, c(58982), 1234, 98765432101, 41250,
                                tuple(f32(v) for v in (0.0412, -0.0731, 0.6123)), _quat((0.3, -0.5, 0.8), 37.0),
                                seq=513, timestamp_us=98765473351 & 0xFFFFFFFF)),
        ("pose_near_180deg", P.Pose(21, S.LOW_CONFIDENCE, c(19660), 4294967295, 2**64 - 1, 4294967295,
                                    (f32(-1.5), f32(2.25), f32(-0.001)), _quat((1.0, 1.0, 0.0), 179.9),
                                    seq=65535, timestamp_us=4294967295)),
        ("pose_zero_bytes", P.Pose(256, S.OK, 0.0, 256, 2**32, 65536, (0.0, -0.0, 1.0), (0.0, 0.0, 1.0, 0.0),
                                   seq=256, timestamp_us=65536)),
        ("pose_not_found", P.Pose(3, S.NOT_FOUND, 0.0, 77, 1_000_000, 0, seq=2, timestamp_us=1_000_500)),
        ("status_not_found", P.ObjectStatus(3, S.NOT_FOUND, c(1234), 78, 1_033_333, seq=3, timestamp_us=1_034_000)),
        ("status_error", P.ObjectStatus(65535, S.ERROR, 0.0, 0, 0, seq=4, timestamp_us=5)),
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


def _pose_payload(obj_id=5, status=0, conf=65535, t=(0.0, 0.0, 0.5), q=(1.0, 0.0, 0.0, 0.0)) -> bytes:
    return struct.pack(P.Pose.FORMAT, obj_id, status, conf, 1, 2, 3, *t, *q)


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
        ("crc_off_by_one_bit", _raw_frame(1, 0x10, 1, 2, struct.pack("<I", 7), crc_ok=False), "bad_crc"),
        ("version_2", _raw_frame(2, 0x02, 1, 2, _pose_payload()), "bad_version"),
        ("version_0", _raw_frame(0, 0x10, 1, 2, struct.pack("<I", 7)), "bad_version"),
        ("unknown_type", _raw_frame(1, 0x7F, 1, 2, b"\x01\x02"), "bad_type"),
        ("pose_short_payload", _raw_frame(1, 0x02, 1, 2, _pose_payload()[:-1]), "bad_length"),
        ("ping_long_payload", _raw_frame(1, 0x10, 1, 2, struct.pack("<IB", 7, 0)), "bad_length"),
        ("select_count_mismatch", _raw_frame(1, 0x12, 1, 2, struct.pack("<B2H", 3, 1, 2)), "bad_length"),
        ("select_empty_payload", _raw_frame(1, 0x12, 1, 2, b""), "bad_length"),
        ("body_11_bytes", _frame_from_body(b"\x01\x10\x00\x00\x00\x00\x00\x00\x01\x02\x03"), "bad_too_short"),
        ("single_byte", b"\x00\x05\x00", "bad_cobs"),
        ("63_encoded_bytes", b"\x00" + b"\xff" * 63 + b"\x00", "bad_too_long"),
        ("truncated_pose", good[:-5] + b"\x00", "bad_cobs"),
        ("pose_nan_t", _raw_frame(1, 0x02, 1, 2, _pose_payload(t=(nan, 0.0, 0.5))), "bad_value"),
        ("pose_inf_q", _raw_frame(1, 0x02, 1, 2, _pose_payload(q=(float("inf"), 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_not_unit_q", _raw_frame(1, 0x02, 1, 2, _pose_payload(q=(0.9, 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_zero_q", _raw_frame(1, 0x02, 1, 2, _pose_payload(q=(0.0, 0.0, 0.0, 0.0))), "bad_value"),
        ("pose_status_9", _raw_frame(1, 0x02, 1, 2, _pose_payload(status=9)), "bad_value"),
        ("status_status_4", _raw_frame(1, 0x03, 1, 2, struct.pack(P.ObjectStatus.FORMAT, 1, 4, 0, 0, 0)), "bad_value"),
        ("heartbeat_state_6", _raw_frame(1, 0x01, 1, 2, struct.pack(P.Heartbeat.FORMAT, 6, 0, 1.0, 1.0, 0)), "bad_value"),
        ("heartbeat_negative_rate", _raw_frame(1, 0x01, 1, 2, struct.pack(P.Heartbeat.FORMAT, 1, 0, -1.0, 1.0, 0)), "bad_value"),
        ("set_rate_negative", _raw_frame(1, 0x11, 1, 2, struct.pack("<f", -5.0)), "bad_value"),
        ("set_rate_nan", _raw_frame(1, 0x11, 1, 2, struct.pack("<f", nan)), "bad_value"),
        ("set_rate_inf", _raw_frame(1, 0x11, 1, 2, struct.pack("<f", float("inf"))), "bad_value"),
    ]


def streams() -> list[dict]:
    """Byte streams with the messages (by seq) and counters a receiver must report."""
    m = [P.encode(P.Ping(i, seq=i, timestamp_us=1000 * i)) for i in range(6)]
    pose = P.encode(P.Pose(2, seq=100, timestamp_us=5))
    out = []

    def add(name, data, seqs, **bad):
        counters = {"frames_ok": len(seqs), "frames_bad": sum(bad.values())}
        counters.update({r: bad.get(r, 0) for r in P.BAD_REASONS})
        out.append({"name": name, "hex": data.hex(), "seqs": seqs, "counters": counters})

    add("back_to_back", b"".join(m), [0, 1, 2, 3, 4, 5])
    add("single_delimiters", b"\x00" + b"".join(f[1:] for f in m), [0, 1, 2, 3, 4, 5])
    add("garbage_between", m[0] + b"\x13\x37\xff\x42" + m[1] + b"\x00\x00\x00" + m[2], [0, 1, 2], bad_cobs=1)
    add("leading_garbage_no_delimiter", b"\x99\x98\x97" + m[0][1:], [], bad_cobs=1)
    add("dropped_byte", m[0] + m[1][:5] + m[1][6:] + m[2], [0, 2], bad_cobs=1)
    add("inserted_byte", m[0] + m[1][:5] + b"\x55" + m[1][5:] + m[2], [0, 2], bad_cobs=1)
    add("lost_delimiter_between", m[0][:-1] + m[1][1:] + m[2], [2], bad_crc=1)
    add("long_garbage", m[3] + b"\x01" * 200 + m[4], [3, 4], bad_too_long=1)
    add("pose_then_truncated_then_pose", pose + pose[:40] + pose, [100, 100], bad_crc=1)
    add("empty_frames_only", b"\x00" * 10, [])
    return out


def build() -> dict[str, dict]:
    messages = [{"name": n, "message": P.message_fields(msg), "hex": P.encode(msg).hex()}
                for n, msg in valid_messages()]
    rejected = [{"name": n, "hex": data.hex(), "reason": reason} for n, data, reason in rejected_frames()]
    header = {"protocol_version": P.VERSION,
              "crc": {"name": "CRC-32C", "check_input": "123456789", "check": f"0x{CRC32C_CHECK:08X}"}}
    return {
        "messages.json": {**header, "vectors": messages},
        "rejected.json": {**header, "vectors": rejected},
        "streams.json": {**header, "vectors": streams()},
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
