"""VVE replay with bad traces: a lost RTK fix degrades the ECU to its safe state after the
timeout and it recovers when the fix is back; damaged trace lines are counted and skipped; a trace
that cannot be used is one clear error (exit 2)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from recorder.recovery import recover_messages

pytestmark = pytest.mark.e2e
CAR_DRIVE = Path(__file__).resolve().parents[1] / "gnss" / "data" / "rtklib-py_demo5_b34f_f.pos"
START_S = 2571.0  # seconds into the drive: the car is moving at about 9.6 m/s


def _data_lines(text: str) -> list[int]:
    return [i for i, line in enumerate(text.split("\n")) if line and not line.startswith("%")]


def _copy_with(tmp_path: Path, edit) -> Path:
    lines = CAR_DRIVE.read_text().split("\n")
    data = _data_lines(CAR_DRIVE.read_text())
    edit(lines, data)
    out = tmp_path / "drive.pos"
    out.write_text("\n".join(lines))
    return out


def _events(run_dir: Path) -> list[dict]:
    recs, _ = recover_messages(run_dir / "run.mcap")
    return [dict(json.loads(d), t_s=t / 1e9) for topic, t, d in recs if topic == "/events"]


def test_a_lost_rtk_fix_puts_the_ecu_into_its_safe_state_after_the_timeout_and_back(tmp_path, rig):
    def float_for_three_seconds(lines, data):
        first = int(START_S)  # the trace is 1 Hz from its first data line
        for k in range(first + 2, first + 5):  # fixes 2, 3 and 4 s into the run: RTK float (Q=2)
            cols = lines[data[k]].split()
            cols[5] = "2"  # date, time, lat, lon, height, Q
            lines[data[k]] = "  ".join(cols)
    trace = _copy_with(tmp_path, float_for_three_seconds)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S), "--no-safety")
    assert run.returncode == 0, run.stderr[-2000:]
    s = run.summary
    assert s["vve"]["quality_sent"]["RTK_FLOAT"] == 3
    assert s["vve"]["ecu"]["rtk_fix_lost_episodes"] == 1
    ev = {e["event"]: e for e in _events(run.out) if e["source"] == "ecu"}
    lost, safe = ev["rtk_fix_lost"]["t_s"], ev["safe_state_entered"]["t_s"]
    back, recovered = ev["rtk_fix_regained"]["t_s"], ev["safe_state_recovered"]["t_s"]
    print(f"\n[vve] RTK float at {lost:.2f} s, safe state at {safe:.2f} s, fix back at {back:.2f} s, "
          f"safe state left at {recovered:.2f} s")
    assert 2.0 <= lost < 2.1 and safe - lost == pytest.approx(1.0, abs=0.02)
    assert 5.0 <= back < 5.1 and recovered > back
    assert ev["safe_state_entered"]["detail"]["rtk_fix"] is True
    assert s["watchdogs"]["ecu"]["reasons"] == {"rtk_fix": 1}
    # the replay's verdict says what the ECU did: the safe state is an intervention too
    assert s["verdict"] == "replayed" and "held its safe state" in s["reason"] and "rtk_fix" in s["reason"], s["reason"]
    assert "never intervened" not in s["reason"]


def test_damaged_trace_lines_are_counted_and_skipped(tmp_path, rig):
    def damage(lines, data):
        base = int(START_S)
        lines[data[base + 3]] = lines[data[base + 3]][:25]           # truncated line
        lines[data[base + 5]] = "this is not a solution line at all"  # junk
        lines.insert(data[base + 7], "\x00\xff garbage")
    trace = _copy_with(tmp_path, damage)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace),
                 "--trace-start", str(START_S))
    assert run.returncode == 0, run.stderr[-2000:]
    cfg = json.loads((run.out / "config.json").read_text())
    assert cfg["options"]["vve"]["trace_read"]["bad_fields"] == 3
    # in words, with the column that failed (the truncated line and the junk miss columns; the
    # garbage line has too few of them)
    assert "3 bad fields" in run.stderr and "bad fields by column:" in run.stderr, run.stderr[-2000:]
    assert sum(cfg["options"]["vve"]["trace_read"]["bad_columns"].values()) == 3


@pytest.mark.parametrize("content, message", [
    (b"", "0 usable fixes"),
    (b"% only a header\n% GPST latitude(deg)\n", "0 usable fixes"),
    (bytes(range(256)) * 40, "usable fixes"),
])
def test_a_trace_that_cannot_be_used_is_one_clear_error(tmp_path, rig, content, message):
    trace = tmp_path / "bad.pos"
    trace.write_bytes(content)
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--vve", "--trace", str(trace))
    assert run.returncode == 2
    assert message in run.stderr and str(trace) in run.stderr and "Traceback" not in run.stderr


def test_missing_trace_and_options_without_vve_are_clear_errors(tmp_path, rig):
    run = rig.up(tmp_path / "a", "--scenario", "fars145", "--vve", "--trace", str(tmp_path / "nope.pos"))
    assert run.returncode == 2 and "no such file" in run.stderr
    run = rig.up(tmp_path / "b", "--scenario", "fars145", "--trace", str(CAR_DRIVE))
    assert run.returncode == 2 and "--trace needs --vve" in run.stderr
    run = rig.up(tmp_path / "c", "--scenario", "fars145", "--vve")
    assert run.returncode == 2 and "--vve needs --trace" in run.stderr
