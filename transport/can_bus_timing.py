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


def crc15_can(bits: Sequence[int]) -> int:
    """CAN CRC-15 (poly 0x4599, init 0) over a sequence of bits, first bit first."""
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= _CRC15_POLY
    return crc


def _bits_of(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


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
        bits = [0] + _bits_of(can_id >> 18, 11) + [1, 1] + _bits_of(can_id & 0x3FFFF, 18) + [0, 0, 0]
    else:
        if not 0 <= can_id <= 0x7FF:
            raise ValueError(f"standard id 0x{can_id:X} out of range")
        bits = [0] + _bits_of(can_id, 11) + [0, 0, 0]
    bits += _bits_of(dlc, 4)
    for byte in data:
        bits += _bits_of(byte, 8)
    bits += _bits_of(crc15_can(bits), 15)
    stuff = 0
    run_bit = -1
    run_len = 0
    for bit in bits:
        if bit == run_bit:
            run_len += 1
        else:
            run_bit, run_len = bit, 1
        if run_len == 5:
            # the stuff bit is the complement and starts the next run
            stuff += 1
            run_bit, run_len = 1 - bit, 1
    total = len(bits) + stuff + _TAIL_BITS
    if include_interframe_space:
        total += _INTERFRAME_SPACE_BITS
    return total


def arbitration_key(can_id: int, is_extended_id: bool) -> int:
    """Lower key wins arbitration: compares base id, then SRR/IDE (standard beats extended), then
    the 18 extension bits."""
    if is_extended_id:
        return ((can_id >> 18) << 19) | (1 << 18) | (can_id & 0x3FFFF)
    return can_id << 19
