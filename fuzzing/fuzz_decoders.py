#!/usr/bin/env python3
"""Coverage-guided fuzzing of every decoder of the rig with atheris (libFuzzer for CPython).

    pip install atheris==3.0.0                        # the one prerequisite
    python fuzzing/fuzz_decoders.py all --runs 100000  # every target, 100,000 inputs each
    python fuzzing/fuzz_decoders.py ubx --runs 20000 --seed 7 --corpus fuzzing/corpus
    python fuzzing/fuzz_decoders.py --list

Each target runs in its own subprocess (``atheris.Fuzz()`` never returns), seeded with real
inputs from the repository (tests/gnss/data, scenarios/*.toml, frames and datagrams made with the
rig's own codecs). A target's input is decoded as the rig decodes it; the decoder's own error
type (FrameError, DatagramError, NmeaError, GpsdError, ScenarioError, ProtocolError) is an
answer, anything else raised -- or a broken invariant (a fix out of range, a line counted twice,
an epoch mixing two times) -- is a crash. The crashing input is saved under fuzzing/crashes/ and
the command exits 1. Per target it prints the runs, the wall time, the coverage libFuzzer
reports (``cov``: edges, ``ft``: features, over the instrumented modules: the rig's own code,
plus tomllib for scenario files and pyubx2 for UBX) and the crashes.

Replay one input:  python fuzzing/fuzz_decoders.py TARGET --replay FILE
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = REPO / "tests" / "gnss" / "data"
CRASH_DIR = HERE / "crashes"
REGRESSIONS = HERE / "regressions"   # inputs that once crashed a decoder: seeds here, replayed in CI
PREREQUISITE = "pip install atheris==3.0.0"
WORKDIR_ENV = "RIG_FUZZ_WORKDIR"     # the parent's scratch directory, for targets that need files

if str(REPO) not in sys.path:        # run as a script from anywhere: the rig's packages are at the root
    sys.path.insert(0, str(REPO))


def _need_atheris():
    try:
        import atheris
    except ImportError:
        print("fuzz_decoders: atheris (libFuzzer for Python) is not installed; the one prerequisite is:\n"
              f"    {PREREQUISITE}", file=sys.stderr)
        sys.exit(2)
    return atheris


# --- invariants shared by the GNSS targets ------------------------------------------------------

def _finite_or_none(v) -> bool:
    import math
    return v is None or (isinstance(v, (int, float)) and math.isfinite(v))


def check_fix(fix) -> None:
    """What every GnssFix a reader hands out must be (the same as tests/faults/test_fuzz_gnss.py)."""
    import math
    from transport.gnss_fix import FixQuality
    assert math.isfinite(fix.t_s), fix
    assert -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0, fix
    assert isinstance(fix.quality, FixQuality) and fix.quality is not FixQuality.NONE, fix
    for v in (fix.height_m, fix.speed_mps, fix.course_deg, fix.heading_deg, fix.hdop, fix.geoid_sep_m):
        assert _finite_or_none(v), fix


def check_sentence(s) -> None:
    from transport import nmea
    for k, v in vars(s).items():
        if isinstance(v, float):
            assert _finite_or_none(v), (k, s)
    if isinstance(s, (nmea.GGA, nmea.RMC)):
        assert s.time_s is None or 0.0 <= s.time_s < 86_401.0, s
        assert s.lat_deg is None or -90.0 <= s.lat_deg <= 90.0, s
        assert s.lon_deg is None or -180.0 <= s.lon_deg <= 180.0, s
    if isinstance(s, nmea.GGA):
        assert 0 <= s.quality <= 8, s
    if isinstance(s, nmea.RMC):
        assert s.status in ("A", "V") and (s.date is None or 1 <= s.date[1] <= 12), s
    if isinstance(s, (nmea.HDT, nmea.THS)):
        assert s.heading_deg is None or 0.0 <= s.heading_deg <= 360.0, s


NMEA_KINDS = ("no_start", "truncated", "checksum", "type", "talker", "fields", "number")


def reseal_nmea(line: bytes) -> bytes:
    """``line`` with its checksum recomputed (so that the field checks are fuzzed, not only the XOR)."""
    from transport import nmea
    if not line.startswith(b"$"):
        return line
    end = line.rstrip(b"\r")
    body = end[1:end.rfind(b"*")] if b"*" in end else end[1:]
    return b"$" + body + b"*%02X" % nmea.checksum(body)


def reseal_ubx(data: bytes) -> bytes:
    """Every frame whose header and length fit in ``data`` gets a correct Fletcher checksum."""
    from transport.gnss_trace import UBX_SYNC, ubx_checksum
    buf = bytearray(data)
    pos = buf.find(UBX_SYNC)
    while 0 <= pos and pos + 8 <= len(buf):
        end = pos + 8 + int.from_bytes(buf[pos + 4:pos + 6], "little")
        if end > len(buf):
            break
        buf[end - 2:end] = ubx_checksum(bytes(buf[pos + 2:end - 2]))
        pos = buf.find(UBX_SYNC, end)
    return bytes(buf)


def _records(data: bytes, head: int, length_of: Callable[[bytes], int]):
    """Split ``data`` into (header, body) records: ``head`` header bytes, then length_of(header) bytes."""
    pos = 0
    while pos + head <= len(data):
        h = data[pos:pos + head]
        n = length_of(h)
        yield h, data[pos + head:pos + head + n]
        pos += head + n


def _scratch(name: str) -> Path:
    base = Path(os.environ.get(WORKDIR_ENV) or tempfile.gettempdir())
    return base / f"{name}-{os.getpid()}"


# --- targets --------------------------------------------------------------------------------------
# A target's build() imports the decoder (inside atheris' instrumentation) and returns the function
# that takes one input; seeds() returns the real inputs it starts from.

def build_can():
    """CAN: VehicleCanCodec.decode and the receiver's E2E check (alive counter state machine).

    Input: records of [flags][id lo][id hi][len] + data; flags bit 0 extended id, 1 remote,
    2 CAN FD, 3 error frame, 4 recompute the CRC byte, 5 DLC from len's high nibble (else the data
    length). The good frames' alive counters go through E2EChecker per message."""
    import can
    from transport.can_codec import FrameError, VehicleCanCodec, alive_counter_delta
    from transport.crc import crc8_autosar_frame
    from transport.e2e_check import E2EChecker, E2EState

    codec = VehicleCanCodec()
    known_ids = {codec.frame_id(n) for n in codec.message_names()}

    def one(data: bytes) -> None:
        checkers: dict[str, E2EChecker] = {}
        events: dict[str, int] = {}
        last: dict[str, int] = {}
        for h, body in _records(data, 4, lambda h: h[3] & 0x0F):
            flags, frame_id = h[0], h[1] | h[2] << 8
            payload = bytearray(body)
            if flags & 0x10 and len(payload) == 8:
                payload[0] = crc8_autosar_frame(frame_id & 0x7FF, bytes(payload[1:]))
            dlc = h[3] >> 4 if flags & 0x20 else len(payload)
            msg = can.Message(arbitration_id=frame_id, data=bytes(payload), dlc=dlc,
                              is_extended_id=bool(flags & 1), is_remote_frame=bool(flags & 2),
                              is_fd=bool(flags & 4), is_error_frame=bool(flags & 8), check=False)
            try:
                frame = codec.decode(msg)
            except FrameError as exc:
                assert str(exc)
                if not flags & 0x0F and frame_id in known_ids:
                    name = codec.message_name(frame_id)
                    checker = checkers.setdefault(name, E2EChecker(name))
                    state, _ = checker.error()
                    assert state is E2EState.ERROR
                    events[name] = events.get(name, 0) + 1
                continue
            assert frame.frame_id == frame_id and frame.name == codec.message_name(frame_id)
            assert 0 <= frame.alive_counter < 16 and len(frame.data) == 8
            assert list(frame.signals) == codec.signal_names(frame.name)
            assert all(_finite_or_none(v) for v in frame.signals.values())
            codec.recorded_form(frame)
            checker = checkers.setdefault(frame.name, E2EChecker(frame.name))
            state, previous = checker.frame(frame.alive_counter)
            events[frame.name] = events.get(frame.name, 0) + 1
            if frame.name in last:
                delta = alive_counter_delta(last[frame.name], frame.alive_counter)
                assert state is (E2EState.REPEATED if delta == 0 else
                                 E2EState.OK if delta <= checker.max_delta else E2EState.WRONG_SEQUENCE)
            else:
                assert state is E2EState.OK
            assert previous is None or previous is not state
            if state is not E2EState.REPEATED:
                last[frame.name] = frame.alive_counter
        for name, checker in checkers.items():
            assert sum(checker.counts.values()) == events[name] and checker.lost >= 0
            assert checker.transitions <= events[name]
            summary = checker.summary()
            assert summary["state"] in {s.value for s in E2EState}
    return one


def _signal_limits(codec, name: str) -> dict[str, tuple[float, float]]:
    """DBC minimum and maximum of each payload signal of message ``name``."""
    message = codec.database.get_message_by_name(name)
    wanted = set(codec.signal_names(name))
    return {s.name: (s.minimum, s.maximum) for s in message.signals if s.name in wanted}


def seeds_can() -> list[bytes]:
    from transport.can_codec import VehicleCanCodec
    codec = VehicleCanCodec()

    def rec(msg, flags=0) -> bytes:
        return bytes((flags, msg.arbitration_id & 0xFF, msg.arbitration_id >> 8, len(msg.data))) + bytes(msg.data)

    out, all_frames = [], []
    for name in codec.message_names():
        limits = _signal_limits(codec, name)
        for counter, where in ((0, 0.5), (1, 0.25), (2, 1.0), (4, 0.0)):
            values = {s: lo + (hi - lo) * where for s, (lo, hi) in limits.items()}
            msg = codec.encode(name, values, counter=counter, clamp=True)
            out.append(rec(msg))
            all_frames.append(rec(msg))
        out.append(rec(msg, flags=0x10)[:4] + b"\x00" + bytes(msg.data[1:]))  # wrong CRC, resealed
    out.append(b"".join(all_frames))
    out.append(b"".join(all_frames[::-1]))
    out.append(bytes((0x01, 0x00, 0x01, 8)) + bytes(8))            # extended id
    out.append(bytes((0x02, 0x00, 0x01, 0)))                       # remote frame
    return out


def build_udp():
    """UDP: udp_codec.decode of datagrams, and the E2E check over their 32-bit sequence numbers.

    Input: records of [flags][len lo][len hi] + datagram; flags bit 0 rewrites payload_length to
    fit, bit 1 recomputes the CRC-32."""
    import struct
    import zlib

    import numpy as np

    from transport import udp_codec
    from transport.e2e_check import E2EChecker, E2EState

    def one(data: bytes) -> None:
        checkers = {t: E2EChecker(t.NAME, modulo=2**32) for t in udp_codec.DATAGRAM_TYPES.values()}
        events = dict.fromkeys(checkers, 0)
        for h, body in _records(data, 3, lambda h: (h[1] | h[2] << 8) & 0x7FF):
            d = bytearray(body)
            if h[0] & 1 and len(d) >= udp_codec.HEADER.size + udp_codec.CRC.size:
                struct.pack_into("<H", d, 20, (len(d) - udp_codec.HEADER.size - udp_codec.CRC.size) & 0xFFFF)
            if h[0] & 2 and len(d) >= udp_codec.CRC.size:
                struct.pack_into("<I", d, len(d) - 4, zlib.crc32(bytes(d[:-4])))
            try:
                header, msg = udp_codec.decode(bytes(d))
            except udp_codec.DatagramError as exc:
                assert str(exc)
                continue
            kind = udp_codec.DATAGRAM_TYPES[header.msg_type]
            assert isinstance(msg, kind) and header.version == udp_codec.VERSION
            assert 0 <= header.sequence < 2**32 and isinstance(header.valid, bool)
            if isinstance(msg, udp_codec.ObjectList):
                assert 0 <= msg.part < msg.parts
                assert all(o.kind in udp_codec.OBJECT_CLASSES for o in msg.objects)
                assert all(isinstance(o.x_m, float) and isinstance(o.object_id, int) for o in msg.objects)
            if isinstance(msg, udp_codec.PointCloud):
                assert 0 <= msg.part < msg.parts and len(msg.points) <= udp_codec.PointCloud.MAX_PER_DATAGRAM
                xyz = udp_codec.PointCloud.xyz_m(msg.points)
                assert xyz.shape == (len(msg.points), 3) and np.isfinite(xyz).all()
            msg.recorded_form()
            state, _ = checkers[kind].frame(header.sequence)
            events[kind] += 1
            assert state in (E2EState.OK, E2EState.REPEATED, E2EState.WRONG_SEQUENCE)
        for kind, checker in checkers.items():
            assert sum(checker.counts.values()) == events[kind] and checker.lost >= 0
    return one


def seeds_udp() -> list[bytes]:
    from transport import udp_codec as u

    def rec(d: bytes, flags=0) -> bytes:
        return bytes((flags, len(d) & 0xFF, len(d) >> 8)) + d

    kinds = u.OBJECT_CLASSES
    objs = [u.ObjectRecord(i, kinds[i % 4], 10.0 + i, -2.0 * i, 0.1 * i, 1.2, -0.3, 4.5, 1.8) for i in range(5)]
    ego = [u.EgoState(1.0, 2.0, 0.3, 8.5, 0.01, -0.2, 0.1, 0.02, 0, 0),
           u.EgoState(-100.0, 5e3, -3.1, 0.0, source=1, fix_quality=4)]
    out = []
    seq = [u.encode(e, s, 10_000_000 * s) for s, e in enumerate(ego, start=1)]
    seq += [u.encode(u.ObjectList(7, tuple(objs[:n])), 5 + n, 50_000_000, valid=n != 2) for n in (0, 1, 5)]
    seq += [u.encode(p, 9 + i, 60_000_000) for i, p in enumerate(u.ObjectList.split(8, objs * 10))]
    pts = u.PointCloud.points_of([[5.0 + 0.1 * i, -1.0 + 0.02 * i, -1.9 + 0.01 * i] for i in range(250)],
                                 [i % 16 for i in range(250)])
    seq += [u.encode(p, i, 70_000_000) for i, p in enumerate(u.PointCloud.split(3, 60_000_000, pts))]
    for d in seq:
        out.append(rec(d))
    out.append(b"".join(rec(d) for d in seq))
    out.append(b"".join(rec(d) for d in seq[:2] + seq[:1] + seq[1:2]))   # repeated, then backwards
    out.append(rec(seq[0][:-4] + b"\0\0\0\0", flags=2))                # CRC recomputed by the target
    return out


def _nmea_log_lines() -> list[bytes]:
    lines = []
    for p in sorted(DATA.glob("*.log")):
        lines += [x.rstrip(b"\r") for x in p.read_bytes().split(b"\n")]
    return lines


def build_nmea():
    """NMEA 0183: parse_sentence on every line and parse_epoch_datagram on the whole input.

    Input: [flags] + lines; flags bit 0 recomputes each line's checksum."""
    from transport import nmea

    def one(data: bytes) -> None:
        if not data:
            return
        flags, body = data[0], data[1:]
        if flags & 1:
            body = b"\n".join(reseal_nmea(x) for x in body.split(b"\n"))
        sentences = []
        for line in body.split(b"\n"):
            try:
                s = nmea.parse_sentence(line)
            except nmea.NmeaError as exc:
                assert exc.kind in NMEA_KINDS, exc.kind
                continue
            check_sentence(s)
            sentences.append(s)
        fix = nmea.fix_from_sentences(sentences, index=0)
        if fix is not None:
            check_fix(fix)
        try:
            fix = nmea.parse_epoch_datagram(body)
        except nmea.NmeaError as exc:
            assert exc.kind in NMEA_KINDS, exc.kind
        else:
            check_fix(fix)
    return one


def _rig_epochs() -> list[bytes]:
    """Epoch datagrams as the rig sends them (transport/nmea.epoch_datagram)."""
    from transport import nmea
    from transport.gnss_fix import FixQuality, GnssFix
    fixes = [GnssFix(79_122.25, 40.0926340, -105.1568371, 1579.536, FixQuality.RTK_FIXED, 9.875, 267.47,
                     268.0, utc_date=(2020, 12, 24), num_sats=17, hdop=0.7, geoid_sep_m=-21.5),
             GnssFix(3.0, -33.9, 18.4, None, FixQuality.RTK_FLOAT),
             GnssFix(86_399.999, 0.0, 179.9999999, 12.0, FixQuality.DGPS, 0.0, None, None),
             GnssFix(45_000.0, 89.99, -0.5, -20.0, FixQuality.SINGLE, 31.0, 359.99, 0.01)]
    return [nmea.epoch_datagram(f) for f in fixes]


def seeds_nmea() -> list[bytes]:
    lines = [x for x in _nmea_log_lines() if x.startswith(b"$")]
    out, seen = [], set()
    for line in lines:                          # one of each sentence type and talker
        key = line[:6]
        if key not in seen:
            seen.add(key)
            out.append(b"\x00" + line)
    for i in range(0, min(len(lines), 400), 8):  # epochs of consecutive sentences
        out.append(b"\x00" + b"\r\n".join(lines[i:i + 6]) + b"\r\n")
    out += [b"\x00" + d for d in _rig_epochs()] + [b"\x01" + d for d in _rig_epochs()]
    return out


def build_nmea_log():
    """NMEA log reader: gnss_trace.parse_nmea_lines; every line is counted exactly once.

    Input: [flags] + log text; flags bit 0 recomputes each line's checksum."""
    from transport import nmea
    from transport.gnss_trace import parse_nmea_lines

    counters = ("skipped_non_nmea", "comments", "bad_checksum", "truncated", "bad_fields", "unsupported")

    def one(data: bytes) -> None:
        if not data:
            return
        lines = data[1:].split(b"\n")
        if data[0] & 1:
            lines = [reseal_nmea(x) for x in lines]
        fixes, stats = parse_nmea_lines(lines)
        parsed = 0
        for raw in lines:
            line = raw.strip(b"\r\n\t ")
            try:
                nmea.parse_sentence(line) if line else None
            except nmea.NmeaError:
                continue
            parsed += bool(line)
        assert stats.lines == len(lines) and stats.fixes == len(fixes)
        assert sum(getattr(stats, c) for c in counters) == stats.lines - parsed, stats
        assert stats.fixes + stats.no_position <= parsed
        for f in fixes:
            check_fix(f)
    return one


def seeds_nmea_log() -> list[bytes]:
    out = []
    for p in sorted(DATA.glob("*.log")):
        lines = p.read_bytes().split(b"\n")
        for i in range(0, min(len(lines), 240), 20):
            out.append(b"\x00" + b"\n".join(lines[i:i + 20]))
    out += [b"\x00" + b"".join(_rig_epochs()), b"\x01" + b"".join(_rig_epochs())]
    return out


def build_gnss_live():
    """The live path: _NmeaSource._sentences (what UDP and serial sources do with what they read)
    and its EpochAssembler, without sockets. Every part lands in exactly one handed-out epoch, or
    is counted late or orphaned; an epoch holds one time.

    Input: [flags] + datagrams separated by NUL bytes; flags bit 0 recomputes checksums."""
    from transport import nmea
    from transport.gnss_sources import SourceSpec, _NmeaSource

    spec = SourceSpec("udp://127.0.0.1:10110", "udp", "127.0.0.1", 10110)

    def one(data: bytes) -> None:
        if not data:
            return
        src = _NmeaSource(spec)
        fixes: list = []
        src.on_fix = fixes.append
        parts: list = []
        epochs: list = []
        add = src.assembler.add

        def recording_add(part):
            parts.append(part)
            out = add(part)
            epochs.extend(out)
            return out
        src.assembler.add = recording_add
        lines_in = 0
        for i, dgram in enumerate(data[1:].split(b"\0")):
            if data[0] & 1:
                dgram = b"\r\n".join(reseal_nmea(x.strip(b"\r")) for x in dgram.split(b"\n"))
            lines_in += sum(1 for x in dgram.split(b"\n") if x.strip(b"\r\n\t "))
            src._sentences(dgram, arrival_ns=1_000 * (i + 1))
        final = src.assembler.flush()
        epochs.extend(final)
        for e in final:
            src._hand_out(e)
        asm, counts = src.assembler, src.counts
        assert counts["sentences"] == lines_in
        damaged = sum(v for k, v in counts.items() if k.startswith("nmea_") and k != "nmea_damaged_logged")
        assert damaged + len(parts) == lines_in
        leftover = len(asm._parts) if asm._time is None else 0
        assert sum(len(e) for e in epochs) + asm.late_parts + asm.orphan_parts + leftover == len(parts)
        for e in epochs:
            assert e and e[0].time_s is not None
            assert len({p.time_s for p in e if p.time_s is not None}) == 1
            assert all(isinstance(p.value, nmea.Sentence.__args__) for p in e)
        assert counts["fixes"] == len(fixes) and counts["fixes"] + counts["epochs_without_fix"] == len(epochs)
        for live in fixes:
            check_fix(live.fix)
        src.raw_parts()
    return one


def seeds_gnss_live() -> list[bytes]:
    lines = [x for x in _nmea_log_lines() if x.startswith(b"$")]
    out = [b"\x00" + b"\0".join(_rig_epochs()), b"\x00" + b"\0".join(_rig_epochs()[::-1])]
    for i in range(0, min(len(lines), 320), 20):   # sentence per datagram, as a receiver on UDP sends
        out.append(b"\x00" + b"\0".join(x + b"\r\n" for x in lines[i:i + 20]))
    epochs = _rig_epochs()
    out.append(b"\x00" + b"\0".join([epochs[0], epochs[0], epochs[1][:40], epochs[3]]))  # duplicate, cut
    return out


def build_pos():
    """RTKLIB .pos reader: gnss_trace.read_rtklib_pos on the input written to a file; every line is
    counted once (comment, bad fields, no position or a fix)."""
    from transport.gnss_trace import _split_lines, read_rtklib_pos

    path = _scratch("fuzz.pos")
    path.parent.mkdir(parents=True, exist_ok=True)
    counters = ("skipped_non_nmea", "comments", "bad_checksum", "truncated", "bad_fields", "unsupported")

    def one(data: bytes) -> None:
        path.write_bytes(data)
        fixes, stats = read_rtklib_pos(path)
        assert stats.lines == len(_split_lines(data)) and stats.fixes == len(fixes)
        assert sum(getattr(stats, c) for c in counters) + stats.no_position + stats.fixes == stats.lines, stats
        assert sum(stats.bad_columns.values()) == stats.bad_fields
        for f in fixes:
            check_fix(f)
    return one


def seeds_pos() -> list[bytes]:
    import pymap3d
    lines = (DATA / "rtklib-py_demo5_b34f_f.pos").read_bytes().split(b"\n")
    n_head = next(i for i, x in enumerate(lines) if not x.startswith(b"%"))
    head, body = lines[:n_head], lines[n_head:]
    out = [b"\n".join(head + body[:12]) + b"\n", b"\n".join(head[-2:] + body[1000:1030]) + b"\n",
           b"\n".join(body[:30])]
    # the same epochs in the other layouts the reader takes: UTC, ECEF, week/TOW with velocities
    utc = [head[-1].replace(b"GPST", b" UTC")] + body[:20]
    out.append(b"\n".join(utc) + b"\n")
    ecef = [b"%  GPST                      x-ecef(m)      y-ecef(m)      z-ecef(m)   Q  ns   sdx(m)   "
            b"sdy(m)   sdz(m)  sdxy(m)  sdyz(m)  sdzx(m) age(s)  ratio"]
    week = [b"%  GPST          latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
            b"sdne(m)  sdeu(m)  sdun(m) age(s)  ratio  vn(m/s)  ve(m/s)  vu(m/s)"]
    for i, line in enumerate(body[:20]):
        t = line.split()
        if len(t) < 15:
            continue
        x, y, z = pymap3d.geodetic2ecef(float(t[2]), float(t[3]), float(t[4]))
        ecef.append(b"%s %s %14.4f %14.4f %14.4f %s" % (t[0], t[1], x, y, z, b" ".join(t[5:])))
        week.append(b"2137 %10.3f %s  1.5 -0.5 0.0" % (422922.0 + i, b" ".join(t[2:])))
    week.append(b"2138      0.000   40.0 -105.0  1500.0   4  11   1 1 1 0 0 0 0.0 0.0  0.0 -2.0  0.0")
    out += [b"\n".join(ecef) + b"\n", b"\n".join(week) + b"\n"]
    return out


def build_ubx():
    """u-blox UBX: gnss_trace.parse_ubx_bytes; every frame with a header is counted once.

    Input: [flags] + bytes; flags bit 0 recomputes the Fletcher checksum of every frame, so
    that NAV-PVT's payload decoder (pyubx2 and the rig's quality mapping) sees the mutations."""
    from transport.gnss_trace import parse_ubx_bytes

    def one(data: bytes) -> None:
        if not data:
            return
        body = reseal_ubx(data[1:]) if data[0] & 1 else data[1:]
        fixes, stats = parse_ubx_bytes(body)
        assert stats.fixes == len(fixes)
        assert (stats.truncated + stats.bad_checksum + stats.unsupported + stats.bad_fields
                + stats.no_position + stats.fixes) == stats.lines, stats
        assert 0 <= stats.skipped_bytes <= len(body)
        for f in fixes:
            check_fix(f)
    return one


def seeds_ubx() -> list[bytes]:
    from transport.gnss_trace import UBX_SYNC
    out = []
    for name in ("gnss_imu_walk_0827_gnss_1730.ubx", "gpsd_ublox-neo-m8p.log"):
        data = (DATA / name).read_bytes()
        starts, pos = [], data.find(UBX_SYNC + b"\x01\x07")
        while pos >= 0 and len(starts) < 400:
            starts.append(pos)
            pos = data.find(UBX_SYNC + b"\x01\x07", pos + 1)
        for s in starts[::40]:      # windows of a few frames around NAV-PVT messages
            out.append(b"\x00" + data[max(0, s - 300):s + 1200])
        out.append(b"\x01" + data[starts[0]:starts[0] + 100])
    return out


def build_gpsd():
    """gpsd JSON: parse_report and fix_from_reports on every line, and the live GpsdSource's
    report handling and epoch assembly (GpsdSource._report, without the socket)."""
    from transport import gpsd_json
    from transport.gnss_sources import GpsdSource, LiveGnssSource, SourceSpec

    spec = SourceSpec("gpsd://127.0.0.1:2947", "gpsd", "127.0.0.1", 2947)

    def one(data: bytes) -> None:
        tpv = att = sky = None
        for line in data.split(b"\n"):
            try:
                r = gpsd_json.parse_report(line)
            except gpsd_json.GpsdError as exc:
                assert exc.kind in ("json", "fields")
                continue
            att = r if r["class"] == "ATT" else att
            sky = r if r["class"] == "SKY" else sky
            tpv = r if r["class"] == "TPV" else tpv
            if tpv is None:
                continue
            try:
                fix = gpsd_json.fix_from_reports(tpv, att, sky)
            except gpsd_json.GpsdError as exc:
                assert exc.kind == "fields"
            else:
                if fix is not None:
                    check_fix(fix)
        src = GpsdSource.__new__(GpsdSource)   # the live source, without connecting to a gpsd
        LiveGnssSource.__init__(src, spec)
        src._sky = None
        fixes: list = []
        src.on_fix = fixes.append
        text = data.decode("utf-8", "replace")  # gpsdclient hands the source text lines
        lines = text.split("\n")
        for line in lines:
            src._report(line)
        for epoch in src.assembler.flush():
            src._hand_out(epoch)
        assert src.counts["reports"] == len(lines) and src.counts["fixes"] == len(fixes)
        for live in fixes:
            check_fix(live.fix)
    return one


def seeds_gpsd() -> list[bytes]:
    import json
    # TPV as gpsd 3.22 reported the rig's NMEA (tests/gnss/test_live_sources.py), with its cycle
    tpv = {"class": "TPV", "device": "udp://127.0.0.1:1", "status": 3, "mode": 3, "time": "2020-12-24T22:18:24.000Z",
           "lat": 40.092634023, "lon": -105.156837075, "altHAE": 1579.536, "track": 267.47, "speed": 9.875,
           "geoidSep": 0.0}
    att = {"class": "ATT", "device": "udp://127.0.0.1:1", "time": "2020-12-24T22:18:24.000Z", "heading": 45.0}
    sky = {"class": "SKY", "device": "udp://127.0.0.1:1", "uSat": 17, "nSat": 21, "hdop": 0.7}
    heads = [x for x in _nmea_log_lines() if x.startswith(b"{")]
    cycle = [json.dumps(r).encode() for r in (sky, tpv, att)]
    out = [b"\n".join(heads), b"\n".join(cycle)]
    for status, mode in ((2, 3), (4, 2), (6, 3), (None, 1)):
        r = {**tpv, "mode": mode, "time": "2020-12-24T22:18:25.000Z"}
        if status is None:
            r.pop("status")
        else:
            r["status"] = status
        out.append(b"\n".join(cycle + [json.dumps(r).encode(), cycle[2]]))
    out.append(b"\n".join(heads[:2] + cycle * 3))
    return out


def build_scenario():
    """Scenario files: runtime.scenario.load_scenario on the input written to a .toml file;
    ScenarioError (naming the file) is the only error, and a loaded scenario survives the
    supervisor's hand-over (Scenario.from_dict(to_dict()))."""
    from runtime.errors import ScenarioError
    from runtime.scenario import Scenario, load_scenario

    path = _scratch("fuzz") / "scenario.toml"
    path.parent.mkdir(parents=True, exist_ok=True)

    def one(data: bytes) -> None:
        path.write_bytes(data)
        try:
            s = load_scenario(str(path))
        except ScenarioError as exc:
            assert str(exc).startswith(f"{path}: "), str(exc)
            return
        assert Scenario.from_dict(s.to_dict()) == s
    return one


def seeds_scenario() -> list[bytes]:
    return [p.read_bytes() for p in sorted((REPO / "scenarios").glob("*.toml"))]


def build_socketcand():
    """The loopback CAN bus server's text protocol: socketcand_protocol.take_command over input
    arriving in chunks, and parse_send on every ``send`` (what the server does with them); a
    parsed frame is a classic CAN frame and survives format_frame / parse_send.

    Input: [flags] + bytes; the bytes arrive in chunks of (flags & 63) + 1."""
    from transport import socketcand_protocol as p
    from transport.can_bus_timing import can_frame_bit_count

    kinds = set(getattr(p, "ERROR_KINDS", ()))

    def check_error(err) -> None:
        if isinstance(err, tuple):          # (kind, message)
            assert not kinds or err[0] in kinds, err
        else:
            assert isinstance(err, str) and err

    def handle(token: bytes) -> None:
        try:
            words = token.decode("ascii").split()
        except UnicodeDecodeError:
            return
        if not words or words[0] != "send":
            return
        try:
            can_id, extended, data = p.parse_send(words)
        except p.ProtocolError as exc:
            assert str(exc) and (not kinds or exc.kind in kinds), exc
            return
        assert 0 <= can_id <= (0x1FFFFFFF if extended else 0x7FF) and len(data) <= 8
        assert can_frame_bit_count(can_id, data, extended) > 0
        id_text = f"{can_id:08X}" if extended else f"{can_id:03X}"
        again = p.parse_send(["send", id_text, f"{len(data):X}", *(f"{b:02X}" for b in data)])
        assert again == (can_id, extended, data), (again, words)
        line = bytearray(p.format_frame(can_id, extended, data, 1_700_000_000.25))
        errors, echoed, _ = p.take_command(line)
        assert not errors and echoed is not None and not line
        w = echoed.decode("ascii").split()
        assert w[0] == "frame" and int(w[1], 16) == can_id and bytes.fromhex("".join(w[3:])) == data

    def one(data: bytes) -> None:
        if not data:
            return
        step = (data[0] & 63) + 1
        buf = bytearray()
        for i in range(1, len(data), step):
            buf += data[i:i + step]
            while buf:
                before = len(buf)
                errors, token, more = p.take_command(buf)
                for err in errors:
                    check_error(err)
                if token is not None:
                    assert b"<" not in token and b">" not in token
                    handle(token)
                assert len(buf) < before or not more, "take_command asked to be called again without progress"
                if not more:
                    break
            assert len(buf) <= p.MAX_TOKEN_BYTES + step
    return one


def seeds_socketcand() -> list[bytes]:
    from transport.can_codec import VehicleCanCodec
    from transport import socketcand_protocol as p
    codec = VehicleCanCodec()
    sends = []
    for name in codec.message_names():
        msg = codec.encode(name, {s: (lo + hi) / 2 for s, (lo, hi) in _signal_limits(codec, name).items()},
                           clamp=True)
        sends.append(b"< send %03X 8 %s >" % (msg.arbitration_id, b" ".join(b"%02X" % b for b in msg.data)))
    session = b"< open vcan0 >< rawmode >" + b"".join(sends) + b"< echo >"
    out = [b"\x3f" + session, b"\x00" + session, b"\x07" + b"< open can0 >< rawmode >< send 1FFFFFFF 2 a b >"
           b"< send 7FF 0 >< send 123 3 1 22 33 >", b"\x10" + p.format_frame(0x123, False, b"\x11\x22", 1.5)
           + p.format_frame(0x18DAF110, True, bytes(8), 1_700_000_000.123456)]
    return out


# --- structure-aware mutators (text formats) ----------------------------------------------------
# Byte-level mutation rarely turns a TOML or JSON value into another well-formed value, so for
# scenario files and gpsd reports half of the mutations replace one value with a classic
# "interesting" one (extreme and subnormal floats, integers past 64 bits, deep nesting, other
# types) or with another value of the input; the other half are libFuzzer's own (atheris.Mutate).

_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_INTERESTING = [b"0", b"-0", b"1", b"-1", b"0.5", b"-0.0", b"5e-324", b"1e-310", b"2.2250738585072014e-308",
                b"1e308", b"-1e308", b"1.7976931348623157e308", b"1e999", b"2147483648", b"4294967296",
                b"9223372036854775807", b"-9223372036854775809", b"18446744073709551616",
                b"9" * 400, b"-" + b"9" * 400, b"true", b"false", b'""', b'"x"', b'"\u00e9\u0000"',
                b"[]", b"[0]", b"[1, 2]", b"[[0, 0], [0, 0]]", b"[1, 2, 3]", b"{}"]
_TOML_ONLY = [b"inf", b"-inf", b"nan", b"0x7fffffffffffffff", b"1979-05-27T07:32:00Z", b"07:32:00",
              b"'literal'", b'"""multi\nline"""', b"{ a = 1 }", b"[ [ 1, 2 ], [ 3, 4 ], ]"]
_JSON_ONLY = [b"null", b"NaN", b"Infinity", b"-Infinity", b'{"class": "TPV"}', b'"2020-12-24T22:18:24.000Z"',
              b'"2020-13-32T25:61:61Z"', b'"TPV"', b'"ATT"', b'"SKY"']
_GPSD_KEYS = [b"class", b"mode", b"status", b"time", b"lat", b"lon", b"altHAE", b"track", b"speed",
              b"geoidSep", b"heading", b"uSat", b"hdop"]


def _nested(rng, open_: bytes, close: bytes) -> bytes:
    depth = rng.choice((2, 10, 100, 999, 1500, 3000))
    return open_ * depth + b"1" + close * depth


def _interesting(rng, extra: list[bytes], nested: tuple[bytes, bytes]) -> bytes:
    r = rng.random()
    if r < 0.08:
        return _nested(rng, *nested)
    if r < 0.12:
        return b'"' + rng.choice((b"a", b"\u00ff", b"9")) * rng.choice((100, 5000)) + b'"'
    return rng.choice(_INTERESTING + extra)


def _mutate_value(data: bytes, rng, extra: list[bytes], nested: tuple[bytes, bytes], sep: bytes) -> bytes:
    """Replace one number, or the whole value of one ``key SEP value`` line, in ``data``."""
    lines = data.split(b"\n")
    candidates = [i for i, line in enumerate(lines) if sep in line]
    if not candidates:
        return data
    i = rng.choice(candidates)
    line = lines[i]
    numbers = list(_NUMBER.finditer(line))
    other = lines[rng.choice(candidates)]
    if numbers and rng.random() < 0.5:
        m = rng.choice(numbers)
        new = line[:m.start()] + _interesting(rng, extra, nested) + line[m.end():]
    elif rng.random() < 0.2:        # crossover: another line's value
        new = line.split(sep, 1)[0] + sep + other.split(sep, 1)[1]
    else:
        new = line.split(sep, 1)[0] + sep + b" " + _interesting(rng, extra, nested)
    lines[i] = new
    return b"\n".join(lines)


def _mutate_json(data: bytes, rng) -> bytes:
    """One report (line) of ``data`` gets one key set to an interesting value, or one number changed."""
    lines = data.split(b"\n")
    i = rng.randrange(len(lines))
    line = lines[i]
    value = _interesting(rng, _JSON_ONLY, (b"[", b"]"))
    numbers = list(_NUMBER.finditer(line))
    if numbers and rng.random() < 0.4:
        m = rng.choice(numbers)
        lines[i] = line[:m.start()] + value + line[m.end():]
    else:
        key = rng.choice(_GPSD_KEYS)
        body = line.strip()
        if body.startswith(b"{") and body.endswith(b"}") and len(body) > 2:
            lines[i] = b'%s, "%s": %s}' % (body[:-1], key, value)   # the last of a duplicate key counts
        else:
            lines[i] = b'{"class": "TPV", "%s": %s}' % (key, value)
    if rng.random() < 0.1:
        lines.insert(rng.randrange(len(lines) + 1), lines[rng.randrange(len(lines))])
    return b"\n".join(lines)


def _custom(structured: Callable[[bytes, object], bytes]):
    def mutator(data: bytes, max_size: int, seed: int) -> bytes:
        import random
        import atheris
        rng = random.Random(seed)
        if data and rng.random() < 0.5:
            out = structured(data, rng)
            if len(out) <= max_size:
                return out
        return atheris.Mutate(data, max_size)
    return mutator


mutate_scenario = _custom(lambda d, rng: _mutate_value(d, rng, _TOML_ONLY, (b"[", b"]"), b"="))
mutate_gpsd = _custom(_mutate_json)


@dataclass(frozen=True)
class Target:
    build: Callable[[], Callable[[bytes], None]]
    seeds: Callable[[], list[bytes]]
    max_len: int
    instrument: tuple[str, ...] = ("transport", "runtime")
    mutator: Callable[[bytes, int, int], bytes] | None = None   # libFuzzer's custom mutator


TARGETS: dict[str, Target] = {
    "can": Target(build_can, seeds_can, 512),
    "udp": Target(build_udp, seeds_udp, 4096),
    "nmea": Target(build_nmea, seeds_nmea, 2048),
    "nmea_log": Target(build_nmea_log, seeds_nmea_log, 4096),
    "gnss_live": Target(build_gnss_live, seeds_gnss_live, 4096),
    "pos": Target(build_pos, seeds_pos, 4096),
    "ubx": Target(build_ubx, seeds_ubx, 4096, ("transport", "runtime", "pyubx2")),
    "gpsd": Target(build_gpsd, seeds_gpsd, 8192, mutator=mutate_gpsd),
    "scenario": Target(build_scenario, seeds_scenario, 20000, ("transport", "runtime", "tomllib"),
                       mutator=mutate_scenario),
    "socketcand": Target(build_socketcand, seeds_socketcand, 2048),
}


# --- the child: one target under libFuzzer --------------------------------------------------------

def child(target: str, libfuzzer_args: list[str]) -> None:
    atheris = _need_atheris()
    logging.disable(logging.CRITICAL)   # the live sources log their first damaged inputs
    t = TARGETS[target]
    with atheris.instrument_imports(include=list(t.instrument)):
        one = t.build()
    if t.mutator is None:
        atheris.Setup([sys.argv[0], *libfuzzer_args], one)
    else:
        atheris.Setup([sys.argv[0], *libfuzzer_args], one, custom_mutator=t.mutator)
    atheris.Fuzz()


def replay(target: str, files: list[str]) -> int:
    """Run inputs through a target without libFuzzer or atheris (a crash shows its traceback)."""
    logging.disable(logging.CRITICAL)
    workdir = tempfile.mkdtemp(prefix="rig-fuzz-replay-")
    os.environ[WORKDIR_ENV] = workdir
    try:
        one = TARGETS[target].build()
        for f in files:
            one(Path(f).read_bytes())
            print(f"{f}: no crash")
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


# --- the parent: seeds, one subprocess per target, the figures -----------------------------------

@dataclass
class Result:
    target: str
    runs: int | None
    wall_s: float
    cov: int | None
    ft: int | None
    corpus: int | None
    exec_per_s: int | None
    crashes: list[str]
    returncode: int
    detail: str = ""
    slow: tuple[str, ...] = ()    # inputs libFuzzer reported as slow (over 10 s), not crashes

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.crashes


_DONE = re.compile(r"#(\d+)\s+(?:DONE|INITED|NEW|REDUCE|pulse|RELOAD)\s+cov: (\d+) ft: (\d+) corp: (\d+)/")
_EXECS = re.compile(r"exec/s: (\d+)")
_UNITS = re.compile(r"stat::number_of_executed_units: (\d+)")
_ARTIFACT = re.compile(r"Test unit written to (\S+)")


def _python_traceback(log: str) -> str:
    start = log.find("=== Uncaught Python exception: ===")
    if start < 0:
        start = log.find("==ERROR") if "==ERROR" in log else log.find("ERROR: libFuzzer")
    return log[start:start + 3000] if start >= 0 else log[-3000:]


def run_target(name: str, runs: int, seed: int, corpus_root: Path | None, workdir: Path,
               timeout_s: int, verbose: bool) -> Result:
    t = TARGETS[name]
    seed_dir = workdir / "seeds" / name
    seed_dir.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(t.seeds()):
        (seed_dir / f"seed-{i:04d}").write_bytes(s[:t.max_len])
    corpus = (corpus_root / name) if corpus_root else (workdir / "corpus" / name)
    corpus.mkdir(parents=True, exist_ok=True)
    CRASH_DIR.mkdir(parents=True, exist_ok=True)
    before = set(CRASH_DIR.glob(f"{name}-*"))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, f"-runs={runs}", f"-seed={seed}",
           f"-max_len={t.max_len}", f"-timeout={timeout_s}", f"-artifact_prefix={CRASH_DIR}/{name}-",
           "-print_final_stats=1", str(corpus), str(seed_dir)]
    if (REGRESSIONS / name).is_dir():
        cmd.append(str(REGRESSIONS / name))
    env = {**os.environ, "PYTHONHASHSEED": "0", WORKDIR_ENV: str(workdir)}
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    chunks = []
    assert proc.stdout is not None
    for raw in proc.stdout:
        line = raw.decode("utf-8", "replace")
        chunks.append(line)
        if verbose:
            sys.stderr.write(f"  [{name}] {line}")
    proc.wait()
    wall = time.monotonic() - start
    log = "".join(chunks)
    stats = _DONE.findall(log)
    execs = _EXECS.findall(log)
    units = _UNITS.findall(log)
    written = sorted({str(p) for p in set(CRASH_DIR.glob(f"{name}-*")) - before if not p.name.endswith(".log")}
                     | set(_ARTIFACT.findall(log)))
    # libFuzzer also writes an input that took over 10 s (-report_slow_units): slow, not a crash
    crashes = [a for a in written if "slow-unit-" not in a]
    slow = [a for a in written if "slow-unit-" in a]
    detail = ""
    if proc.returncode != 0 or crashes:
        detail = _python_traceback(log)
        log_path = CRASH_DIR / f"{name}-{time.strftime('%Y%m%dT%H%M%S')}.log"
        log_path.write_text(log)
        detail += f"\n(full libFuzzer log: {log_path})"
    last = stats[-1] if stats else None
    return Result(name, int(units[-1]) if units else (int(last[0]) if last else None), wall,
                  int(last[1]) if last else None, int(last[2]) if last else None,
                  int(last[3]) if last else None, int(execs[-1]) if execs else None,
                  crashes, proc.returncode, detail, tuple(slow))


def _fmt(v) -> str:
    return "?" if v is None else f"{v:,}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        child(argv[1], argv[2:])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="Prerequisite: " + PREREQUISITE)
    ap.add_argument("target", nargs="?", help="one of: " + ", ".join(TARGETS) + ", or all")
    ap.add_argument("--runs", type=int, default=100_000, help="inputs per target (default 100000)")
    ap.add_argument("--seed", type=int, default=1, help="libFuzzer's random seed (default 1)")
    ap.add_argument("--corpus", type=Path, help="keep each target's corpus in DIR/TARGET (reused next time)")
    ap.add_argument("--timeout", type=int, default=30, help="seconds one input may take before it is a hang")
    ap.add_argument("--verbose", action="store_true", help="show libFuzzer's output")
    ap.add_argument("--list", action="store_true", help="list the targets and exit")
    ap.add_argument("--replay", nargs="+", metavar="FILE", help="run these inputs through TARGET, no fuzzing")
    args = ap.parse_args(argv)
    if args.list:
        for name, t in TARGETS.items():
            print(f"{name:11s} {t.build.__doc__.strip().splitlines()[0]}")
        return 0
    if args.target not in (*TARGETS, "all"):
        ap.error(f"give a target: {', '.join(TARGETS)} or all")
    if args.replay:
        return replay(args.target, args.replay)
    _need_atheris()
    names = list(TARGETS) if args.target == "all" else [args.target]
    base = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    workdir = Path(tempfile.mkdtemp(prefix="rig-fuzz-", dir=base))
    results = []
    try:
        print(f"atheris (libFuzzer) {', '.join(names)}: {args.runs:,} runs each, seed {args.seed}", flush=True)
        print(f"{'target':11s} {'runs':>9s} {'wall s':>8s} {'exec/s':>7s} {'cov':>6s} {'ft':>7s} {'corpus':>6s}  crashes",
              flush=True)
        for name in names:
            r = run_target(name, args.runs, args.seed, args.corpus, workdir, args.timeout, args.verbose)
            results.append(r)
            print(f"{name:11s} {_fmt(r.runs):>9s} {r.wall_s:8.1f} {_fmt(r.exec_per_s):>7s} {_fmt(r.cov):>6s} "
                  f"{_fmt(r.ft):>7s} {_fmt(r.corpus):>6s}  {len(r.crashes) if r.ok or r.crashes else 'failed'}",
                  flush=True)
            for path in r.slow:
                print(f"    slow input (over 10 s, not a crash): {path}", flush=True)
            if not r.ok:
                for c in r.crashes:
                    print(f"    crashing input: {c}", flush=True)
                print("    " + r.detail.replace("\n", "\n    "), flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    total = sum(r.wall_s for r in results)
    bad = [r.target for r in results if not r.ok]
    print(f"total {total:.1f} s; " + (f"crashes in: {', '.join(bad)}" if bad else "no crashes"), flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
