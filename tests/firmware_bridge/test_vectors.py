"""The shared vectors, both ways, in Python (the C side: test_c.py)."""
import json

import numpy as np
import pytest

from firmware_bridge import protocol as P
from firmware_bridge.crc import crc32c
from firmware_bridge.vector_set import FROZEN_MESSAGES, VECTOR_DIR, build, load, message_from_fields, norm2_error_f32

MESSAGES = load("messages.json")["vectors"]
REJECTED = load("rejected.json")["vectors"]
STREAMS = load("streams.json")["vectors"]
QUAT_EDGE = load("quat_edge.json")


def test_files_match_their_definitions():
    """vectors/*.json are what vector_set builds (a layout change must rewrite them deliberately)."""
    for name, content in build().items():
        assert json.loads((VECTOR_DIR / name).read_text()) == content, name


def test_crc_check_value_recorded():
    crc = load("messages.json")["crc"]
    assert crc["name"] == "CRC-32C" and int(crc["check"], 16) == crc32c(crc["check_input"].encode())


def test_every_message_type_has_a_vector():
    assert {v["message"]["type"] for v in MESSAGES} == {t.name for t in P.MsgType}


@pytest.mark.parametrize("v", MESSAGES, ids=[v["name"] for v in MESSAGES])
def test_message_vector_both_ways(v):
    msg = message_from_fields(v["message"])
    assert P.encode(msg).hex() == v["hex"]  # fields -> bytes
    (got,) = P.Decoder().feed(bytes.fromhex(v["hex"]))  # bytes -> fields
    assert P.message_fields(got) == v["message"]


@pytest.mark.parametrize("v", REJECTED, ids=[v["name"] for v in REJECTED])
def test_rejected_vector(v):
    d = P.Decoder()
    assert d.feed(bytes.fromhex(v["hex"])) == []
    assert d.frames_bad == 1 and d.counters[v["reason"]] == 1, d.last_error


@pytest.mark.parametrize("v", STREAMS, ids=[v["name"] for v in STREAMS])
def test_stream_vector(v):
    d = P.Decoder()
    data = bytes.fromhex(v["hex"])
    out = [m for i in range(len(data)) for m in d.feed(data[i:i + 1])]  # byte at a time, like the C parser
    assert [m.seq for m in out] == v["seqs"]
    assert [P.message_fields(m) for m in out] == v["messages"]
    assert {k: d.counters[k] for k in v["counters"]} == v["counters"]


@pytest.mark.parametrize("v", QUAT_EDGE["vectors"], ids=[v["name"] for v in QUAT_EDGE["vectors"]])
def test_quat_edge_vector(v):
    """The binary32 |q| rule at its edge: Decoder, encoder and the recorded verdict agree (C: test_c.py)."""
    q = tuple(v["q"])
    assert P.quat_norm_ok(q) == v["accepted"]
    assert float(P.quat_norm2_error(q)) == v["norm2_error_f32"] == norm2_error_f32(q)
    d = P.Decoder()
    out = d.feed(bytes.fromhex(v["hex"]))
    if v["accepted"]:
        (msg,) = out
        assert msg.q == q and P.encode(msg).hex() == v["hex"]  # the encoder sends what receivers accept
    else:
        assert out == [] and d.counters["bad_value"] == 1, d.last_error
        with pytest.raises(ValueError, match="unit quaternion"):
            P.encode(P.Pose(7, q=q))


def test_quat_edge_set_pins_binary32_and_the_order():
    vs = QUAT_EDGE["vectors"]
    assert QUAT_EDGE["quat_norm2_tolerance_f32"] == float(P.QUAT_NORM2_TOLERANCE) == float(np.float32(0.002))
    kinds = {v["name"].rsplit("_", 1)[0] for v in vs}
    assert kinds == {"edge_high_accepted", "edge_high_refused", "edge_low_accepted", "edge_low_refused",
                     "double_accepts_refused", "double_refuses_accepted", "order_matters_accepted",
                     "order_matters_refused"}
    for v in vs:
        q = v["q"]
        double_ok = abs(sum(x * x for x in q) - 1.0) <= 0.002
        reversed_ok = abs(norm2_error_f32(q, (3, 2, 1, 0))) <= float(P.QUAT_NORM2_TOLERANCE)
        if v["name"].startswith("double_"):
            assert double_ok != v["accepted"], v["name"]
        if v["name"].startswith("order_"):
            assert reversed_ok != v["accepted"], v["name"]


def test_pose_vectors_cover_both_frames_and_record_the_older_verdicts():
    poses = [v for v in MESSAGES if v["message"]["type"] == "POSE"]
    assert {v["message"]["frame"] for v in poses} == {int(f) for f in P.TargetFrame}
    for key in ("v1_decoder", "v2_decoder"):
        assert all(v[key] == ("bad_too_long" if v in poses else "bad_version") for v in MESSAGES), key


def test_vectors_hold_several_instances_of_one_object_in_one_frame():
    """Instances 0, 1, 2 (POSE) and 3 (STATUS) of obj_id 5 in camera frame 2000, and the limits 254 / 255."""
    same = [v["message"] for v in MESSAGES if v["message"]["type"] in ("POSE", "STATUS")
            and (v["message"]["obj_id"], v["message"]["frame_seq"]) == (5, 2000)]
    assert [(m["type"], m["instance"]) for m in same] == [("POSE", 0), ("POSE", 1), ("POSE", 2), ("STATUS", 3)]
    assert len({tuple(m["t"]) for m in same if m["type"] == "POSE"}) == 3  # three poses, not one sent thrice
    assert {v["message"]["instance"] for v in MESSAGES if "instance" in v["message"]} >= {0, P.MAX_INSTANCE}
    reasons = {v["name"]: v["reason"] for v in REJECTED}
    assert reasons["pose_instance_255"] == reasons["status_instance_255"] == "bad_value"
    stream = next(v for v in STREAMS if v["name"] == "instances_of_one_object")
    got = [(m["obj_id"], m["frame_seq"], m["instance"]) for m in stream["messages"]]
    assert got == [(5, 2000, i) for i in range(4)]


@pytest.mark.parametrize("version", sorted(FROZEN_MESSAGES))
def test_older_vectors_are_frozen_frames_of_their_version(version):
    """vectors/v1_messages.json and v2_messages.json are never rebuilt: real frames (CRC intact, their version byte)."""
    from firmware_bridge.cobs import cobs_decode

    old = load(FROZEN_MESSAGES[version])
    assert old["protocol_version"] == version and FROZEN_MESSAGES[version] not in build()
    for v in old["vectors"]:
        body = cobs_decode(bytes.fromhex(v["hex"]).strip(b"\x00"))
        assert body[0] == version and crc32c(body[:-4]) == int.from_bytes(body[-4:], "little"), v["name"]
        assert "instance" not in v["message"] and ("frame" in v["message"]) == (v["message"]["type"] == "POSE"
                                                                                 and version >= 2)


def test_protocol_md_examples_are_the_vectors():
    """PROTOCOL.md section 5's bytes are the pose_typical and ping vectors, and it states the version."""
    import re

    doc = (VECTOR_DIR.parent / "PROTOCOL.md").read_text()
    assert doc.startswith(f"# rcvpose-edge serial pose protocol, version {P.VERSION}\n")
    by_name = {v["name"]: v["hex"] for v in MESSAGES}
    line = re.search(r"On the line \((\d+) bytes\):\n```\n(.*?)```", doc, re.S)
    assert int(line.group(1)) == P.MAX_FRAME and "".join(line.group(2).split()) == by_name["pose_typical"]
    body = re.search(r"Body \((\d+) bytes\):\n```\n(.*?)```", doc, re.S)
    hexes = "".join(re.findall(r"^((?:[0-9a-f]{2} )*[0-9a-f]{2})(?:\s{2,}|$)", body.group(2), re.M)).replace(" ", "")
    assert int(body.group(1)) == P.MAX_BODY and bytes.fromhex(hexes) == P.encode_body(
        message_from_fields(next(v["message"] for v in MESSAGES if v["name"] == "pose_typical")))
    ping = re.search(r"PING\(nonce 0xdeadbeef\), seq 1, timestamp_us 123456:\n`([0-9a-f ]+)`", doc)
    assert ping.group(1).replace(" ", "") == by_name["ping"]
