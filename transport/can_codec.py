"""Encode and decode the vehicle CAN frames defined in ``vehicle.dbc``.

The DBC is the one schema of the vehicle CAN link. Every message is a classic CAN data frame with an
11-bit identifier and DLC 8; byte 0 is a CRC-8 SAE J1850 (AUTOSAR E2E profile 1/2 polynomial) over the
frame id (2 bytes, little endian) and bytes 1..7, and bits 8..11 are an alive counter that the sender
increments by 1 modulo 16 for every transmission of that message. ``docs/can_wire.md`` describes the
layout for peers written in other languages.

``VehicleCanCodec.encode`` fills in the counter and the CRC; ``VehicleCanCodec.decode`` checks id, DLC
and CRC and raises ``FrameError`` (a ``ValueError``) on any of them. Checking the alive counter sequence
is the receiver's job (it knows what it received before); ``alive_counter_delta`` gives the step.
"""

from __future__ import annotations

import importlib.resources
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message
from cantools.database.errors import DecodeError, EncodeError
from cantools.database.errors import Error as CantoolsError

from .crc import crc8_autosar_frame

__all__ = [
    "ALIVE_COUNTER_MODULO",
    "ALIVE_COUNTER_SIGNAL",
    "CRC_SIGNAL",
    "DecodedFrame",
    "FrameError",
    "VehicleCanCodec",
    "alive_counter_delta",
    "default_dbc_path",
]

CRC_SIGNAL = "CRC"
ALIVE_COUNTER_SIGNAL = "AliveCounter"
ALIVE_COUNTER_MODULO = 16
FRAME_LENGTH = 8
_PROTECTION_SIGNALS = frozenset((CRC_SIGNAL, ALIVE_COUNTER_SIGNAL))
_DBC_RESOURCE = "vehicle.dbc"


class FrameError(ValueError):
    """A received CAN frame is not a valid vehicle CAN frame (unknown id, wrong DLC, CRC mismatch...)."""


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """A checked and decoded vehicle CAN frame.

    ``signals`` holds the physical values (DBC units) of the payload signals, without ``CRC`` and
    ``AliveCounter``; those are in ``crc`` and ``alive_counter``. ``timestamp`` is the receive time that
    the bus put on the ``can.Message`` (seconds; for python-can's socketcand and socketcan interfaces,
    wall-clock time). ``data`` is the raw 8-byte payload.
    """

    name: str
    frame_id: int
    signals: dict[str, float | int]
    alive_counter: int
    crc: int
    timestamp: float
    data: bytes = field(default=b"", repr=False)


def alive_counter_delta(previous: int, current: int) -> int:
    """Step of the alive counter from ``previous`` to ``current`` (0..15).

    1 is the normal step; 0 means the same frame again (repeated or stale); n > 1 means n - 1 frames
    of that message were lost (or the sender restarted).
    """
    for value in (previous, current):
        if not 0 <= value < ALIVE_COUNTER_MODULO:
            raise ValueError(f"alive counter {value} outside 0..{ALIVE_COUNTER_MODULO - 1}")
    return (current - previous) % ALIVE_COUNTER_MODULO


def default_dbc_path() -> str:
    """File system path of the packaged ``vehicle.dbc`` (next to this module)."""
    return os.fspath(importlib.resources.files(__package__).joinpath(_DBC_RESOURCE))


@dataclass(frozen=True, slots=True)
class _MessageSpec:
    message: Message
    name: str
    frame_id: int
    signal_names: tuple[str, ...]  # payload signals, DBC order, without CRC / AliveCounter
    signal_set: frozenset[str]
    limits: dict[str, tuple[float, float]]
    packing: tuple | None = None   # _packing(message): the payload signals laid out for _packed_payload / _unpacked_signals


def _packing(message: Message) -> tuple | None:
    """Per payload signal (name, conversion, start bit, bit mask, raw range, the scaled range as
    cantools' strict check draws it, raw values of its value table), when every one is an Intel
    integer signal; None otherwise (cantools then packs that message)."""
    fields = []
    for sig in message.signals:
        if sig.name in _PROTECTION_SIGNALS:
            continue
        if sig.byte_order != "little_endian" or sig.is_float:
            return None
        raw_lo, raw_hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
            else (0, (1 << sig.length) - 1)
        tol = abs(sig.conversion.scale) * 1e-6   # cantools' own tolerance (Message._assert_signal_values_valid)
        fields.append((sig.name, sig.conversion, sig.start, (1 << sig.length) - 1, raw_lo, raw_hi,
                       -math.inf if sig.minimum is None else sig.minimum - tol,
                       math.inf if sig.maximum is None else sig.maximum + tol,
                       frozenset(sig.conversion.choices or ())))
    return tuple(fields)


_PLAIN_NUMBERS = frozenset((int, float, bool))   # what _packed_payload packs; anything else goes to cantools


def _packed_payload(packing: tuple, values: Mapping[str, Any], alive: int) -> bytes | None:
    """The 8 payload bytes (CRC byte 0) that cantools' strict encode makes of ``values``, packed
    here without its per-call checks and bit tables (half the plant's encode time), or None for
    anything but plain numbers within range, which then go through cantools and its errors."""
    acc = alive << 8
    for name, conversion, start, mask, raw_lo, raw_hi, lo, hi, choices in packing:
        value = values[name]
        if type(value) not in _PLAIN_NUMBERS:
            return None
        raw = conversion.numeric_scaled_to_raw(value)
        if type(raw) is not int or not raw_lo <= raw <= raw_hi:
            return None
        if not (raw in choices or lo <= value <= hi):
            return None
        acc |= (raw & mask) << start
    return acc.to_bytes(FRAME_LENGTH, "little")


def _unpacked_signals(packing: tuple, data: bytes) -> dict[str, Any]:
    """The payload signals of ``data`` as cantools' ``decode_simple(decode_choices=False)`` gives
    them (the same conversions, so the same values and types), in DBC order."""
    acc = int.from_bytes(data, "little")
    out = {}
    for name, conversion, start, mask, raw_lo, _raw_hi, _lo, _hi, _choices in packing:
        raw = (acc >> start) & mask
        if raw_lo < 0 and raw > mask >> 1:   # two's complement
            raw -= mask + 1
        out[name] = conversion.raw_to_scaled(raw, False)
    return out


def _sealed(spec: _MessageSpec, data: bytearray) -> can.Message:
    """The frame of ``data`` (CRC byte still to fill) with its CRC, as it goes on the bus."""
    data[0] = crc8_autosar_frame(spec.frame_id, data[1:])
    return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, dlc=FRAME_LENGTH,
                       data=data, is_rx=False)


class VehicleCanCodec:
    """Codec for the vehicle CAN messages of one DBC (by default the packaged ``vehicle.dbc``).

    The per-message alive counters live in the codec instance, so one process should use one codec per
    bus. Not thread safe for encoding the same message from several threads.
    """

    def __init__(self, dbc_path: str | os.PathLike[str] | None = None) -> None:
        if dbc_path is None:
            text = importlib.resources.files(__package__).joinpath(_DBC_RESOURCE).read_text(
                encoding="utf-8")
            self._dbc_path = default_dbc_path()
            try:
                self._db: Database = cantools.database.load_string(text, database_format="dbc",
                                                                   strict=True)
            except CantoolsError as exc:
                raise ValueError(f"packaged {_DBC_RESOURCE} does not load: {exc}") from exc
        else:
            self._dbc_path = os.fspath(dbc_path)
            try:
                db = cantools.database.load_file(self._dbc_path, database_format="dbc", strict=True)
            except (CantoolsError, OSError, UnicodeDecodeError) as exc:
                raise ValueError(f"cannot load DBC {self._dbc_path}: {exc}") from exc
            if not isinstance(db, Database):
                raise ValueError(f"{self._dbc_path} is not a CAN database")
            self._db = db
        self._by_name: dict[str, _MessageSpec] = {}
        self._by_id: dict[int, _MessageSpec] = {}
        for message in sorted(self._db.messages, key=lambda m: m.frame_id):
            spec = self._check_layout(message)
            self._by_name[spec.name] = spec
            self._by_id[spec.frame_id] = spec
        if not self._by_name:
            raise ValueError(f"DBC {self._dbc_path} defines no messages")
        self._next_counter: dict[str, int] = dict.fromkeys(self._by_name, 0)
        self._last_decoded: dict[int, tuple] = {}   # frame id -> (payload key, signals) of the last frame decoded

    def _check_layout(self, message: Message) -> _MessageSpec:
        where = f"DBC {self._dbc_path}, message {message.name} (0x{message.frame_id:X})"
        if message.is_extended_frame or message.frame_id > 0x7FF:
            raise ValueError(f"{where}: the vehicle CAN uses 11-bit identifiers only")
        if message.is_fd or message.length != FRAME_LENGTH:
            raise ValueError(f"{where}: every message must be a classic CAN frame with DLC 8")
        if message.is_multiplexed() or message.is_container:
            raise ValueError(f"{where}: multiplexed and container messages are not supported")
        by_name = {s.name: s for s in message.signals}
        crc = by_name.get(CRC_SIGNAL)
        if (crc is None or crc.start != 0 or crc.length != 8 or crc.byte_order != "little_endian"
                or crc.is_signed or crc.scale != 1 or crc.offset != 0):
            raise ValueError(f"{where}: needs an unsigned signal {CRC_SIGNAL} at start bit 0, "
                             "8 bits, Intel, scale 1, offset 0")
        counter = by_name.get(ALIVE_COUNTER_SIGNAL)
        if (counter is None or counter.start != 8 or counter.length != 4
                or counter.byte_order != "little_endian" or counter.is_signed
                or counter.scale != 1 or counter.offset != 0):
            raise ValueError(f"{where}: needs an unsigned signal {ALIVE_COUNTER_SIGNAL} at start "
                             "bit 8, 4 bits, Intel, scale 1, offset 0")
        names = tuple(s.name for s in message.signals if s.name not in _PROTECTION_SIGNALS)
        limits: dict[str, tuple[float, float]] = {}
        for signal in message.signals:
            if signal.name in _PROTECTION_SIGNALS:
                continue
            if signal.minimum is None or signal.maximum is None:
                raise ValueError(f"{where}: signal {signal.name} needs a minimum and a maximum")
            limits[signal.name] = (signal.minimum, signal.maximum)
        return _MessageSpec(message=message, name=message.name, frame_id=message.frame_id,
                            signal_names=names, signal_set=frozenset(names), limits=limits,
                            packing=_packing(message))

    # ------------------------------------------------------------------ lookup

    @property
    def dbc_path(self) -> str:
        """Path of the DBC this codec was loaded from."""
        return self._dbc_path

    @property
    def database(self) -> Database:
        """The underlying cantools database (read only by convention)."""
        return self._db

    def _spec(self, name: str | int) -> _MessageSpec:
        if isinstance(name, str):
            spec = self._by_name.get(name)
        elif isinstance(name, int) and not isinstance(name, bool):
            spec = self._by_id.get(name)
        else:
            raise ValueError(f"message must be given by name or frame id, got {name!r}")
        if spec is None:
            shown = f"0x{name:X}" if isinstance(name, int) else repr(name)
            raise ValueError(f"unknown vehicle CAN message {shown}; known: "
                             + ", ".join(f"{n} (0x{s.frame_id:X})" for n, s in self._by_name.items()))
        return spec

    def message_names(self) -> list[str]:
        """Names of all messages, in frame id order."""
        return list(self._by_name)

    def frame_id(self, name: str) -> int:
        """11-bit identifier of message ``name``."""
        return self._spec(name).frame_id

    def message_name(self, frame_id: int) -> str:
        """Name of the message with identifier ``frame_id``."""
        return self._spec(frame_id).name

    def signal_names(self, name: str | int) -> list[str]:
        """Payload signal names of a message (without CRC and AliveCounter), in DBC order."""
        return list(self._spec(name).signal_names)

    def _check_node(self, node: str) -> None:
        nodes = [n.name for n in self._db.nodes]
        if node not in nodes:
            raise ValueError(f"unknown node {node!r}; the DBC defines {', '.join(nodes)}")

    def messages_sent_by(self, node: str) -> list[str]:
        """Names of the messages whose DBC sender is ``node``, in frame id order."""
        self._check_node(node)
        return [n for n, s in self._by_name.items() if node in s.message.senders]

    def messages_received_by(self, node: str) -> list[str]:
        """Names of the messages that list ``node`` as a receiver of any signal, in frame id order."""
        self._check_node(node)
        return [n for n, s in self._by_name.items() if node in s.message.receivers]

    def cycle_time_s(self, name: str | int) -> float:
        """Cycle time of a message in seconds (DBC attribute GenMsgCycleTime)."""
        spec = self._spec(name)
        if not spec.message.cycle_time:
            raise ValueError(f"message {spec.name} has no GenMsgCycleTime in {self._dbc_path}")
        return spec.message.cycle_time / 1000.0

    # ------------------------------------------------------------------ encode / decode

    def encode(self, name: str | int, signals: Mapping[str, Any], counter: int | None = None, *,
               clamp: bool = False) -> can.Message:
        """Encode message ``name`` from physical signal values into a ``can.Message``.

        Every payload signal of the message must be given (ValueError names the missing ones and any
        unknown ones). ``counter`` None uses and advances this codec's alive counter of that message
        (0, 1, ..., 15, 0, ...); an explicit ``counter`` (0..15) is used as given and leaves the
        automatic sequence alone. Values outside the DBC minimum/maximum raise ValueError unless
        ``clamp`` is true, which saturates them to the range first. Non-finite values always raise.
        """
        spec = self._spec(name)
        given = signals.keys()
        if not clamp and given == spec.signal_set:
            # the common case (exactly the message's signals, no clamping): checked for finite
            # values only, and packed from ``signals`` as given
            for signal_name in spec.signal_names:
                value = signals[signal_name]
                if isinstance(value, float) and not math.isfinite(value):
                    raise ValueError(f"{spec.name}.{signal_name}: non-finite value {value!r}")
            return self._sealed_frame(spec, signals, counter)
        reserved = _PROTECTION_SIGNALS.intersection(given)
        if reserved:
            raise ValueError(f"{spec.name}: {', '.join(sorted(reserved))} are filled in by the codec; "
                             "pass the alive counter as counter=")
        missing = [s for s in spec.signal_names if s not in given]
        unknown = sorted(set(given) - spec.signal_set)
        if missing or unknown:
            parts = []
            if missing:
                parts.append("missing signals " + ", ".join(missing))
            if unknown:
                parts.append("unknown signals " + ", ".join(unknown))
            raise ValueError(f"{spec.name}: " + "; ".join(parts)
                             + f" (expected {', '.join(spec.signal_names)})")
        values: dict[str, Any] = {}
        for signal_name in spec.signal_names:
            value = signals[signal_name]
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{spec.name}.{signal_name}: non-finite value {value!r}")
            if clamp and isinstance(value, (int, float)):
                low, high = spec.limits[signal_name]
                value = low if value < low else high if value > high else value
            values[signal_name] = value
        return self._sealed_frame(spec, values, counter)

    def _sealed_frame(self, spec: _MessageSpec, values: Mapping[str, Any], counter: int | None) -> can.Message:
        """The frame of checked ``values`` with its alive counter (see :meth:`encode`) and CRC."""
        if counter is None:
            alive = self._next_counter[spec.name]
            self._next_counter[spec.name] = (alive + 1) % ALIVE_COUNTER_MODULO
        else:
            if isinstance(counter, bool) or not isinstance(counter, int) \
                    or not 0 <= counter < ALIVE_COUNTER_MODULO:
                raise ValueError(f"{spec.name}: alive counter must be an int in "
                                 f"0..{ALIVE_COUNTER_MODULO - 1}, got {counter!r}")
            alive = counter
        payload = None if spec.packing is None else _packed_payload(spec.packing, values, alive)
        return _sealed(spec, bytearray(payload if payload is not None else self._cantools_payload(spec, values, alive)))

    @staticmethod
    def _cantools_payload(spec: _MessageSpec, values: dict[str, Any], alive: int) -> bytes:
        """The payload (CRC byte 0) as cantools' strict encode makes it, or its error as ValueError."""
        try:
            return spec.message.encode({**values, CRC_SIGNAL: 0, ALIVE_COUNTER_SIGNAL: alive},
                                       scaling=True, padding=False, strict=True)
        except (EncodeError, ValueError, TypeError, OverflowError) as exc:
            raise ValueError(f"{spec.name}: cannot encode: {exc}") from exc

    def next_copy(self, msg: can.Message) -> can.Message:
        """``msg`` (a frame this codec encoded) again with its message's next alive counter and a
        fresh CRC: what :meth:`encode` makes of the same signals, without encoding them again
        (``--rate-scale``'s copies). The layout is the one every message has (``_check_layout``):
        the counter in the low nibble of byte 1, the CRC in byte 0."""
        spec = self._by_id[msg.arbitration_id]
        alive = self._next_counter[spec.name]
        self._next_counter[spec.name] = (alive + 1) % ALIVE_COUNTER_MODULO
        data = bytearray(msg.data)
        data[1] = (data[1] & 0xF0) | alive
        return _sealed(spec, data)

    def decode(self, msg: can.Message) -> DecodedFrame:
        """Check and decode a received frame; raise ``FrameError`` saying why a frame is rejected."""
        if msg.is_error_frame:
            raise FrameError(f"error frame (id 0x{msg.arbitration_id:X}) is not a vehicle CAN frame")
        if msg.is_remote_frame:
            raise FrameError(f"remote frame for id 0x{msg.arbitration_id:X} is not used on the "
                             "vehicle CAN")
        if msg.is_fd:
            raise FrameError(f"CAN FD frame id 0x{msg.arbitration_id:X}: the vehicle CAN is classic CAN")
        if msg.is_extended_id:
            raise FrameError(f"extended (29-bit) id 0x{msg.arbitration_id:08X}: the vehicle CAN uses "
                             "11-bit ids only")
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None:
            raise FrameError(f"unknown frame id 0x{msg.arbitration_id:03X} (not in {self._dbc_path})")
        data = bytes(msg.data)
        if msg.dlc != FRAME_LENGTH or len(data) != FRAME_LENGTH:
            raise FrameError(f"{spec.name} (0x{spec.frame_id:03X}): wrong DLC {msg.dlc} "
                             f"with {len(data)} data bytes, expected {FRAME_LENGTH}")
        expected = crc8_autosar_frame(spec.frame_id, data[1:])
        if data[0] != expected:
            raise FrameError(f"{spec.name} (0x{spec.frame_id:03X}): CRC mismatch, expected "
                             f"0x{expected:02X}, got 0x{data[0]:02X} (data {data.hex()})")
        # the payload but the counter (its layout: _check_layout) as the last frame of this id had,
        # as --rate-scale's copies do: the same signals, without cantools decoding them again
        key = (data[1] & 0xF0, data[2:])
        last = self._last_decoded.get(spec.frame_id)
        if last is not None and last[0] == key:
            return DecodedFrame(name=spec.name, frame_id=spec.frame_id, signals=dict(last[1]),
                                alive_counter=data[1] & 0x0F, crc=data[0], timestamp=float(msg.timestamp),
                                data=data)
        if spec.packing is not None:
            decoded = _unpacked_signals(spec.packing, data)
            crc, alive = data[0], data[1] & 0x0F   # their layout: _check_layout
        else:
            decoded = self._cantools_signals(spec, data)
            crc = decoded.pop(CRC_SIGNAL)
            alive = decoded.pop(ALIVE_COUNTER_SIGNAL)
        self._last_decoded[spec.frame_id] = (key, dict(decoded))
        return DecodedFrame(name=spec.name, frame_id=spec.frame_id, signals=decoded,
                            alive_counter=int(alive), crc=int(crc), timestamp=float(msg.timestamp),
                            data=data)

    @staticmethod
    def _cantools_signals(spec: _MessageSpec, data: bytes) -> dict[str, Any]:
        """Every signal of ``data`` (CRC and AliveCounter too) as cantools decodes it."""
        try:
            return spec.message.decode_simple(data, decode_choices=False, scaling=True)
        except (DecodeError, ValueError) as exc:
            raise FrameError(f"{spec.name} (0x{spec.frame_id:03X}): cannot decode "
                             f"{data.hex()}: {exc}") from exc

    # ------------------------------------------------------------------ recording

    def recorded_form(self, decoded: DecodedFrame) -> dict[str, Any]:
        """The JSON-ready form of a decoded frame that the recorder writes (see ``json_schema``)."""
        return {
            "frame_id": decoded.frame_id,
            "data_hex": decoded.data.hex(),
            "alive_counter": decoded.alive_counter,
            "crc": decoded.crc,
            "signals": dict(decoded.signals),
        }

    def recorded_json(self, msg: can.Message) -> bytes | None:
        """``recorded_form(decode(msg))`` as the compact JSON ``runtime.control_plane.encode_json``
        makes of it, byte for byte, for a frame this codec has just encoded (its sender records
        it): the signals unpacked and written straight, without the receiver's checks or a JSON
        encoder (two thirds of recording a sent frame). None for a message cantools packs, or a
        value that is not a plain int or float (the caller then records the decoded form)."""
        spec = self._by_id.get(msg.arbitration_id)
        if spec is None or spec.packing is None:
            return None
        data = bytes(msg.data)
        parts = []
        for name, value in _unpacked_signals(spec.packing, data).items():
            kind = type(value)
            if kind is float:
                if not math.isfinite(value):
                    return None
                parts.append(f'"{name}":{float.__repr__(value)}')
            elif kind is int:
                parts.append(f'"{name}":{int.__repr__(value)}')
            else:
                return None
        return (f'{{"frame_id":{spec.frame_id},"data_hex":"{data.hex()}","alive_counter":{data[1] & 0x0F},'
                f'"crc":{data[0]},"signals":{{{",".join(parts)}}}}}').encode()

    def json_schema(self, name: str | int) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of ``recorded_form`` for one message."""
        spec = self._spec(name)
        message = spec.message
        signal_props: dict[str, Any] = {}
        for signal in message.signals:
            if signal.name in _PROTECTION_SIGNALS:
                continue
            integral = (float(signal.scale).is_integer() and float(signal.offset).is_integer()
                        and not signal.is_float)
            unit = signal.unit if signal.unit and signal.unit != "-" else "dimensionless"
            description = f"unit: {unit}; scale {signal.scale:g}, offset {signal.offset:g}"
            if signal.comment:
                description += f". {signal.comment}"
            signal_props[signal.name] = {
                "type": "integer" if integral else "number",
                "minimum": signal.minimum,
                "maximum": signal.maximum,
                "description": description,
            }
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"vehicle_can.{spec.name}",
            "description": (message.comment or spec.name)
                           + f" CAN id 0x{spec.frame_id:03X}, DLC {FRAME_LENGTH}, sent by "
                           + ", ".join(message.senders)
                           + f", cycle {message.cycle_time} ms.",
            "type": "object",
            "properties": {
                "frame_id": {"type": "integer", "const": spec.frame_id,
                             "description": "11-bit CAN identifier"},
                "data_hex": {"type": "string", "pattern": "^[0-9a-f]{16}$",
                             "description": "the 8 data bytes as lowercase hex, byte 0 first"},
                "alive_counter": {"type": "integer", "minimum": 0,
                                  "maximum": ALIVE_COUNTER_MODULO - 1,
                                  "description": "alive counter, bits 8..11"},
                "crc": {"type": "integer", "minimum": 0, "maximum": 255,
                        "description": "CRC-8 SAE J1850 over the frame id (2 bytes LE) and bytes 1..7"},
                "signals": {
                    "type": "object",
                    "properties": signal_props,
                    "required": list(spec.signal_names),
                    "additionalProperties": False,
                },
            },
            "required": ["frame_id", "data_hex", "alive_counter", "crc", "signals"],
            "additionalProperties": False,
        }
