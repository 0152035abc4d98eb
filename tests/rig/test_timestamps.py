"""The recording's time base: ``log_time`` and ``can.log`` in wall-clock epoch time (the run's start
plus the simulated time), the simulated time kept as ``publish_time``, and what the field's tools
(can-utils' ``log2asc``, Foxglove's timeline) make of it."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from collections import Counter
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from recorder.main import McapRecorder
from recorder.recovery import recover_messages, wall_t0_ns
from runtime.control_plane import encode_records
from transport.can_codec import VehicleCanCodec

T0_NS = 1_766_000_000_123_456_789   # 2025-12-17, with a sub-microsecond part that must not leak
TICK_NS = 10_000_000
LOG2ASC = shutil.which("log2asc")
NO_LOG2ASC = "can-utils' log2asc is not installed (Debian: apt-get install can-utils)"


def _steering_frames(codec: VehicleCanCodec, n: int) -> list[can.Message]:
    return [codec.encode("SteeringCommand", {"SteerAngleCmd": 0.001 * k, "CmdValid": 1, "SafetyFilterActive": 0})
            for k in range(n)]


def _record(run_dir: Path, ticks: int, t0_ns: int = T0_NS) -> list[can.Message]:
    """``ticks`` ticks of one CAN frame and one telemetry record each, 150 s of them at most."""
    codec = VehicleCanCodec()
    frames = _steering_frames(codec, ticks)
    rec = McapRecorder(run_dir, can_channel="vcan0", wall_t0_ns=t0_ns)
    for k, msg in enumerate(frames):
        rec.add_batch("ecu", encode_records([
            ("/can/SteeringCommand", k * TICK_NS, json.dumps(codec.recorded_form(codec.decode(msg))).encode()),
            ("/telemetry/ecu", k * TICK_NS, json.dumps({"k": k}).encode())]))
    rec.close()
    return frames


def _candump_times_us(path: Path) -> list[int]:
    out = []
    for line in path.read_text().splitlines():
        m = re.fullmatch(r"\((\d+)\.(\d{6})\) vcan0 [0-9A-F]{3}#[0-9A-F]* R", line)
        assert m, line
        out.append(int(m.group(1)) * 1_000_000 + int(m.group(2)))
    return out


def _asc(log: Path, out: Path) -> tuple[list[str], list[float]]:
    """log2asc's ASC file of a candump log: (its 'date' header lines, every frame's time in s)."""
    subprocess.run([LOG2ASC, "-I", str(log), "-O", str(out), "vcan0"], check=True, timeout=60)
    lines = out.read_text().splitlines()
    dates = [ln for ln in lines if ln.startswith("date ")]
    times = [float(ln.split()[0]) for ln in lines if re.match(r"\s+\d+\.\d+ ", ln)]
    return dates, times


# --- unit: the recorder's file side ------------------------------------------------------------------

def test_log_time_is_the_wall_clock_start_plus_the_simulated_time_which_publish_time_keeps(tmp_path):
    _record(tmp_path, 20)
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        msgs = [(c.topic, m.log_time, m.publish_time) for _, c, m in reader.iter_messages()]
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert len(msgs) == 40
    assert all(lt == T0_NS + pt for _, lt, pt in msgs)
    assert sorted(pt for t, _, pt in msgs if t == "/telemetry/ecu") == [k * TICK_NS for k in range(20)]
    assert meta["vve_rig.time"]["wall_t0_ns"] == str(T0_NS)
    assert wall_t0_ns(tmp_path / "run.mcap") == T0_NS
    # the stream reader every part of the rig reads recordings with gives the simulated time
    recovered, complete = recover_messages(tmp_path / "run.mcap")
    assert complete and sorted(t for topic, t, _ in recovered if topic == "/telemetry/ecu") == [
        k * TICK_NS for k in range(20)]


def test_a_recorder_without_a_wall_clock_start_keeps_the_simulated_time_in_both(tmp_path):
    rec = McapRecorder(tmp_path)
    rec.add_batch("ecu", encode_records([("/telemetry/ecu", 5 * TICK_NS, b"{}")]))
    rec.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        [(_, _, m)] = list(make_reader(f).iter_messages())
    assert m.log_time == m.publish_time == 5 * TICK_NS
    assert wall_t0_ns(tmp_path / "run.mcap") == 0


def test_can_log_timestamps_are_the_wall_clock_start_plus_the_simulated_time_to_the_microsecond(tmp_path):
    frames = _record(tmp_path, 250)
    us = _candump_times_us(tmp_path / "can.log")
    assert us == [T0_NS // 1000 + k * TICK_NS // 1000 for k in range(250)]   # exact integers, no float drift
    logged = list(can.CanutilsLogReader(tmp_path / "can.log"))   # python-can still reads it
    assert [bytes(m.data) for m in logged] == [bytes(m.data) for m in frames]
    assert logged[0].timestamp == pytest.approx(T0_NS / 1e9, abs=1e-6)


def test_a_later_start_moves_every_timestamp_by_that_offset_and_nothing_else(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    _record(a, 30)
    _record(b, 30, T0_NS + 86_400_000_000_123)
    ua, ub = _candump_times_us(a / "can.log"), _candump_times_us(b / "can.log")
    assert {y - x for x, y in zip(ua, ub)} == {(T0_NS + 86_400_000_000_123) // 1000 - T0_NS // 1000}
    strip = lambda p: [ln.split(" ", 1)[1] for ln in p.read_text().splitlines()]
    assert strip(a / "can.log") == strip(b / "can.log")


@pytest.mark.skipif(LOG2ASC is None, reason=NO_LOG2ASC)
def test_log2asc_writes_one_header_and_the_times_from_zero(tmp_path):
    """can-utils reads the time of a frame as epoch time: with timestamps from 0 (simulated time)
    it wrote a header per second and shifted every frame after the first second by -1 s."""
    _record(tmp_path, 300)   # 3 s
    dates, times = _asc(tmp_path / "can.log", tmp_path / "can.asc")
    assert len(dates) == 1
    assert "2025" in dates[0] and "1970" not in dates[0]
    assert times == pytest.approx([k * 0.01 for k in range(300)], abs=1e-6)


# --- end to end: a real run ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def second_fars145(rig, tmp_path_factory):
    """The same lockstep run as ``fars145_safe``, later: it differs only by its wall-clock start."""
    return rig.up(tmp_path_factory.mktemp("fars145_again") / "run", "--scenario", "fars145", "--quiet")


def _rig_messages(run_dir: Path) -> list[tuple[str, int, int, bytes]]:
    with open(run_dir / "run.mcap", "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in make_reader(f).iter_messages()]


@pytest.mark.e2e
def test_a_real_run_records_in_epoch_time_from_the_start_in_its_config(fars145_safe):
    run = fars145_safe
    assert run.returncode == 0, run.stderr[-3000:]
    t0 = json.loads((run.out / "config.json").read_text())["wall_t0_ns"]
    # taken by this run when the supervisor wrote its config.json (not a constant, not 1970)
    assert abs(t0 / 1e9 - (run.out / "config.json").stat().st_mtime) < 60
    assert run.summary["recorder"]["wall_t0_ns"] == t0 == wall_t0_ns(run.out / "run.mcap")
    msgs = _rig_messages(run.out)
    assert msgs and all(lt - pt == t0 for _, lt, pt, _ in msgs)
    assert max(pt for _, _, pt, _ in msgs) == pytest.approx(run.summary["sim_time_s"] * 1e9, abs=1e7)
    us = _candump_times_us(run.out / "can.log")
    assert min(us) == t0 // 1000 and len(us) == run.summary["totals"]["can"]["sent"]


@pytest.mark.e2e
@pytest.mark.skipif(LOG2ASC is None, reason=NO_LOG2ASC)
def test_log2asc_reads_a_real_runs_can_log_with_one_header_and_times_from_zero(fars145_safe, tmp_path):
    run = fars145_safe
    dates, times = _asc(run.out / "can.log", tmp_path / "can.asc")
    t0_s = json.loads((run.out / "config.json").read_text())["wall_t0_ns"] / 1e9
    print(f"\n[timestamps] log2asc: {len(dates)} header ({dates[0]}), {len(times)} frames, "
          f"{times[0]:.6f} .. {times[-1]:.6f} s")
    assert len(dates) == 1 and time.strftime("%Y", time.localtime(t0_s)) in dates[0]
    assert len(times) == run.summary["totals"]["can"]["sent"]
    assert times[0] == 0.0 and times == sorted(times)
    assert times[-1] == pytest.approx(run.summary["sim_time_s"], abs=0.011)
    # every frame at its simulated time: the plant's state frames are sent every 10 ms tick
    per_tick = Counter(round(t, 2) for t in times)
    assert len(per_tick) >= 0.99 * run.summary["sim_time_s"] / 0.01


@pytest.mark.e2e
def test_two_lockstep_runs_differ_only_by_their_wall_clock_start(fars145_safe, second_fars145):
    a, b = fars145_safe, second_fars145
    assert a.returncode == b.returncode == 0, b.stderr[-3000:]
    ta, tb = (json.loads((r.out / "config.json").read_text())["wall_t0_ns"] for r in (a, b))
    assert tb > ta
    ma, mb = _rig_messages(a.out), _rig_messages(b.out)
    assert all(lt - pt == ta for _, lt, pt, _ in ma) and all(lt - pt == tb for _, lt, pt, _ in mb)

    def signals(msgs):   # the QP's solve time is measured on the wall clock: the one field that differs
        out = []
        for topic, _lt, pt, data in msgs:
            if topic.startswith("/foxglove/"):
                continue
            d = json.loads(data)
            if topic == "/telemetry/ecu":
                d.pop("safety_solve_time_us", None)
            out.append((topic, pt, json.dumps(d, sort_keys=True)))
        return sorted(out)

    assert signals(ma) == signals(mb)
    # can.log: the same frames at the same simulated times (frames of one tick may be in either
    # process's order: the recorder writes batches as they arrive)
    frames = lambda r, t0: Counter((us - t0 // 1000, ln.split(" ", 1)[1]) for us, ln in
                                   zip(_candump_times_us(r.out / "can.log"),
                                       (r.out / "can.log").read_text().splitlines()))
    assert frames(a, ta) == frames(b, tb)
    # the Foxglove channels too, apart from the timestamps inside their messages (wall-clock by design)
    assert _foxglove_without_stamps(a.out) == _foxglove_without_stamps(b.out)


def _foxglove_without_stamps(run_dir: Path) -> dict[str, list]:
    """Per /foxglove/* topic: (publish_time, message without its timestamps), each message decoded
    with the schema stored in the file."""
    from google.protobuf import descriptor_pool, message_factory
    from google.protobuf.descriptor_pb2 import FileDescriptorSet
    from google.protobuf.json_format import MessageToDict

    def strip(o):
        if isinstance(o, dict):
            return {k: strip(v) for k, v in o.items() if k != "timestamp"}
        return [strip(v) for v in o] if isinstance(o, list) else o

    out, classes = {}, {}
    with open(run_dir / "run.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not channel.topic.startswith("/foxglove/"):
                continue
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for fd in FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            msg = MessageToDict(classes[schema.id].FromString(message.data))
            out.setdefault(channel.topic, []).append((message.publish_time, json.dumps(strip(msg), sort_keys=True)))
    assert set(out) >= {"/foxglove/map", "/foxglove/scene", "/foxglove/tf"}
    return out
