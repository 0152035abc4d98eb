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

Every complaint about the input has a *kind* (one of :data:`ERROR_KINDS`, a short stable word
the server counts per client) and a message (what exactly was wrong, for the log).
"""

from __future__ import annotations

__all__ = ["ERROR_KINDS", "MAX_TOKEN_BYTES", "ProtocolError", "format_frame", "parse_send",
           "take_command"]

MAX_TOKEN_BYTES = 512  # longest legal command is ~60 bytes

# The kinds of malformed input, as counted per client (framing, then command, then ``send``).
ERROR_KINDS = (
    "outside_brackets",    # bytes outside any < ... >
    "unterminated",        # a '<' with no '>' before the next '<'
    "too_long",            # more than MAX_TOKEN_BYTES without a '>'
    "non_ascii",           # a command that is not ASCII
    "empty",               # < >
    "unsupported",         # an unknown command, or one out of place (open twice, send before open, ...)
    "bad_channel",         # open with a channel name that is not printable or longer than 64
    "send_short",          # send without id or dlc
    "bad_hex",             # a number in a send that is not hexadecimal
    "bad_id",              # a standard id above 0x7FF, or an id of 4..7 or more than 8 digits
    "bad_dlc",             # dlc above 8, of more than one digit, or not the number of data bytes
    "bad_byte",            # a data byte of more than two hex digits
)


class ProtocolError(ValueError):
    """A malformed command; the message says what is wrong with it, ``kind`` which of
    :data:`ERROR_KINDS` it is."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def take_command(buf: bytearray) -> tuple[list[tuple[str, str]], bytes | None, bool]:
    """Remove the next ``< ... >`` command from the front of ``buf`` (in place).

    Returns ``(errors, token, more)``: what was wrong with the input skipped on the way (one
    ``(kind, message)`` per skip, in order), the text between the brackets (None when no complete
    command is there) and whether to call again (False when ``buf`` holds nothing more to take yet).
    """
    errors: list[tuple[str, str]] = []
    start = buf.find(b"<")
    if start < 0:
        if buf.strip():
            errors.append(("outside_brackets", f"data outside < >: {bytes(buf[:60])!r}"))
        buf.clear()
        return errors, None, False
    if start > 0:
        if buf[:start].strip():
            errors.append(("outside_brackets", f"data outside < >: {bytes(buf[:min(start, 60)])!r}"))
        del buf[:start]
    end = buf.find(b">", 1)
    nested = buf.find(b"<", 1, end if end >= 0 else len(buf))
    if nested >= 0:
        errors.append(("unterminated", f"unterminated command: {bytes(buf[:min(nested, 60)])!r}"))
        del buf[:nested]
        return errors, None, True
    if end < 0:
        if len(buf) > MAX_TOKEN_BYTES:
            errors.append(("too_long", f"command longer than {MAX_TOKEN_BYTES} bytes"))
            buf.clear()
        return errors, None, False
    token = bytes(buf[1:end])
    del buf[:end + 1]
    return errors, token, True


# every one- and two-digit hex text of a byte (either case): a byte word is looked up, not parsed
# (int(..., 16) would also take a sign or an underscore; the lookup takes hex digits only)
_HEX_DIGITS = "0123456789abcdefABCDEF"
_BYTE_VALUE = {**{a: int(a, 16) for a in _HEX_DIGITS}, **{a + b: int(a + b, 16) for a in _HEX_DIGITS for b in _HEX_DIGITS}}


def parse_send(words: list[str]) -> tuple[int, bool, bytes]:
    """``(can_id, is_extended_id, data)`` of the words of a ``send`` command (classic CAN only);
    ProtocolError if it is malformed."""
    if len(words) < 3:
        raise ProtocolError("send_short", f"send needs id and dlc: {' '.join(words)[:60]!r}")
    id_text, dlc_text = words[1], words[2]
    try:
        data = bytes([_BYTE_VALUE[b] for b in words[3:]])
    except KeyError:
        if max(map(len, words[3:])) > 2:
            raise ProtocolError("bad_byte", f"data byte out of range in {' '.join(words)[:60]!r}") from None
        raise ProtocolError("bad_hex", f"bad hex in {' '.join(words)[:60]!r}") from None
    try:
        # isalnum() first: int(..., 16) also takes a sign and underscores ("+1", "1_0")
        if not (id_text.isalnum() and dlc_text.isalnum()):
            raise ValueError
        can_id = int(id_text, 16)
        dlc = int(dlc_text, 16)
    except ValueError:
        raise ProtocolError("bad_hex", f"bad hex in {' '.join(words)[:60]!r}") from None
    extended = len(id_text) == 8
    if (not extended and len(id_text) > 3) or can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise ProtocolError("bad_id", f"bad CAN id {id_text!r}")
    if not 0 <= dlc <= 8 or len(data) != dlc or len(dlc_text) > 1:
        raise ProtocolError("bad_dlc", f"dlc {dlc_text!r} does not match {len(data)} data bytes "
                            "(classic CAN, at most 8)")
    return can_id, extended, data


def format_frame(can_id: int, is_extended_id: bool, data: bytes, wall_time: float) -> bytes:
    """The ``< frame ID SECONDS.USEC DATA >`` line of a frame received at ``wall_time`` (time.time())."""
    seconds = int(wall_time)
    usec = int((wall_time - seconds) * 1e6)
    id_text = f"{can_id:08X}" if is_extended_id else f"{can_id:03X}"
    return f"< frame {id_text} {seconds}.{usec:06d} {data.hex().upper()} >".encode("ascii")
