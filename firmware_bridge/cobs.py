"""COBS (Consistent Overhead Byte Stuffing, Cheshire & Baker 1999).

COBS removes every 0x00 from a block so that 0x00 can delimit frames: after
garbage or a lost byte the receiver resynchronises at the next 0x00.
The encoded block is split into runs: a code byte c (1..255) is followed by
c-1 non-zero data bytes; c < 255 means a 0x00 follows the run in the
decoded data (except after the last run). Overhead: 1 byte per 254.
"""
from __future__ import annotations


class CobsError(ValueError):
    """An encoded block that no COBS encoder can have produced."""


def cobs_encode(data: bytes) -> bytes:
    """Encode ``data`` (any bytes) into a block without 0x00.

    len(out) = len(data) + 1 + len(data) // 254 at most.
    """
    out = bytearray()
    code_pos = 0
    out.append(0)  # placeholder for the first code byte
    code = 1
    for b in data:
        if b == 0:
            out[code_pos] = code
            code_pos = len(out)
            out.append(0)
            code = 1
            continue
        out.append(b)
        code += 1
        if code == 0xFF:
            out[code_pos] = code
            code_pos = len(out)
            out.append(0)
            code = 1
    out[code_pos] = code
    return bytes(out)


def cobs_decode(block: bytes) -> bytes:
    """Decode one COBS block (the bytes between two 0x00 delimiters).

    Raises CobsError on a 0x00 inside the block or a run that overruns it.
    """
    out = bytearray()
    i = 0
    n = len(block)
    if n == 0:
        raise CobsError("empty COBS block")
    while i < n:
        code = block[i]
        if code == 0:
            raise CobsError(f"0x00 inside COBS block at offset {i}")
        end = i + code
        if end > n:
            raise CobsError(f"COBS run of {code - 1} bytes at offset {i} overruns the {n}-byte block")
        run = block[i + 1:end]
        if 0 in run:
            raise CobsError(f"0x00 inside COBS block after offset {i}")
        out += run
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)
