"""CRC-32C and COBS, the two building blocks of a frame."""
import pytest
from hypothesis import given, strategies as st

from firmware_bridge.cobs import CobsError, cobs_decode, cobs_encode
from firmware_bridge.crc import CRC32C_CHECK, crc32c


def test_crc32c_check_value():
    assert crc32c(b"123456789") == CRC32C_CHECK == 0xE3069283


def test_crc32c_known_values():
    # RFC 3720 (iSCSI) B.4 test patterns
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E


@given(st.binary(max_size=100), st.binary(max_size=100))
def test_crc32c_incremental(a, b):
    assert crc32c(b, crc32c(a)) == crc32c(a + b)


@pytest.mark.parametrize("raw, encoded", [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    (b"\x00" + bytes(range(1, 255)), b"\x01\xff" + bytes(range(1, 255)) + b"\x01"),
    (b"", b"\x01"),
])
def test_cobs_known_blocks(raw, encoded):
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@given(st.binary(max_size=600))
def test_cobs_round_trip_without_zeros(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


@pytest.mark.parametrize("block, why", [
    (b"", "empty"), (b"\x05\x11", "overruns"), (b"\x02\x00", "0x00 inside"), (b"\x03\x11\x00", "0x00 inside"),
])
def test_cobs_refuses_malformed(block, why):
    with pytest.raises(CobsError, match=why):
        cobs_decode(block)
