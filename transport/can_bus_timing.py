"""The CAN bit-timing model: how many bits a classic CAN data frame takes on the bus.

Bit stuffing included (a complemented bit after every 5 equal bits, over SOF to CRC), with the
CRC-15 computed over the frame's real bit stream, so that bus load and transmission times are exact
at a given bit rate. Also the arbitration order of identifiers (lowest wins, standard before
extended with the same base id).
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = [
    "DEFAULT_BITRATE_BPS",
    "arbitration_key",
    "can_frame_bit_bounds",
    "can_frame_bit_count",
    "crc15_can",
]

DEFAULT_BITRATE_BPS = 500_000
_CRC15_POLY = 0x4599
_INTERFRAME_SPACE_BITS = 3
_TAIL_BITS = 10  # CRC delimiter, ACK slot, ACK delimiter, 7 bits end of frame


def _crc15_bit(crc: int, bit: int) -> int:
    feedback = bit ^ ((crc >> 14) & 1)
    crc = (crc << 1) & 0x7FFF
    return crc ^ _CRC15_POLY if feedback else crc


def crc15_can(bits: Sequence[int]) -> int:
    """CAN CRC-15 (poly 0x4599, init 0) over a sequence of bits, first bit first."""
    crc = 0
    for bit in bits:
        crc = _crc15_bit(crc, bit)
    return crc


# The bus server counts the bits of every frame it carries; bit by bit in Python that was about
# 180 us of its 560 us per lockstep tick. Both the CRC and the stuffing are state machines, so they
# advance a byte at a time through tables made once here, from the state after the frame's header
# (_header, kept per id and DLC); the bit-by-bit forms above and in the tests are the reference
# they are checked against.
def _crc15_byte_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = 0
        for i in range(8):
            crc = _crc15_bit(crc, (byte >> (7 - i)) & 1)
        table.append(crc)
    return table


_CRC15_TABLE = _crc15_byte_table()

# Stuffing state: 0 before the first bit, else 2 * run_length + last bit with run_length 1..4 (a
# fifth equal bit is followed by a stuff bit, which starts a run of one of the complement).
_STUFF_STATES = 10


def _stuff_bit(state: int, bit: int) -> tuple[int, int]:
    """(next state, stuff bits added) after one bit."""
    run_len, last = divmod(state, 2)
    run_len = run_len + 1 if state and bit == last else 1
    if run_len == 5:
        return 2 * 1 + (1 - bit), 1
    return 2 * run_len + bit, 0


def _stuff_table(width: int) -> list[tuple[int, int]]:
    """(next state, stuff bits added) after each ``width``-bit value, at ``state * 2**width + value``."""
    table = []
    for state in range(_STUFF_STATES):
        for value in range(1 << width):
            st, added = state, 0
            for i in range(width):
                st, a = _stuff_bit(st, (value >> (width - 1 - i)) & 1)
                added += a
            table.append((st, added))
    return table


_STUFF_TABLE = _stuff_table(8)
_STUFF_TABLE_7 = _stuff_table(7)   # the CRC's last 7 bits (its first 8 go through the byte table)

# The arbitration and control fields are the same for every frame of an id and DLC: their CRC,
# stuffing state, stuff bits and length are computed bit by bit once and kept (a bounded cache:
# whatever ids a client sends, it holds at most _HEADER_CACHE_MAX entries). A frame then costs
# its data bytes and CRC through the tables.
_HEADER_CACHE_MAX = 4096
_headers: dict[tuple[int, bool, int], tuple[int, int, int, int]] = {}


def _header(can_id: int, is_extended_id: bool, dlc: int) -> tuple[int, int, int, int]:
    """(CRC, stuffing state, stuff bits, bits) after SOF, arbitration and control fields."""
    key = (can_id, is_extended_id, dlc)
    got = _headers.get(key)
    if got is not None:
        return got
    if is_extended_id:
        # base id, SRR 1, IDE 1, extension, RTR 0, r1 0, r0 0
        value, nbits = ((can_id >> 18) << 23) | (0b11 << 21) | ((can_id & 0x3FFFF) << 3), 1 + 11 + 2 + 18 + 3
    else:
        value, nbits = can_id << 3, 1 + 11 + 3   # base id, RTR 0, IDE 0, r0 0
    value, nbits = (value << 4) | dlc, nbits + 4
    crc = state = stuffed = 0
    for i in range(nbits):
        bit = (value >> (nbits - 1 - i)) & 1
        crc = _crc15_bit(crc, bit)
        state, a = _stuff_bit(state, bit)
        stuffed += a
    if len(_headers) >= _HEADER_CACHE_MAX:
        _headers.clear()
    got = _headers[key] = (crc, state, stuffed, nbits)
    return got


def can_frame_bit_bounds(dlc: int) -> tuple[int, int]:
    """Fewest and most bits a standard-id classic CAN data frame of ``dlc`` bytes takes on the bus
    (no stuff bits / worst-case stuffing, interframe space included): 47 + 8 dlc, plus at most
    (34 + 8 dlc - 1) // 4 stuff bits (Davis et al. 2007)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0 to 8 data bytes, got {dlc}")
    base = 47 + 8 * dlc
    return base, base + (34 + 8 * dlc - 1) // 4


def can_frame_bit_count(can_id: int, data: bytes | bytearray, is_extended_id: bool = False,
                        include_interframe_space: bool = True) -> int:
    """Number of bits a classic CAN data frame occupies on the bus, stuff bits included.

    Builds the frame's bit stream (SOF, arbitration and control fields, data, CRC-15), counts the
    stuff bits inserted after every 5 equal bits, and adds CRC delimiter, ACK, end of frame and (by
    default) the 3-bit interframe space. A standard frame with 8 data bytes takes 111..135 bits.
    """
    dlc = len(data)
    if dlc > 8:
        raise ValueError(f"classic CAN carries at most 8 data bytes, got {dlc}")
    if is_extended_id:
        if not 0 <= can_id <= 0x1FFFFFFF:
            raise ValueError(f"extended id 0x{can_id:X} out of range")
    elif not 0 <= can_id <= 0x7FF:
        raise ValueError(f"standard id 0x{can_id:X} out of range")
    crc, state, stuffed, nbits = _header(can_id, is_extended_id, dlc)
    crc_table, stuff_table = _CRC15_TABLE, _STUFF_TABLE
    for byte in data:
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF]
        state, a = stuff_table[state * 256 + byte]
        stuffed += a
    # the CRC is stuffed too (SOF to the CRC's last bit): its high 8 bits, then its low 7
    state, a = stuff_table[state * 256 + (crc >> 7)]
    stuffed += a
    stuffed += _STUFF_TABLE_7[state * 128 + (crc & 0x7F)][1]
    total = nbits + 8 * dlc + 15 + stuffed + _TAIL_BITS
    if include_interframe_space:
        total += _INTERFRAME_SPACE_BITS
    return total


def arbitration_key(can_id: int, is_extended_id: bool) -> int:
    """Lower key wins arbitration: compares base id, then SRR/IDE (standard beats extended), then
    the 18 extension bits."""
    if is_extended_id:
        return ((can_id >> 18) << 19) | (1 << 18) | (can_id & 0x3FFFF)
    return can_id << 19
