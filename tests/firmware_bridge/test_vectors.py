"""The shared vectors, both ways, in Python (the C side: test_c.py)."""
import json

import pytest

from firmware_bridge import protocol as P
from firmware_bridge.crc import crc32c
from firmware_bridge.vector_set import VECTOR_DIR, build, load, message_from_fields

MESSAGES = load("messages.json")["vectors"]
REJECTED = load("rejected.json")["vectors"]
STREAMS = load("streams.json")["vectors"]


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
    assert {k: d.counters[k] for k in v["counters"]} == v["counters"]
