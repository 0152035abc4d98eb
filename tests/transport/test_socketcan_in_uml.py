"""SocketCAN ``vcan0`` from a host kernel without it: ``rig vcan-run`` (a User-Mode Linux kernel
with vcan0), the ``vcan`` tests inside it, and fars145 on vcan0 against the same run on the rig's
loopback bus.

First three quick checks of ``rig vcan-run`` itself: exit code, output, folder and environment;
the timeout; the message when the kernel's modules are missing.

Then the SocketCAN job. One UML boot serves it (the guest has one CPU, and a fars145 run there
takes one to three minutes, depending on how busy the host is). Inside, one shell script:

1. runs the ``vcan`` tests of ``tests/transport/test_can_bus.py`` (the back-to-back tests on
   SocketCAN, and ``auto`` picking vcan0), which skip on a host without vcan0;
2. starts ``candump -d -L vcan0`` (can-utils) and waits until its socket is bound;
3. runs the ``vcan`` test of ``tests/e2e/test_rig_up.py``: ``rig up --scenario fars145
   --can-interface socketcan --can-channel vcan0`` in lockstep, which must pass;
4. stops candump.

The two pytest runs are ``python -m pytest -q -m vcan -p no:cacheprovider FILE``, split only so
that candump hears the rig's run alone and the run of step 3 is also the run compared below (no
second fars145 in the guest). On the host the module then checks that every vcan test ran and
passed (none skipped); that the vcan0 run has the verdict, the per-message CAN frame counts and
the decoded ``/can/<Message>`` records (in order, with their simulated times) of the same run on
the rig's loopback virtual CAN bus (``fars145_safe`` of tests/conftest.py, where ``auto`` picks
the loopback bus; lockstep runs are deterministic, so the suite's run serves); and that candump
captured the frames of the run's ``can.log``.

The figures are printed (``pytest -s`` shows them) and, with ``RIG_SOCKETCAN_REPORT=FILE``, also
written to FILE (``.ci/run`` prints it as its SocketCAN job).
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import types
import xml.etree.ElementTree as ET
from collections import Counter, defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rig.runner import rig_command
from rig.vcan_vm import VcanVmError, find_uml
from transport.can_codec import VehicleCanCodec

REPO = Path(__file__).resolve().parents[2]
CAN_TESTS = "tests/transport/test_can_bus.py"
E2E_TESTS = "tests/e2e/test_rig_up.py"
# the vcan tests those files hold (at least these must run and pass inside the kernel)
EXPECTED_VCAN_TESTS = {
    CAN_TESTS: {"test_back_to_back_ecu_and_plant_processes[socketcan_vcan0]",
                "test_back_to_back_all_messages_reach_another_process[socketcan_vcan0]",
                "test_auto_uses_socketcan_when_present"},
    E2E_TESTS: {"test_fars145_on_socketcan_vcan0"},
}
VM_TIMEOUT_S = 600  # measured: 111-270 s for the guest's whole script, on a quiet to a very busy host
_CODEC = VehicleCanCodec()
ECU_IDS = {_CODEC.database.get_message_by_name(n).frame_id for n in _CODEC.messages_sent_by("ECU")}

_report: list[str] = []


def _say(line: str) -> None:
    print(line)
    _report.append(line)


@pytest.fixture(scope="module", autouse=True)
def _write_report():
    t0 = time.monotonic()
    yield
    if _report:
        _say(f"SocketCAN job: {time.monotonic() - t0:.1f} s wall for {Path(__file__).name}")
    path = os.environ.get("RIG_SOCKETCAN_REPORT")
    if path and _report:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text("\n".join(_report) + "\n")


# ---------------------------------------------------------------------------- rig vcan-run itself

def _uml_or_skip():
    try:
        return find_uml()
    except VcanVmError as exc:
        pytest.skip(f"no UML kernel with CAN modules here: {exc}")


def test_vcan_run_gives_the_command_this_folder_environment_output_and_exit_code(tmp_path):
    _uml_or_skip()
    env = {**os.environ, "RIG_VCAN_PROBE": "it's here"}
    p = subprocess.run([*rig_command(), "vcan-run", "--timeout", "120", "--", "sh", "-c",
                        'pwd; echo "$RIG_VCAN_PROBE"; cat /sys/class/net/vcan0/type; uname -r; '
                        'echo to-stderr >&2; exit 7'],
                       cwd=tmp_path, env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=180)
    assert p.returncode == 7, p.stderr
    pwd, probe, link_type, release = p.stdout.splitlines()
    assert (pwd, probe, link_type) == (str(tmp_path.resolve()), "it's here", "280")  # 280: ARPHRD_CAN
    assert release == find_uml().version
    assert "to-stderr" in p.stderr
    assert "vcan-run: UML kernel" in p.stderr and "command exited 7" in p.stderr


def test_vcan_run_kills_the_kernel_at_its_timeout():
    _uml_or_skip()
    t0 = time.monotonic()
    p = subprocess.run([*rig_command(), "vcan-run", "--timeout", "3", "--", "sleep", "120"], cwd=REPO,
                       capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=120)
    assert p.returncode == 124, p.stderr
    assert "timed out after 3 s (--timeout)" in p.stderr and "killed the UML kernel" in p.stderr
    assert time.monotonic() - t0 < 60


def test_missing_kernel_modules_say_what_to_install(tmp_path):
    (tmp_path / "6.1.0").mkdir()
    with pytest.raises(VcanVmError, match=r"install user-mode-linux and kmod: \./install\.sh as root"):
        find_uml(modules_root=tmp_path)


# ---------------------------------------------------------------------------- the SocketCAN job

def _guest_script(work: Path, candump: str | None) -> str:
    py = shlex.quote(sys.executable)
    w = shlex.quote(str(work))

    def pytest_cmd(name: str, file: str) -> str:
        return (f"{py} -m pytest -q -rs -m vcan -p no:cacheprovider --basetemp={w}/{name}-tmp "
                f"--junitxml={w}/{name}.xml {file} > {w}/{name}.out 2>&1; echo $? > {w}/{name}.rc")

    start_candump = [
        # -d: candump says so (a DROPCOUNT line) if its socket dropped frames
        f"{shlex.quote(candump)} -d -L vcan0 > {w}/candump.log 2> {w}/candump.err &",
        "CD=$!",
        "n=0; until grep -q 'vcan0 .* raw$' /proc/net/can/rcvlist_all; do n=$((n+1)); "
        "[ $n -gt 200 ] && break; sleep 0.05; done",
    ] if candump else []
    stop_candump = [f"kill -INT $CD; wait $CD; echo $? > {w}/candump.rc"] if candump else []
    return "\n".join([
        f"cd {shlex.quote(str(REPO))}",
        f"stamp() {{ date +%s.%N > {w}/$1.t; }}",
        "stamp start",
        pytest_cmd("can_tests", CAN_TESTS),
        "stamp can_tests",
        *start_candump,
        "stamp candump",
        pytest_cmd("e2e_tests", E2E_TESTS),
        "stamp e2e_tests",
        *stop_candump,
        "",
    ])


@pytest.fixture(scope="module")
def uml(tmp_path_factory):
    """The guest's session: its files, exit codes and wall times."""
    setup = _uml_or_skip()
    candump = shutil.which("candump")  # without it only the candump test skips
    work = tmp_path_factory.mktemp("uml_vcan")
    (work / "guest.sh").write_text(_guest_script(work, candump))
    cmd = [*rig_command(), "vcan-run", "--timeout", str(VM_TIMEOUT_S), "--", "sh", str(work / "guest.sh")]
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, stdin=subprocess.DEVNULL,
                       timeout=VM_TIMEOUT_S + 60)
    wall = time.monotonic() - t0
    s = types.SimpleNamespace(work=work, rc=p.returncode, stdout=p.stdout, stderr=p.stderr, wall_s=wall,
                              kernel=setup.version, candump=candump)
    if p.returncode != 0:
        _say(f"SocketCAN job: rig vcan-run exited {p.returncode} after {wall:.1f} s: {p.stderr.strip()[-2000:]}")
    assert p.returncode == 0, f"rig vcan-run exited {p.returncode}\n{p.stdout}\n{p.stderr}"
    t = {k: float((work / f"{k}.t").read_text()) for k in ("start", "can_tests", "candump", "e2e_tests")}
    s.boot_s = wall - (t["e2e_tests"] - t["start"])  # boot, set-up and power-off
    s.can_tests_s = t["can_tests"] - t["start"]
    s.e2e_tests_s = t["e2e_tests"] - t["candump"]
    _say(f"SocketCAN job: UML kernel {setup.version} with vcan0; {wall:.1f} s wall in all: "
         f"vcan tests of {CAN_TESTS} {s.can_tests_s:.1f} s, of {E2E_TESTS} (fars145 on vcan0) "
         f"{s.e2e_tests_s:.1f} s, boot + power-off {s.boot_s:.1f} s")
    return s


def _junit(path: Path) -> dict[str, str]:
    """test name -> passed / failed / skipped: reason."""
    out = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        outcome = "passed"
        for child in case:
            if child.tag in ("failure", "error"):
                outcome = "failed"
            elif child.tag == "skipped":
                outcome = f"skipped: {child.get('message', '')}"
        out[case.get("name")] = outcome
    return out


@pytest.mark.e2e
def test_the_vcan_tests_run_and_pass_inside_the_uml_kernel(uml):
    for name, file in (("can_tests", CAN_TESTS), ("e2e_tests", E2E_TESTS)):
        output = (uml.work / f"{name}.out").read_text()
        rc = int((uml.work / f"{name}.rc").read_text())
        assert rc == 0, f"pytest -m vcan {file} exited {rc} inside UML:\n{output[-4000:]}"
        results = _junit(uml.work / f"{name}.xml")
        assert EXPECTED_VCAN_TESTS[file] <= set(results), (file, results)
        not_passed = {k: v for k, v in results.items() if v != "passed"}
        assert not not_passed, f"{file}: vcan tests that did not pass inside UML: {not_passed}"
        _say(f"  {file}: {len(results)} vcan tests passed inside UML, none skipped: {sorted(results)}")


def _can_records(run: Path) -> dict[str, list]:
    """Per /can/<Message> topic: (publish time, decoded record) in log order. The publish time is
    the simulated time of the tick; the log time is wall clock (the run's start plus it) and left
    out, as would be a record key naming wall time (the records hold none: frame id, data,
    counter, CRC, signals)."""
    out = defaultdict(list)
    with open(run / "run.mcap", "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.startswith("/can/"):
                rec = {k: v for k, v in json.loads(message.data).items() if "wall" not in k}
                out[channel.topic].append((message.publish_time, rec))
    return dict(out)


def _vcan0_run(uml) -> Path:
    runs = [p.parent for p in (uml.work / "e2e_tests-tmp").rglob("summary.json")]
    assert len(runs) == 1, f"expected the one run of {E2E_TESTS}'s vcan test, found {runs}"
    return runs[0]


@pytest.fixture(scope="module")
def loopback_run(fars145_safe, runs_dir, rig):
    """fars145 on the rig's loopback virtual CAN bus, on the host: the suite's fars145_safe where
    'auto' picked it (a host without vcan0), else a run on a channel this kernel does not have."""
    if "loopback virtual CAN bus" in fars145_safe.summary["can_bus"]:
        return fars145_safe
    run = rig.up(runs_dir / "fars145_loopback", "--scenario", "fars145", "--can-interface", "auto",
                 "--can-channel", "rigloop0", "--quiet")
    assert run.returncode == 0, run.stderr[-3000:]
    return run


@pytest.mark.e2e
def test_fars145_on_vcan0_records_what_the_loopback_bus_run_records(uml, loopback_run):
    vcan = _vcan0_run(uml)
    a = json.loads((vcan / "summary.json").read_text())
    b = loopback_run.summary
    assert a["can_bus"].startswith("python-can interface 'socketcan'"), a["can_bus"]
    assert "loopback virtual CAN bus" in b["can_bus"], b["can_bus"]
    assert (a["verdict"], a["collision"], a["min_distance_m"]) == (b["verdict"], b["collision"], b["min_distance_m"])
    # the counts per message (sent, received, dropped, invalid, ...: those both summaries give)
    assert sorted(a["links"]["can"]) == sorted(b["links"]["can"])
    for name, ca in a["links"]["can"].items():
        cb = b["links"]["can"][name]
        keys = set(ca) & set(cb)
        assert {"sent", "received", "dropped"} <= keys, (name, ca, cb)
        assert {k: ca[k] for k in keys} == {k: cb[k] for k in keys}, name
    ra, rb = _can_records(vcan), _can_records(loopback_run.out)
    assert sorted(ra) == sorted(rb)
    for topic in ra:
        assert len(ra[topic]) == len(rb[topic]), topic
        first = next((i for i, (x, y) in enumerate(zip(ra[topic], rb[topic])) if x != y), None)
        assert first is None, f"{topic}: record {first} differs: vcan0 {ra[topic][first]} loopback {rb[topic][first]}"
    counts = {name: c["sent"] for name, c in a["links"]["can"].items()}
    _say(f"  fars145 on vcan0 (UML) vs the loopback bus (host): verdict {a['verdict']} / {b['verdict']}, "
         f"min distance {a['min_distance_m']:.2f} m both, {a['totals']['can']['sent']} CAN frames "
         f"({a['totals']['can']['dropped']} dropped), the same per message {counts}; "
         f"{sum(len(v) for v in ra.values())} decoded /can records equal in order; rig up wall "
         f"{a['total_wall_time_s']:.1f} s in UML (run {a['run_wall_time_s']:.1f} s, real-time factor "
         f"{a['realtime_factor']}), {b['total_wall_time_s']:.1f} s on the host")


def _frames(path: Path) -> list[tuple[float, int, str]]:
    """(timestamp, id, data hex) of each frame line of a candump -L style log (the rig's can.log
    is python-can's CanutilsLogWriter: the same format, plus an R/T direction word)."""
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        assert not line.startswith("DROPCOUNT"), f"{path.name}:{n}: candump's socket dropped frames: {line}"
        words = line.split()
        ident, data = words[2].split("#")
        out.append((float(words[0].strip("()")), int(ident, 16), data.upper()))
    return out


@pytest.mark.e2e
def test_candump_on_vcan0_hears_the_frames_of_can_log(uml):
    if uml.candump is None:
        pytest.skip("candump not found (Debian package can-utils; ./install.sh as root installs it)")
    assert int((uml.work / "candump.rc").read_text()) == 0, (uml.work / "candump.err").read_text()
    log = _frames(_vcan0_run(uml) / "can.log")
    dump = _frames(uml.work / "candump.log")
    assert len(dump) == len(log) > 0
    # every message's frames: the same data in the same order (so each sender's frames too)
    per_id = lambda frames: {i: [d for _t, j, d in frames if j == i] for i in {j for _t, j, _d in frames}}
    assert per_id(dump) == per_id(log)
    # The one order can.log cannot give is the bus order between the ECU and the plant within a tick:
    # it holds each process's frames of a tick in one batch as the recorder got them, while both send
    # at once on the bus. So: each bus frame's tick time (its can.log timestamp, found by message and
    # number: the simulated time, plus the run's wall-clock start where the recorder adds it) never
    # goes back, and sorted by (tick time, id) the two are the same list.
    seen: Counter = Counter()
    sim_t = {}
    for t, i, _d in log:
        sim_t[i, seen[i]] = t
        seen[i] += 1
    seen.clear()
    bus_t = []
    for _t, i, _d in dump:
        bus_t.append(sim_t[i, seen[i]])
        seen[i] += 1
    assert all(x <= y for x, y in zip(bus_t, bus_t[1:])), "a frame on vcan0 came before one of an earlier tick"
    ordered = lambda frames, ts: sorted(zip(ts, (i for _t, i, _d in frames), (d for _t, _i, d in frames)))
    assert ordered(dump, bus_t) == ordered(log, [t for t, _i, _d in log])
    same_place = sum(1 for x, y in zip(dump, log) if x[1:] == y[1:])
    ecu = lambda frames: [f[1:] for f in frames if f[1] in ECU_IDS]
    plant = lambda frames: [f[1:] for f in frames if f[1] not in ECU_IDS]
    assert ecu(dump) == ecu(log) and plant(dump) == plant(log)
    _say(f"  candump -L vcan0 beside the run: {len(dump)} frames, can.log {len(log)}: the same ids and data, "
         f"in the same order per message and per sender (ECU {len(ecu(dump))}, plant {len(plant(dump))}); "
         f"{same_place} of {len(dump)} at the same place in the interleaving of the two senders")
