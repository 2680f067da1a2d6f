"""firmware_bridge.protocol: messages, encode, validate, streaming Decoder."""
import math
import struct

import pytest

import numpy as np

from firmware_bridge import protocol as P
from firmware_bridge.vector_set import _raw_frame, f32, f32_step, valid_messages

ALL = [m for _, m in valid_messages()]


def test_pose_frame_is_66_bytes_and_every_frame_fits():
    pose = P.Pose(1, t=(0.1, 0.2, 0.3), q=(0.5, 0.5, 0.5, 0.5), seq=1, timestamp_us=2)
    assert len(P.encode(pose)) == P.MAX_FRAME == 66 == P.frame_size(P.MsgType.POSE)
    assert P.PAYLOAD_SIZES[P.MsgType.POSE] == 51 and P.MAX_BODY == 63 and P.MAX_ENCODED == 64
    assert P.PAYLOAD_SIZES[P.MsgType.STATUS] == 18 and P.frame_size(P.MsgType.STATUS) == 33
    for m in ALL:
        assert len(P.encode(m)) <= P.MAX_FRAME
    big = P.SelectObjects(tuple(range(P.MAX_SELECTED_OBJECTS)))
    assert len(P.encode(big)) == 64


def test_pose_frame_field_then_instance_are_the_last_payload_bytes():
    """v3 POSE = the v1 payload (49 bytes, same offsets) + frame (u8) at payload offset 49 (v2)
    + instance (u8) at payload offset 50 (v3)."""
    for frame in P.TargetFrame:
        body = P.encode_body(P.Pose(5, t=(0.1, 0.2, 0.3), frame=frame, instance=7, seq=1, timestamp_us=2))
        assert body[0] == P.VERSION == 3 and len(body) == 8 + 51 + 4
        assert body[8 + 49] == int(frame) and body[8 + 50] == 7
        assert P.decode(P.encode(P.Pose(5, frame=frame))).frame is frame
    assert [(f.name, int(f)) for f in P.TargetFrame] == [("CAMERA", 0), ("BASE", 1)]
    assert P.Pose(5).frame is P.TargetFrame.CAMERA  # the default
    assert P.Pose(5).instance == P.ObjectStatus(5).instance == 0  # the default


def test_status_instance_is_the_last_payload_byte():
    """v3 STATUS = the v2 payload (17 bytes, same offsets) + instance (u8) at payload offset 17."""
    body = P.encode_body(P.ObjectStatus(5, P.Status.ERROR, frame_seq=9, instance=3, seq=1, timestamp_us=2))
    assert len(body) == 8 + 18 + 4 and body[8 + 17] == 3


@pytest.mark.parametrize("make", [
    lambda i: P.Pose(5, P.Status.OK, 0.8, 2000, 66_700_000, 100, (0.1 * i, 0.0, 0.5), frame=P.TargetFrame.BASE,
                     instance=i, seq=i),
    lambda i: P.ObjectStatus(5, P.Status.ERROR, 0.0, 2000, 66_700_000, instance=i, seq=i),
], ids=["pose", "status"])
def test_instance_round_trips_over_its_whole_range(make):
    """Every instance 0..254 of one object in one camera frame, in one stream: each decoded as sent."""
    sent = [make(i) for i in range(P.MAX_INSTANCE + 1)]
    got = P.Decoder().feed(b"".join(P.encode(m) for m in sent))
    assert [m.instance for m in got] == list(range(P.MAX_INSTANCE + 1))
    assert got == [P.decode(P.encode(m)) for m in sent]


@pytest.mark.parametrize("mtype, payload", [
    (P.MsgType.POSE, struct.pack(P.Pose.FORMAT, 5, 0, 65535, 1, 2, 3, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0, 255)),
    (P.MsgType.STATUS, struct.pack(P.ObjectStatus.FORMAT, 5, 1, 0, 1, 2, 255)),
], ids=["pose", "status"])
def test_decoder_refuses_instance_255(mtype, payload):
    """255 is reserved: a CRC-correct frame carrying it is bad_value, nothing delivered, the stream goes on."""
    d = P.Decoder()
    after = P.encode(P.Ping(3, seq=3))
    assert d.feed(_raw_frame(P.VERSION, mtype, 1, 2, payload) + after) == [P.Ping(3, seq=3)]
    assert d.counters["bad_value"] == d.frames_bad == 1
    assert "instance=255 is outside the instance numbers [0, 254]" in d.last_error


def test_decoder_refuses_every_other_version_and_resumes():
    """A CRC-correct frame of any version but 3 is counted in bad_version and not delivered."""
    good = P.encode(P.Ping(1, seq=1))
    for version in range(256):
        if version == P.VERSION:
            continue
        d = P.Decoder()
        other = _raw_frame(version, P.MsgType.PING, 7, 8, struct.pack("<I", 9))
        out = d.feed(other + good)
        assert out == [P.Ping(1, seq=1)], version
        assert d.counters["bad_version"] == d.frames_bad == 1 and d.frames_ok == 1, version
        assert f"version {version}, this decoder speaks 3 only" in d.last_error
        with pytest.raises(P.DecodeError, match="bad_version"):
            P.decode(other)


def test_frame_layout_header_and_crc():
    m = P.Ping(0x01020304, seq=0x0506, timestamp_us=0x0708090A)
    body = P.encode_body(m)
    assert body[:8] == bytes([3, 0x10, 0x06, 0x05, 0x0A, 0x09, 0x08, 0x07])
    assert body[8:12] == bytes([4, 3, 2, 1])
    from firmware_bridge.crc import crc32c
    assert struct.unpack("<I", body[12:])[0] == crc32c(body[:12])
    frame = P.encode(m)
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]


@pytest.mark.parametrize("msg", ALL, ids=[n for n, _ in valid_messages()])
def test_round_trip(msg):
    assert P.decode(P.encode(msg)) == msg


def test_round_trip_rounds_to_wire_precision():
    p = P.Pose(2, P.Status.OK, 0.3, 1, 2, 3, (0.1, 0.2, 0.3), (0.6, 0.8, 0.0, 0.0))
    d = P.decode(P.encode(p))
    assert d.t == tuple(f32(v) for v in p.t) and d.q == tuple(f32(v) for v in p.q)
    assert d.confidence == math.floor(0.3 * 65535 + 0.5) / 65535
    assert abs(d.confidence - 0.3) <= 0.5 / 65535


@pytest.mark.parametrize("msg, field", [
    (P.Pose(1, q=(1.0, 0.0, 0.0, 0.1)), "q="),
    (P.Pose(1, q=(0.0, 0.0, 0.0, 0.0)), "q="),
    (P.Pose(1, t=(float("nan"), 0.0, 0.0)), r"t\[0\]"),
    (P.Pose(1, t=(0.0, 1e39, 0.0)), r"t\[1\]"),
    (P.Pose(1, confidence=1.5), "confidence"),
    (P.Pose(1, confidence=float("nan")), "confidence"),
    (P.Pose(70000), r"obj_id=70000 is outside the u16 object ids \[1, 65535\]"),
    (P.Pose(0), r"obj_id=0 is outside the u16 object ids \[1, 65535\]"),
    (P.Pose(-1), r"obj_id=-1 is outside"),
    (P.ObjectStatus(0), r"obj_id=0 is outside"),
    (P.ObjectStatus(65536), r"obj_id=65536 is outside"),
    (P.Pose(True), "obj_id must be an int"),
    (P.Pose(1, frame_seq=-1), "frame_seq"),
    (P.Pose(1, capture_ts_us=2**64), "capture_ts_us"),
    (P.Pose(1, latency_us=2**32), "latency_us"),
    (P.Pose(1, seq=65536), "seq"),
    (P.Pose(1, timestamp_us=2**32), "timestamp_us"),
    (P.Pose(1, status=7), "status"),
    (P.Pose(1, frame=2), r"frame=2 is not a TargetFrame"),
    (P.Pose(1, frame=-1), r"frame=-1 is not a TargetFrame"),
    (P.Pose(1, frame=True), r"frame=True is not a TargetFrame"),
    (P.Pose(1, instance=255), r"instance=255 is outside the instance numbers \[0, 254\]"),
    (P.Pose(1, instance=-1), r"instance=-1 is outside"),
    (P.Pose(1, instance=True), "instance must be an int"),
    (P.Pose(1, instance=1.0), "instance must be an int"),
    (P.ObjectStatus(1, instance=255), r"instance=255 is outside the instance numbers \[0, 254\]"),
    (P.ObjectStatus(1, instance=256), r"instance=256 is outside"),
    (P.Heartbeat(rate_limit_hz=-1.0), "rate_limit_hz"),
    (P.Heartbeat(state=9), "state"),
    (P.SetRate(float("inf")), "rate_hz"),
    (P.SetRate(-2.0), "rate_hz"),
    (P.SelectObjects(tuple(range(25))), "at most 24"),
    (P.SelectObjects((1, 70000)), r"obj_ids\[1\]"),
    (P.Ping(-1), "nonce"),
])
def test_encode_refuses_bad_fields_by_name(msg, field):
    with pytest.raises(ValueError, match=field):
        P.encode(msg)


def test_obj_id_range_sent_and_received():
    """Senders send obj_id 1..65535 (BOP ids start at 1); receivers take any u16, as the C side does."""
    for oid in (1, 65535):
        assert P.decode(P.encode(P.Pose(oid))).obj_id == oid
        assert P.decode(P.encode(P.ObjectStatus(oid))).obj_id == oid
    frame = _raw_frame(P.VERSION, P.MsgType.STATUS, 0, 0, struct.pack(P.ObjectStatus.FORMAT, 0, 1, 0, 0, 0, 0))
    (got,) = P.Decoder().feed(frame)
    assert got.obj_id == 0
    with pytest.raises(ValueError, match="obj_id=0"):
        P.encode(got)


def test_quat_rule_is_binary32():
    """|q|^2 - 1 is computed and compared in float32 (PROTOCOL.md section 4; vectors: quat_edge.json)."""
    assert P.QUAT_NORM2_TOLERANCE.dtype == np.float32 and float(P.QUAT_NORM2_TOLERANCE) == f32(0.002)
    inside = (f32_step(1.0, 8384), 0.0, 0.0, 0.0)  # w = 1 + 8384 ulp: w*w - 1 = 16776 x 2^-23 in float32
    outside = (f32_step(1.0, 8385), 0.0, 0.0, 0.0)  # 16778 x 2^-23 > 0.002
    assert float(P.quat_norm2_error(inside)) == 16776 * 2.0**-23
    assert float(P.quat_norm2_error(outside)) == 16778 * 2.0**-23
    assert P.quat_norm_ok(inside) is True and P.quat_norm_ok(outside) is False
    batch = np.array([inside, outside, (np.nan, 0.0, 0.0, 0.0), (1e30, 0.0, 0.0, 0.0), (1e39, 0.0, 0.0, 0.0)])
    assert P.quat_norm_ok(batch).tolist() == [True, False, False, False, False]  # no overflow warning either


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        P.encode("POSE")


def test_pose_needs_3_and_4_values():
    with pytest.raises(ValueError, match="t needs 3"):
        P.Pose(1, t=(1.0, 2.0))
    with pytest.raises(ValueError, match="q needs 4"):
        P.Pose(1, q=(1.0, 0.0, 0.0))


def test_decoder_any_chunking_gives_the_same_messages():
    stream = b"".join(P.encode(m) for m in ALL) + b"\x13\x37" + P.encode(ALL[0])
    whole = P.Decoder().feed(stream)
    assert whole == ALL + [ALL[0]]
    for step in (1, 2, 3, 7, 63, 64, 65):
        d = P.Decoder()
        out = []
        for i in range(0, len(stream), step):
            out += d.feed(stream[i:i + step])
        assert out == whole, step
        assert d.counters["bytes"] == len(stream)
        assert d.frames_ok == len(ALL) + 1 and d.frames_bad == 1


def test_decoder_counts_and_bounds_a_long_run():
    d = P.Decoder()
    assert d.feed(b"\x01" * 100_000) == []
    assert len(d._buf) <= P.MAX_ENCODED and d.frames_bad == 0
    out = d.feed(P.encode(ALL[0]))
    assert out == [ALL[0]]
    assert d.counters["bad_too_long"] == 1 and d.frames_bad == 1
    assert str(P.MAX_ENCODED) in d.last_error


def test_decoder_ignores_empty_frames():
    d = P.Decoder()
    assert d.feed(b"\x00" * 50) == []
    assert d.frames_bad == 0 and d.frames_ok == 0


def test_decode_single_frame_errors():
    with pytest.raises(P.DecodeError, match="bad_cobs"):
        P.decode(P.encode(ALL[0]) + P.encode(ALL[1]))
    frame = bytearray(P.encode(ALL[0]))
    frame[10] ^= 1
    with pytest.raises(P.DecodeError) as e:
        P.decode(bytes(frame))
    assert e.value.reason in ("bad_crc", "bad_cobs")


def test_message_fields_use_protocol_names():
    d = P.message_fields(ALL[1])
    assert d["type"] == "POSE" and set(d) == {"type", "obj_id", "status", "confidence", "frame_seq", "capture_ts_us",
                                               "latency_us", "t", "q", "frame", "instance", "seq",
                                               "timestamp_us"}
    assert isinstance(d["status"], int) and isinstance(d["t"], list)
    assert type(d["frame"]) is int and d["frame"] == 0 and d["instance"] == 0
