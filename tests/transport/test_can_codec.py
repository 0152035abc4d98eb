"""Unit tests of the vehicle CAN schema, CRC and codec (no sockets)."""

from __future__ import annotations

import itertools
import math
import time
import zlib

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transport.can_codec import (
    ALIVE_COUNTER_MODULO,
    DecodedFrame,
    FrameError,
    VehicleCanCodec,
    alive_counter_delta,
    default_dbc_path,
)
from transport.crc import crc8_autosar_frame, crc8_sae_j1850, crc32

EXPECTED_LAYOUT = {
    # name: (id, sender, {signal: (start, length, signed, scale, unit)})
    "SteeringCommand": (0x101, "ECU", {
        "SteerAngleCmd": (12, 16, True, 0.0001, "rad"),
        "CmdValid": (28, 1, False, 1, "-"),
        "SafetyFilterActive": (29, 1, False, 1, "-"),
    }),
    "LongitudinalCommand": (0x102, "ECU", {
        "DriveTorqueCmd": (12, 16, False, 1, "Nm"),
        "BrakeTorqueCmd": (28, 16, False, 1, "Nm"),
        "CmdValid": (44, 1, False, 1, "-"),
        "EmergencyBrake": (45, 1, False, 1, "-"),
    }),
    "VehicleDynamics": (0x201, "PLANT", {
        "LongitudinalSpeed": (12, 16, True, 0.01, "m/s"),
        "YawRate": (28, 16, True, 0.0001, "rad/s"),
        "LongAccel": (44, 16, True, 0.001, "m/s^2"),
    }),
    "VehicleMotion": (0x202, "PLANT", {
        "LatAccel": (12, 16, True, 0.001, "m/s^2"),
        "LateralSpeed": (28, 16, True, 0.001, "m/s"),
        "SteerAngle": (44, 16, True, 0.0001, "rad"),
    }),
    "WheelSpeeds": (0x203, "PLANT", {
        "WheelSpeedFront": (12, 16, True, 0.01, "rad/s"),
        "WheelSpeedRear": (28, 16, True, 0.01, "rad/s"),
    }),
    "VehiclePosition": (0x204, "PLANT", {
        "PosX": (12, 24, True, 0.001, "m"),
        "PosY": (36, 24, True, 0.001, "m"),
    }),
    "VehicleHeading": (0x205, "PLANT", {
        "Yaw": (12, 16, True, 0.0001, "rad"),
    }),
}


@pytest.fixture(scope="module")
def codec() -> VehicleCanCodec:
    return VehicleCanCodec()


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(default_dbc_path(), strict=True)


def signal_defs(db, name):
    return [s for s in db.get_message_by_name(name).signals if s.name not in ("CRC", "AliveCounter")]


def raw_range(signal) -> tuple[int, int]:
    low = round((signal.minimum - signal.offset) / signal.scale)
    high = round((signal.maximum - signal.offset) / signal.scale)
    return low, high


def physical(signal, raw: int) -> float | int:
    value = raw * signal.scale + signal.offset
    return int(value) if float(signal.scale).is_integer() else value


# ---------------------------------------------------------------------------- CRC

def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_crc8_reference_vectors_autosar():
    # AUTOSAR SWS CRC library, CRC8 (SAE J1850) example table
    vectors = {
        bytes([0x00, 0x00, 0x00, 0x00]): 0x59,
        bytes([0xF2, 0x01, 0x83]): 0x37,
        bytes([0x0F, 0xAA, 0x00, 0x55]): 0x79,
        bytes([0x00, 0xFF, 0x55, 0x11]): 0xB8,
        bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]): 0xCB,
        bytes([0x92, 0x6B, 0x55]): 0x8C,
        bytes([0xFF, 0xFF, 0xFF, 0xFF]): 0x74,
    }
    for data, expected in vectors.items():
        assert crc8_sae_j1850(data) == expected, data.hex()


def bitwise_crc8(data: bytes) -> int:
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


@given(st.binary(max_size=64))
def test_crc8_table_matches_bitwise_definition(data):
    assert crc8_sae_j1850(data) == bitwise_crc8(data)


@given(st.binary(max_size=32), st.binary(max_size=32))
def test_crc8_can_be_continued(a, b):
    assert crc8_sae_j1850(b, start=crc8_sae_j1850(a) ^ 0xFF) == crc8_sae_j1850(a + b)


@given(st.integers(0, 0x7FF), st.binary(min_size=7, max_size=7))
def test_crc8_frame_covers_data_id_little_endian_then_bytes(frame_id, data):
    assert crc8_autosar_frame(frame_id, data) == crc8_sae_j1850(frame_id.to_bytes(2, "little") + data)


def test_crc8_frame_argument_checks():
    with pytest.raises(ValueError, match="11-bit"):
        crc8_autosar_frame(0x800, bytes(7))
    with pytest.raises(ValueError, match="7 bytes"):
        crc8_autosar_frame(0x101, bytes(8))


def test_crc32_is_ieee():
    assert crc32(b"123456789") == 0xCBF43926
    assert crc32(b"abc" * 100) == zlib.crc32(b"abc" * 100)
    assert crc32(b"def", crc32(b"abc")) == crc32(b"abcdef")


# ---------------------------------------------------------------------------- DBC

def test_dbc_loads_strict_and_matches_the_specification(db):
    assert sorted(m.name for m in db.messages) == sorted(EXPECTED_LAYOUT)
    assert {n.name for n in db.nodes} == {"ECU", "PLANT"}
    assert db.buses[0].baudrate == 500_000
    for name, (frame_id, sender, signals) in EXPECTED_LAYOUT.items():
        message = db.get_message_by_name(name)
        assert message.frame_id == frame_id
        assert not message.is_extended_frame and not message.is_fd
        assert message.length == 8
        assert message.senders == [sender]
        assert message.receivers == ({"PLANT"} if sender == "ECU" else {"ECU"})
        assert message.cycle_time == 10
        assert message.comment
        by_name = {s.name: s for s in message.signals}
        assert set(by_name) == set(signals) | {"CRC", "AliveCounter"}
        crc, counter = by_name["CRC"], by_name["AliveCounter"]
        assert (crc.start, crc.length, crc.is_signed) == (0, 8, False)
        assert (counter.start, counter.length, counter.is_signed) == (8, 4, False)
        for sig_name, (start, length, signed, scale, unit) in signals.items():
            sig = by_name[sig_name]
            assert (sig.start, sig.length, sig.is_signed, sig.scale, sig.unit) == \
                (start, length, signed, scale, unit), sig_name
            assert sig.start >= 12
        for sig in message.signals:
            assert sig.byte_order == "little_endian"
            assert sig.offset == 0
            assert sig.minimum is not None and sig.maximum is not None
            assert sig.unit, f"{name}.{sig.name} has no unit"
            assert sig.comment, f"{name}.{sig.name} has no comment"


def test_every_signal_fits_and_none_overlap(db):
    for message in db.messages:
        used = set()
        for sig in message.signals:
            bits = set(range(sig.start, sig.start + sig.length))
            assert max(bits) < 64, f"{message.name}.{sig.name} runs past the 8 data bytes"
            assert not used & bits, f"{message.name}.{sig.name} overlaps"
            used |= bits
            # the DBC range must be representable in the raw bits
            low, high = raw_range(sig)
            raw_low = -(1 << (sig.length - 1)) if sig.is_signed else 0
            raw_high = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
            assert raw_low <= low <= high <= raw_high, f"{message.name}.{sig.name}"


def test_specified_ranges(db):
    drive = db.get_message_by_name("LongitudinalCommand").get_signal_by_name("DriveTorqueCmd")
    brake = db.get_message_by_name("LongitudinalCommand").get_signal_by_name("BrakeTorqueCmd")
    assert (drive.minimum, drive.maximum) == (0, 12000)
    assert (brake.minimum, brake.maximum) == (0, 20000)
    yaw = db.get_message_by_name("VehicleHeading").get_signal_by_name("Yaw")
    assert yaw.minimum <= -math.pi and yaw.maximum >= math.pi
    assert yaw.maximum - math.pi < yaw.scale


# ---------------------------------------------------------------------------- codec helpers

def test_helpers(codec):
    assert codec.message_names() == ["SteeringCommand", "LongitudinalCommand", "VehicleDynamics",
                                     "VehicleMotion", "WheelSpeeds", "VehiclePosition",
                                     "VehicleHeading"]
    assert codec.messages_sent_by("ECU") == ["SteeringCommand", "LongitudinalCommand"]
    assert codec.messages_received_by("PLANT") == ["SteeringCommand", "LongitudinalCommand"]
    assert codec.messages_sent_by("PLANT") == codec.messages_received_by("ECU") == \
        ["VehicleDynamics", "VehicleMotion", "WheelSpeeds", "VehiclePosition", "VehicleHeading"]
    assert all(codec.cycle_time_s(n) == pytest.approx(0.010) for n in codec.message_names())
    assert codec.frame_id("VehicleHeading") == 0x205
    assert codec.message_name(0x101) == "SteeringCommand"
    assert codec.signal_names("WheelSpeeds") == ["WheelSpeedFront", "WheelSpeedRear"]
    with pytest.raises(ValueError, match="unknown node"):
        codec.messages_sent_by("GATEWAY")
    with pytest.raises(ValueError, match="unknown vehicle CAN message 'Nope'"):
        codec.cycle_time_s("Nope")


def test_codec_loads_an_explicit_path_and_rejects_a_bad_one(tmp_path):
    assert VehicleCanCodec(default_dbc_path()).message_names() == VehicleCanCodec().message_names()
    bad = tmp_path / "bad.dbc"
    bad.write_text(open(default_dbc_path(), encoding="utf-8").read().replace(
        " SG_ AliveCounter : 8|4@1+ (1,0) [0|15] \"-\" PLANT\n SG_ SteerAngleCmd",
        " SG_ AliveCounter : 8|3@1+ (1,0) [0|7] \"-\" PLANT\n SG_ SteerAngleCmd", 1))
    with pytest.raises(ValueError, match="AliveCounter at start bit 8, 4 bits"):
        VehicleCanCodec(bad)
    with pytest.raises(ValueError, match="cannot load DBC"):
        VehicleCanCodec(tmp_path / "missing.dbc")


# ---------------------------------------------------------------------------- round trips

def check_round_trip(codec, db, name, values, counter=None):
    msg = codec.encode(name, values, counter=counter)
    assert isinstance(msg, can.Message)
    assert msg.arbitration_id == codec.frame_id(name) and not msg.is_extended_id
    assert msg.dlc == 8 and len(msg.data) == 8
    assert msg.data[0] == crc8_autosar_frame(msg.arbitration_id, bytes(msg.data[1:]))
    decoded = codec.decode(msg)
    assert decoded.name == name and decoded.frame_id == msg.arbitration_id
    assert set(decoded.signals) == set(values)
    for sig in signal_defs(db, name):
        assert decoded.signals[sig.name] == pytest.approx(values[sig.name], abs=sig.scale / 2 + 1e-12)
    if counter is not None:
        assert decoded.alive_counter == counter
    assert decoded.crc == msg.data[0]
    assert decoded.data == bytes(msg.data)
    return decoded


def test_round_trip_extremes_of_every_signal(codec, db):
    for name in codec.message_names():
        sigs = signal_defs(db, name)
        for which in ("minimum", "maximum", "zero", "mixed"):
            values = {}
            for k, sig in enumerate(sigs):
                pick = which if which != "mixed" else ("minimum", "maximum")[k % 2]
                values[sig.name] = 0 if pick == "zero" else getattr(sig, pick)
            for counter in (0, 15):
                check_round_trip(codec, db, name, values, counter)


def test_extreme_raw_bits(codec, db):
    """Min and max of 16- and 24-bit signed signals end up as 0x8000.. / 0x7FFF.. in the frame."""
    msg = codec.encode("VehiclePosition", {"PosX": -8388.608, "PosY": 8388.607}, counter=15)
    word = int.from_bytes(msg.data, "little")
    assert (word >> 8) & 0xF == 15
    assert (word >> 12) & 0xFFFFFF == 0x800000
    assert (word >> 36) & 0xFFFFFF == 0x7FFFFF
    assert word >> 60 == 0
    msg = codec.encode("LongitudinalCommand", {"DriveTorqueCmd": 12000, "BrakeTorqueCmd": 20000,
                                               "CmdValid": 1, "EmergencyBrake": 1}, counter=3)
    word = int.from_bytes(msg.data, "little")
    assert ((word >> 12) & 0xFFFF, (word >> 28) & 0xFFFF) == (12000, 20000)
    assert ((word >> 44) & 1, (word >> 45) & 1, word >> 46) == (1, 1, 0)


@st.composite
def message_and_values(draw):
    db = cantools.database.load_file(default_dbc_path(), strict=True)
    name = draw(st.sampled_from(sorted(EXPECTED_LAYOUT)))
    values = {}
    for sig in signal_defs(db, name):
        low, high = raw_range(sig)
        values[sig.name] = physical(sig, draw(st.integers(low, high)))
    return name, values, draw(st.integers(0, ALIVE_COUNTER_MODULO - 1))


@settings(max_examples=300, deadline=None)
@given(message_and_values())
def test_round_trip_random(codec, db, case):
    name, values, counter = case
    check_round_trip(codec, db, name, values, counter)


@settings(max_examples=200, deadline=None)
@given(message_and_values(), st.integers(1, 40))
def test_next_copy_is_what_encode_makes_of_the_same_signals(case, copies):
    """--rate-scale's copies: the frame with the next counter and a fresh CRC, byte for byte what a
    second codec encoding the same signals again gives, and the counters go on from either."""
    name, values, _ = case
    by_copy, by_encode = VehicleCanCodec(), VehicleCanCodec()
    msg = by_copy.encode(name, values)
    frames = [bytes(msg.data)]
    for _ in range(copies):
        msg = by_copy.next_copy(msg)
        frames.append(bytes(msg.data))
    assert frames == [bytes(by_encode.encode(name, values).data) for _ in range(copies + 1)]
    assert by_copy.encode(name, values).data == by_encode.encode(name, values).data
    assert by_copy.decode(msg).signals == by_copy.decode(by_copy.encode(name, values, counter=0)).signals


def test_a_copy_decoded_from_the_last_frames_signals_is_still_checked():
    codec = VehicleCanCodec()
    first = codec.encode("VehiclePosition", {"PosX": 1.0, "PosY": 2.0})
    assert codec.decode(first).signals == {"PosX": 1.0, "PosY": 2.0}
    copy = codec.next_copy(first)
    d = codec.decode(copy)
    assert (d.signals, d.alive_counter, d.crc) == ({"PosX": 1.0, "PosY": 2.0}, 1, copy.data[0])
    d.signals["PosX"] = 99.0   # a caller's change does not reach the next decode
    assert codec.decode(codec.next_copy(copy)).signals == {"PosX": 1.0, "PosY": 2.0}
    bad = bytearray(copy.data)
    bad[0] ^= 0xFF
    with pytest.raises(FrameError, match="CRC mismatch"):
        codec.decode(can.Message(arbitration_id=copy.arbitration_id, data=bad, is_extended_id=False))
    other = codec.encode("VehiclePosition", {"PosX": -3.0, "PosY": 2.0})
    assert codec.decode(other).signals == {"PosX": -3.0, "PosY": 2.0}


def test_alive_counter_increments_modulo_16_per_message():
    codec = VehicleCanCodec()
    steer = {"SteerAngleCmd": 0.1, "CmdValid": 1, "SafetyFilterActive": 0}
    heading = {"Yaw": 1.0}
    counters = [codec.decode(codec.encode("SteeringCommand", steer)).alive_counter for _ in range(40)]
    assert counters == [i % 16 for i in range(40)]
    # an explicit counter is used as given and leaves the automatic sequence alone
    assert codec.decode(codec.encode("SteeringCommand", steer, counter=9)).alive_counter == 9
    assert codec.decode(codec.encode("SteeringCommand", steer)).alive_counter == 40 % 16
    # other messages have their own sequence
    assert codec.decode(codec.encode("VehicleHeading", heading)).alive_counter == 0
    for bad in (16, -1, 1.0, True):
        with pytest.raises(ValueError, match="alive counter"):
            codec.encode("VehicleHeading", heading, counter=bad)


def test_alive_counter_delta():
    assert alive_counter_delta(3, 4) == 1
    assert alive_counter_delta(15, 0) == 1
    assert alive_counter_delta(7, 7) == 0
    assert alive_counter_delta(14, 2) == 4
    with pytest.raises(ValueError):
        alive_counter_delta(16, 0)


def test_encode_argument_errors(codec):
    with pytest.raises(ValueError, match="missing signals SafetyFilterActive"):
        codec.encode("SteeringCommand", {"SteerAngleCmd": 0.0, "CmdValid": 1})
    with pytest.raises(ValueError, match=r"missing signals DriveTorqueCmd, BrakeTorqueCmd, CmdValid"):
        codec.encode("LongitudinalCommand", {"EmergencyBrake": 0})
    with pytest.raises(ValueError, match="unknown signals Speed"):
        codec.encode("VehicleHeading", {"Yaw": 0.0, "Speed": 1.0})
    with pytest.raises(ValueError, match="filled in by the codec"):
        codec.encode("VehicleHeading", {"Yaw": 0.0, "CRC": 0})
    with pytest.raises(ValueError, match="non-finite"):
        codec.encode("VehicleHeading", {"Yaw": math.nan})
    with pytest.raises(ValueError, match="non-finite"):
        codec.encode("VehicleDynamics", {"LongitudinalSpeed": math.inf, "YawRate": 0, "LongAccel": 0})
    with pytest.raises(ValueError, match="cannot encode") as info:
        codec.encode("VehicleHeading", {"Yaw": 3.2})
    assert isinstance(info.value.__cause__, cantools.database.errors.EncodeError)
    with pytest.raises(ValueError, match="cannot encode"):
        codec.encode("LongitudinalCommand", {"DriveTorqueCmd": 12001, "BrakeTorqueCmd": 0,
                                             "CmdValid": 1, "EmergencyBrake": 0})
    with pytest.raises(ValueError, match="unknown vehicle CAN message 0x7FF"):
        codec.encode(0x7FF, {})


def test_encode_clamp_saturates_to_the_dbc_range(codec):
    decoded = codec.decode(codec.encode("LongitudinalCommand",
                                        {"DriveTorqueCmd": 50000, "BrakeTorqueCmd": -5,
                                         "CmdValid": 1, "EmergencyBrake": 0}, clamp=True))
    assert decoded.signals["DriveTorqueCmd"] == 12000 and decoded.signals["BrakeTorqueCmd"] == 0
    assert codec.decode(codec.encode("VehicleHeading", {"Yaw": 4.0}, clamp=True)).signals["Yaw"] == \
        pytest.approx(3.1416)


def test_encode_by_frame_id_and_choice_names(codec):
    a = codec.encode(0x101, {"SteerAngleCmd": 0.25, "CmdValid": "Valid", "SafetyFilterActive": True},
                     counter=1)
    b = codec.encode("SteeringCommand", {"SteerAngleCmd": 0.25, "CmdValid": 1, "SafetyFilterActive": 1},
                     counter=1)
    assert bytes(a.data) == bytes(b.data)


# ---------------------------------------------------------------------------- rejection

def sample_frames(codec, db):
    frames = {}
    for name in codec.message_names():
        values = {}
        for k, sig in enumerate(signal_defs(db, name)):
            low, high = raw_range(sig)
            values[sig.name] = physical(sig, low + (k * 7919 + 12345) % (high - low + 1))
        frames[name] = codec.encode(name, values, counter=5)
    return frames


def test_every_single_bit_flip_is_rejected(codec, db):
    for msg in sample_frames(codec, db).values():
        for bit in range(64):
            data = bytearray(msg.data)
            data[bit // 8] ^= 1 << (bit % 8)
            flipped = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data)
            with pytest.raises(FrameError, match=r"CRC mismatch, expected 0x[0-9A-F]{2}, got 0x"):
                codec.decode(flipped)


def test_double_bit_flips_in_payload_are_rejected(codec, db):
    msg = sample_frames(codec, db)["VehicleDynamics"]
    for a, b in itertools.combinations(range(64), 2):
        data = bytearray(msg.data)
        data[a // 8] ^= 1 << (a % 8)
        data[b // 8] ^= 1 << (b % 8)
        with pytest.raises(FrameError):
            codec.decode(can.Message(arbitration_id=0x201, is_extended_id=False, data=data))


def test_frame_under_a_wrong_id_is_rejected(codec, db):
    """The data id in the CRC catches a payload that turns up under another message's id."""
    frames = sample_frames(codec, db)
    for a, b in itertools.permutations(frames.values(), 2):
        relabelled = can.Message(arbitration_id=b.arbitration_id, is_extended_id=False, data=a.data)
        with pytest.raises(FrameError, match="CRC mismatch"):
            codec.decode(relabelled)


def test_decode_rejections_say_why(codec, db):
    good = sample_frames(codec, db)["VehicleHeading"]
    with pytest.raises(FrameError, match="unknown frame id 0x300"):
        codec.decode(can.Message(arbitration_id=0x300, is_extended_id=False, data=good.data))
    with pytest.raises(FrameError, match="wrong DLC 7"):
        codec.decode(can.Message(arbitration_id=0x205, is_extended_id=False, data=good.data[:7]))
    with pytest.raises(FrameError, match="extended"):
        codec.decode(can.Message(arbitration_id=0x205, is_extended_id=True, data=good.data))
    with pytest.raises(FrameError, match="remote frame"):
        codec.decode(can.Message(arbitration_id=0x205, is_extended_id=False, is_remote_frame=True,
                                 dlc=8))
    with pytest.raises(FrameError, match="error frame"):
        codec.decode(can.Message(arbitration_id=0, is_error_frame=True))
    assert issubclass(FrameError, ValueError)


# ---------------------------------------------------------------------------- recording

def test_recorded_form_validates_against_json_schema(codec, db):
    jsonschema = pytest.importorskip("jsonschema")
    for name, msg in sample_frames(codec, db).items():
        schema = codec.json_schema(name)
        jsonschema.Draft202012Validator.check_schema(schema)
        msg.timestamp = 123.5
        decoded = codec.decode(msg)
        record = codec.recorded_form(decoded)
        jsonschema.validate(record, schema)
        assert set(record) == {"frame_id", "data_hex", "alive_counter", "crc", "signals"}
        assert record["data_hex"] == bytes(msg.data).hex()
        assert decoded.timestamp == 123.5
        for sig in signal_defs(db, name):
            description = schema["properties"]["signals"]["properties"][sig.name]["description"]
            unit = sig.unit if sig.unit != "-" else "dimensionless"
            assert f"unit: {unit}" in description
        wrong = dict(record, signals={k: v for k, v in list(record["signals"].items())[1:]})
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(wrong, schema)


def test_decoded_frame_is_a_dataclass(codec, db):
    decoded = codec.decode(sample_frames(codec, db)["WheelSpeeds"])
    assert isinstance(decoded, DecodedFrame)
    assert set(decoded.signals) == {"WheelSpeedFront", "WheelSpeedRear"}
    assert 0 <= decoded.alive_counter < 16 and 0 <= decoded.crc < 256


def test_codec_micro_benchmark(codec, capsys):
    """Prints the cost of encoding + decoding one frame; not asserted (machines vary)."""
    names = codec.message_names()
    values = {name: {s: 0 for s in codec.signal_names(name)} for name in names}
    n = 3000
    t0 = time.perf_counter()
    for i in range(n):
        name = names[i % len(names)]
        codec.decode(codec.encode(name, values[name]))
    per_frame_us = (time.perf_counter() - t0) / n * 1e6
    with capsys.disabled():
        print(f"\n[can_codec] encode+decode: {per_frame_us:.1f} us per frame "
              f"({per_frame_us * 10 / 1000:.2f} ms per 10 ms cycle of 10 frames)")


# ---------------------------------------------------------------- the codec's own packing against cantools

def _draws(sig, rng):
    """Values for one signal: inside, on and just beyond its range (within and past cantools'
    tolerance), whole numbers, and bools for one-bit signals."""
    lo, hi = sig.minimum, sig.maximum
    tol = abs(sig.conversion.scale) * 1e-6
    span = hi - lo
    pick = rng.random()
    if pick < 0.5:
        return rng.uniform(lo, hi)
    if pick < 0.6:
        return rng.uniform(lo - 0.02 * span, hi + 0.02 * span)
    if pick < 0.8:
        return rng.choice([lo, hi, lo - tol / 2, hi + tol / 2, lo - 2 * tol, hi + 2 * tol, 0.0, -0.0])
    if pick < 0.9:
        return rng.randint(math.floor(lo) - 1, math.ceil(hi) + 1)
    return rng.choice([True, False]) if sig.length == 1 else float(round(rng.uniform(lo, hi), 3))


def test_the_codecs_packing_makes_cantools_strict_bytes_or_leaves_the_frame_to_cantools():
    """VehicleCanCodec packs a payload itself (transport.can_codec._packed_payload, half the plant's
    encode time); for 3000 random signal sets per message, on and past the ranges' edges, it makes
    exactly cantools' strict bytes, and whatever cantools refuses it leaves to cantools (which then
    raises as before)."""
    import random
    from transport.can_codec import _packed_payload
    rng = random.Random(20261225)
    codec = VehicleCanCodec()
    packed = refused = 0
    for name in codec.message_names():
        spec = codec._by_name[name]
        assert spec.packing is not None, name   # every message of vehicle.dbc is Intel integer signals
        sigs = [s for s in spec.message.signals if s.name in spec.signal_set]
        for trial in range(3000):
            values = {s.name: _draws(s, rng) for s in sigs}
            alive = trial % 16
            ours = _packed_payload(spec.packing, values, alive)
            try:
                theirs = codec._cantools_payload(spec, values, alive)
            except ValueError:
                theirs = None
            if ours is not None:
                assert ours == theirs, (name, values, alive, ours.hex(), theirs and theirs.hex())
                packed += 1
            elif theirs is None:
                refused += 1
            else:   # left to cantools though it encodes: only for what the packing does not take
                assert any(type(v) not in (int, float, bool) for v in values.values()), (name, values)
    assert packed > 10_000 and refused > 1_000, (packed, refused)


def test_encode_gives_the_same_frames_with_and_without_the_codecs_packing():
    import dataclasses
    ours, theirs = VehicleCanCodec(), VehicleCanCodec()
    for name, spec in theirs._by_name.items():
        theirs._by_name[name] = theirs._by_id[spec.frame_id] = dataclasses.replace(spec, packing=None)
    signals = {"VehicleDynamics": {"LongitudinalSpeed": 12.345, "YawRate": -0.0123, "LongAccel": 1.5},
               "SteeringCommand": {"SteerAngleCmd": 0.25, "CmdValid": 1, "SafetyFilterActive": True}}
    for _ in range(20):   # through a full alive-counter cycle
        for name, values in signals.items():
            a, b = ours.encode(name, values), theirs.encode(name, values)
            assert bytes(a.data) == bytes(b.data) and a.arbitration_id == b.arbitration_id
    for codec in (ours, theirs):   # out of range: the same error from cantools either way
        with pytest.raises(ValueError, match="VehicleDynamics: cannot encode: Expected signal \"LongitudinalSpeed\""):
            codec.encode("VehicleDynamics", {"LongitudinalSpeed": 400.0, "YawRate": 0.0, "LongAccel": 0.0})


def test_the_codecs_unpacking_gives_cantools_values_and_types_for_any_payload():
    """decode unpacks the payload itself (transport.can_codec._unpacked_signals): for 5000 random
    payloads per message and the extremes, the same signals, values and types (int or float: the
    recorded JSON says 1 or 1.0) as cantools' decode_simple."""
    import random
    from transport.can_codec import _unpacked_signals
    rng = random.Random(1225)
    codec = VehicleCanCodec()
    for name in codec.message_names():
        spec = codec._by_name[name]
        payloads = [bytes(8), b"\xff" * 8, b"\x00" + b"\x80" * 7, b"\x00" + b"\x7f" * 7]
        payloads += [rng.randbytes(8) for _ in range(5000)]
        for data in payloads:
            theirs = codec._cantools_signals(spec, data)
            assert theirs.pop("CRC") == data[0] and theirs.pop("AliveCounter") == data[1] & 0x0F
            ours = _unpacked_signals(spec.packing, data)
            assert list(ours) == list(theirs) == list(spec.signal_names)
            assert [(type(v), v) for v in ours.values()] == [(type(v), v) for v in theirs.values()], (name, data.hex())
