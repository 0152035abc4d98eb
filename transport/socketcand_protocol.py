"""The subset of the socketcand protocol (raw mode) that the rig's virtual CAN bus speaks.

ASCII over TCP, one command per ``< ... >`` (see docs/can_wire.md):

    server -> client  ``< hi >``                          on connect, sent alone
    client -> server  ``< open CHANNEL >``                answer ``< ok >`` (any channel name)
    client -> server  ``< rawmode >``                     answer ``< ok >``; frames flow from here on
    client -> server  ``< send ID DLC B0 B1 ... >``       ID hex (3 digits standard, 8 extended),
                                                          DLC 0..8, bytes hex
    server -> client  ``< frame ID SECONDS.USEC DATA >``  DATA = contiguous uppercase hex
    client -> server  ``< echo >``                        answer ``< echo >``

This module is the framing and parsing, without sockets or state: :func:`take_command` cuts the
next command out of a client's input buffer, :func:`parse_send` reads a ``send`` command and
:func:`format_frame` writes a ``frame`` line. The server (:mod:`transport.socketcand_server`)
keeps the connections and the handshake.
"""

from __future__ import annotations

__all__ = ["MAX_TOKEN_BYTES", "ProtocolError", "format_frame", "parse_send", "take_command"]

MAX_TOKEN_BYTES = 512  # longest legal command is ~60 bytes


class ProtocolError(ValueError):
    """A malformed command; the message says what is wrong with it."""


def take_command(buf: bytearray) -> tuple[list[str], bytes | None, bool]:
    """Remove the next ``< ... >`` command from the front of ``buf`` (in place).

    Returns ``(errors, token, more)``: what was wrong with the input skipped on the way (one
    message per skip, in order), the text between the brackets (None when no complete command is
    there) and whether to call again (False when ``buf`` holds nothing more to take yet).
    """
    errors: list[str] = []
    start = buf.find(b"<")
    if start < 0:
        if buf.strip():
            errors.append(f"data outside < >: {bytes(buf[:60])!r}")
        buf.clear()
        return errors, None, False
    if start > 0:
        if buf[:start].strip():
            errors.append(f"data outside < >: {bytes(buf[:min(start, 60)])!r}")
        del buf[:start]
    end = buf.find(b">", 1)
    nested = buf.find(b"<", 1, end if end >= 0 else len(buf))
    if nested >= 0:
        errors.append(f"unterminated command: {bytes(buf[:min(nested, 60)])!r}")
        del buf[:nested]
        return errors, None, True
    if end < 0:
        if len(buf) > MAX_TOKEN_BYTES:
            errors.append(f"command longer than {MAX_TOKEN_BYTES} bytes")
            buf.clear()
        return errors, None, False
    token = bytes(buf[1:end])
    del buf[:end + 1]
    return errors, token, True


def parse_send(words: list[str]) -> tuple[int, bool, bytes]:
    """``(can_id, is_extended_id, data)`` of the words of a ``send`` command (classic CAN only);
    ProtocolError if it is malformed."""
    if len(words) < 3:
        raise ProtocolError(f"send needs id and dlc: {' '.join(words)[:60]!r}")
    id_text, dlc_text = words[1], words[2]
    try:
        can_id = int(id_text, 16)
        dlc = int(dlc_text, 16)
        data = bytes(int(b, 16) for b in words[3:])
    except ValueError:
        raise ProtocolError(f"bad hex in {' '.join(words)[:60]!r}") from None
    extended = len(id_text) == 8
    if (not extended and len(id_text) > 3) or can_id < 0 \
            or can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise ProtocolError(f"bad CAN id {id_text!r}")
    if not 0 <= dlc <= 8 or len(data) != dlc or len(dlc_text) > 1:
        raise ProtocolError(f"dlc {dlc_text!r} does not match {len(data)} data bytes "
                            "(classic CAN, at most 8)")
    if any(len(b) > 2 for b in words[3:]):
        raise ProtocolError(f"data byte out of range in {' '.join(words)[:60]!r}")
    return can_id, extended, data


def format_frame(can_id: int, is_extended_id: bool, data: bytes, wall_time: float) -> bytes:
    """The ``< frame ID SECONDS.USEC DATA >`` line of a frame received at ``wall_time`` (time.time())."""
    seconds = int(wall_time)
    usec = int((wall_time - seconds) * 1e6)
    id_text = f"{can_id:08X}" if is_extended_id else f"{can_id:03X}"
    return f"< frame {id_text} {seconds}.{usec:06d} {data.hex().upper()} >".encode("ascii")
