"""The Bourns ACE-128 (EAW0J-B24-AE0128L) absolute encoder's output code.

The ACE-128 has eight contacts P1…P8 riding on one code track. Its output is neither binary nor a plain Gray
code: Bourns' data sheet tabulates, for each of the 128 positions, which contacts are closed. The table has
a simple structure that we use instead of copying 128 rows: contact P(k+1) reads the same track as P1, 16
positions ahead. So the P1 column of the table, read down all 128 positions, is the whole code:

    position   0         16        32        48        64        80        96        112     127
    P1 track   11000000  00111111  11110000  00001111  11100000  00011111  11111111  11111111
               11111111  00000000  11111100  00000011  10000000  01111000  00000110  00000001
               (two rows of eight bytes; each byte is eight positions, most significant bit first)

    P1 ▔▔▁▁▁▁▁▁▁▁▔▔▔▔▔▔ …   closed (▔ = 1) or open, position by position
    P2 = P1 read 16 positions ahead, P3 32 ahead, … P8 112 ahead.

A reading is an 8-bit number with P1 in bit 0 … P8 in bit 7 (the wiring order of `pins` in config.yaml).
Adjacent positions differ in exactly one contact (tests/test_ace128.py checks this and that the 128 codes are
distinct), so a reading caught between positions is always one of its two neighbours; the other 128 of the
256 possible readings never occur on a healthy encoder and are counted as invalid.
"""

from __future__ import annotations

COUNTS_PER_REV = 128
INVALID = -1

_P1_TRACK_BYTES = (
    0b11000000, 0b00111111, 0b11110000, 0b00001111, 0b11100000, 0b00011111, 0b11111111, 0b11111111,
    0b11111111, 0b00000000, 0b11111100, 0b00000011, 0b10000000, 0b01111000, 0b00000110, 0b00000001,
)  # fmt: skip


def _p1(position: int) -> int:
    position %= COUNTS_PER_REV
    return (_P1_TRACK_BYTES[position // 8] >> (7 - position % 8)) & 1


def _code(position: int) -> int:
    """The 8-bit reading at a position: contact P(k+1) sees the P1 track at position + 16·k."""
    return sum(_p1(position + 16 * k) << k for k in range(8))


CODE_OF_POSITION: tuple[int, ...] = tuple(_code(p) for p in range(COUNTS_PER_REV))
POSITION_OF_CODE: tuple[int, ...] = tuple(
    CODE_OF_POSITION.index(c) if c in CODE_OF_POSITION else INVALID for c in range(256)
)


def decode(reading: int) -> int:
    """Position 0…127 of an 8-bit reading (P1 = bit 0), or INVALID (-1) for a code the encoder never gives."""
    return POSITION_OF_CODE[reading & 0xFF]


def encode(position: int) -> int:
    """The 8-bit reading the encoder gives at a position (for fakes and tests)."""
    return CODE_OF_POSITION[position % COUNTS_PER_REV]


def reading_from_bits(bits: list[int] | tuple[int, ...]) -> int:
    """An 8-bit reading from eight contact states, P1 first."""
    return sum((1 if b else 0) << k for k, b in enumerate(bits))
