"""CRC-32C (Castagnoli), the frame check of the serial protocol.

Parameters (Rocksoft model, as in the CRC catalogue "CRC-32/ISCSI"):
width 32, poly 0x1EDC6F41 (reflected 0x82F63B78), init 0xFFFFFFFF,
refin = refout = true, xorout 0xFFFFFFFF, check("123456789") = 0xE3069283.
"""
from __future__ import annotations

CRC32C_POLY_REFLECTED = 0x82F63B78
CRC32C_CHECK = 0xE3069283


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ CRC32C_POLY_REFLECTED if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc32c(data: bytes, crc: int = 0) -> int:
    """CRC-32C of ``data``; pass a previous result as ``crc`` to continue it.

    crc_n = T[(crc_{n-1} ^ b_n) & 0xFF] ^ (crc_{n-1} >> 8), on the
    complemented register (init and final xor 0xFFFFFFFF).
    """
    reg = crc ^ 0xFFFFFFFF
    table = _TABLE
    for b in data:
        reg = table[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg ^ 0xFFFFFFFF
