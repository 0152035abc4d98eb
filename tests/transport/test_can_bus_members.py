"""Who is on the rig's loopback CAN bus: the server names its own processes and the strangers.

The server runs as its own process, started the way the supervisor starts it (``python -m
transport.socketcand_server ... --report-file R --run-dir D``). The rig's processes are stood in for
by a small python-can script whose command line has a rig module and ``--config D/config.json``,
as the supervisor's ``python -m <module> --config <run_dir>/config.json`` has; the stranger is this
test process with a plain python-can client, which replays a SteeringCommand frame it saw and then
sends frames of FFs on its id (issue 19). Every check reads the JSON report the server writes.
"""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import pytest

from transport.can_bus_peers import RIG_MODULE_NAMES

REPO = Path(__file__).resolve().parents[2]
LOOPBACK = "127.0.0.1"
N_PER_ID = 30
ECU_IDS = (0x101, 0x102)
PLANT_IDS = (0x201, 0x202, 0x203, 0x204, 0x205)

logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/net"),
                                reason="finding a client's process needs Linux /proc")

# A stand-in for one of the rig's processes: connects to the bus, says READY, on GO sends
# N frames per id (1 ms apart) and says SENT, counts what it receives until STOP, prints the counts.
MEMBER = textwrap.dedent('''
    import json, sys, threading, time
    import can
    argv = sys.argv
    port = int(argv[argv.index("--port") + 1])
    ids = [int(x, 16) for x in argv[argv.index("--ids") + 1].split(",")]
    n = int(argv[argv.index("--n") + 1])
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
    received = {}
    stop = threading.Event()
    def receive():
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is not None:
                key = f"{msg.arbitration_id:03X}"
                received[key] = received.get(key, 0) + 1
    reader = threading.Thread(target=receive)
    reader.start()
    print("READY", flush=True)
    assert sys.stdin.readline().strip() == "GO"
    for i in range(n):
        for can_id in ids:
            bus.send(can.Message(arbitration_id=can_id, is_extended_id=False,
                                 data=bytes([i & 0xFF, can_id & 0xFF, 0, 0, 0, 0, 0, 0])))
        time.sleep(0.001)
    print("SENT", flush=True)
    assert sys.stdin.readline().strip() == "STOP"
    stop.set()
    reader.join()
    bus.shutdown()
    print(json.dumps(received), flush=True)
''')


def wait_until(predicate, timeout_s: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def env() -> dict[str, str]:
    e = dict(os.environ, PYTHONUNBUFFERED="1")
    e["PYTHONPATH"] = str(REPO) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    return e


class Bus:
    """The bus server process, as the supervisor starts it, and its report file."""

    def __init__(self, tmp_path: Path) -> None:
        self.run_dir = tmp_path / "run"
        self.run_dir.mkdir()
        (self.run_dir / "config.json").write_text("{}\n")
        self.ready = self.run_dir / "canbus.port"
        self.report_file = self.run_dir / "canbus.json"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "transport.socketcand_server", "--host", LOOPBACK, "--port", "0",
             "--ready-file", str(self.ready), "--report-file", str(self.report_file),
             "--run-dir", str(self.run_dir)],
            cwd=REPO, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_until(lambda: self.proc.poll() is not None or (self.ready.exists() and self.ready.read_text().strip()),
                   30, "the server's ready file")
        assert self.proc.poll() is None, self.proc.communicate()
        self.port = int(self.ready.read_text())

    def report(self) -> dict | None:
        try:
            return json.loads(self.report_file.read_text())
        except FileNotFoundError:
            return None

    def stop(self) -> dict:
        """SIGINT, as the supervisor stops it; the final report."""
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=30)
        assert self.proc.returncode == 0, err
        self.stderr = err
        report = self.report()
        assert report is not None and report["final"] is True, report
        return report

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


@pytest.fixture
def bus(tmp_path):
    b = Bus(tmp_path)
    yield b
    b.kill()


class Member:
    """A stand-in for one of the rig's processes (``MEMBER`` above)."""

    def __init__(self, script: Path, module: str, config: str, port: int, ids, cwd: Path,
                 detach: bool = False) -> None:
        args = [sys.executable, str(script), "-m", module, "--config", config, "--port", str(port),
                "--ids", ",".join(f"{i:03X}" for i in ids), "--n", str(N_PER_ID)]
        self.ids = ids
        self.proc = subprocess.Popen(args, cwd=cwd, env=env(), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.line() == "READY", self.proc.stderr.read() if self.proc.poll() is not None else ""

    @property
    def pid(self) -> int:
        return self.proc.pid

    def line(self) -> str:
        assert self.proc.stdout is not None
        return self.proc.stdout.readline().strip()

    def say(self, word: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(word + "\n")
        self.proc.stdin.flush()

    def go(self) -> None:
        self.say("GO")

    def stop(self) -> dict[str, int]:
        self.say("STOP")
        received = json.loads(self.line())
        self.proc.wait(20)
        assert self.proc.returncode == 0, self.proc.stderr.read()
        return received

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def member_script(tmp_path):
    script = tmp_path / "member.py"
    script.write_text(MEMBER)
    return script


def numbers(node, path="report"):
    """Every number in a JSON document, with where it is."""
    if isinstance(node, bool):
        return
    if isinstance(node, (int, float)):
        yield path, node
    elif isinstance(node, dict):
        for k, v in node.items():
            yield from numbers(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from numbers(v, f"{path}[{i}]")


def assert_nothing_negative(report: dict) -> None:
    negative = [(p, v) for p, v in numbers(report) if v < 0]
    assert not negative, negative


def by_name(report: dict) -> dict[str, dict]:
    return {c["name"]: c for c in report["clients"]}


def test_the_rig_names_its_own_processes_by_module_as_the_process_table_does():
    from rig.process_table import GNSS_BRIDGE, GNSS_REPLAYER, PROCESSES
    for spec in (*PROCESSES, GNSS_REPLAYER, GNSS_BRIDGE):
        assert RIG_MODULE_NAMES[spec.module] == spec.name, spec
    assert set(RIG_MODULE_NAMES) == {s.module for s in (*PROCESSES, GNSS_REPLAYER, GNSS_BRIDGE)}


def test_own_processes_are_named_and_a_replaying_stranger_is_listed_with_its_pid(bus, member_script):
    # the ECU with an absolute --config, the plant with one relative to its working directory
    ecu = Member(member_script, "ecu.main", str(bus.run_dir / "config.json"), bus.port, ECU_IDS, cwd=REPO)
    plant = Member(member_script, "plant.main", "config.json", bus.port, PLANT_IDS, cwd=bus.run_dir)
    stranger = can.Bus(interface="socketcand", host=LOOPBACK, port=bus.port, channel="vcan0")
    try:
        # the periodic report (every 1 s) names all three before anything is sent
        report = wait_until(lambda: (r := bus.report()) and r["totals"]["identify_pending"] == 0
                            and r["totals"]["clients"] == 3 and len(r["clients"]) == 3 and r,
                            what="a report naming three clients")
        assert report["final"] is False
        assert sorted(c["name"] for c in report["clients"] if c["own"]) == ["ecu", "plant"]

        ecu.go()
        plant.go()
        # the stranger waits for a SteeringCommand, replays it 50 times, then sends 50 frames of FFs
        seen = None
        received_by_stranger: dict[str, int] = {}
        deadline = time.monotonic() + 20
        while seen is None:
            assert time.monotonic() < deadline, "the stranger saw no SteeringCommand"
            msg = stranger.recv(1.0)
            if msg is not None:
                key = f"{msg.arbitration_id:03X}"
                received_by_stranger[key] = received_by_stranger.get(key, 0) + 1
                if msg.arbitration_id == 0x101:
                    seen = msg
        for _ in range(50):
            stranger.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=seen.data))
        for _ in range(50):
            stranger.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\xff" * 8))
        assert ecu.line() == "SENT" and plant.line() == "SENT"

        sent = N_PER_ID * (len(ECU_IDS) + len(PLANT_IDS)) + 100
        # every frame goes to the two other clients
        wait_until(lambda: (r := bus.report()) and r["totals"]["frames_out"] == 2 * sent,
                   what=f"{2 * sent} frames delivered")
        while (msg := stranger.recv(0.2)) is not None:
            key = f"{msg.arbitration_id:03X}"
            received_by_stranger[key] = received_by_stranger.get(key, 0) + 1
        got_ecu, got_plant = ecu.stop(), plant.stop()
    finally:
        stranger.shutdown()
        ecu.kill()
        plant.kill()
    report = bus.stop()
    print("[can-members]", json.dumps(report["totals"]))
    for c in report["clients"]:
        print(f"[can-members] {c['name']!r}: own {c['own']}, pid {c['pid']}, from {c['frames_from']}, "
              f"to {c['frames_to']}, {c['identified_by']}")

    assert_nothing_negative(report)
    names = by_name(report)
    assert len(names) == 3, list(names)
    assert names["ecu"]["own"] and names["ecu"]["pid"] == ecu.pid
    assert names["plant"]["own"] and names["plant"]["pid"] == plant.pid
    assert names["plant"]["config"] == os.path.realpath(bus.run_dir / "config.json")
    assert names["ecu"]["module"] == "ecu.main" and "--config" in names["ecu"]["cmdline"]
    assert names["ecu"]["frames_from"] == {"101": N_PER_ID, "102": N_PER_ID}
    assert names["plant"]["frames_from"] == {f"{i:03X}": N_PER_ID for i in PLANT_IDS}

    [stranger_entry] = report["strangers"]
    assert stranger_entry["own"] is False and stranger_entry["pid"] == os.getpid()
    assert stranger_entry["name"].startswith(f"stranger pid {os.getpid()} (")
    assert "pytest" in stranger_entry["cmdline"] or sys.argv[0] in stranger_entry["cmdline"]
    assert stranger_entry["frames_from"] == {"101": 100}
    assert stranger_entry["frames_to"] == sum(received_by_stranger.values())
    assert stranger_entry in report["clients"]

    # what each received, as the report says it delivered
    assert names["ecu"]["frames_to"] == sum(got_ecu.values())
    assert got_ecu == {**{f"{i:03X}": N_PER_ID for i in PLANT_IDS}, "101": 100}
    assert names["plant"]["frames_to"] == sum(got_plant.values())
    assert got_plant == {"101": N_PER_ID + 100, "102": N_PER_ID}
    for c in report["clients"]:
        assert c["disconnected_at"] is not None and c["disconnected_at"] >= c["connected_at"]
        assert c["errors"] == {} and c["bytes_from"] > 0 and c["bytes_to"] > 0

    t = report["totals"]
    assert (t["clients"], t["own"], t["strangers"], t["connected"]) == (3, 2, 1, 0)
    assert t["frames_in"] == sent and t["frames_out"] == 2 * sent and t["frames_dropped"] == 0
    assert t["frames_from_strangers"] == 100
    assert t["frames_to_strangers"] == stranger_entry["frames_to"]
    assert t["protocol_errors"] == 0 and t["internal_errors"] == 0
    assert t["bytes_in"] == sum(c["bytes_from"] for c in report["clients"])
    assert report["server"]["run_dir"] == os.path.realpath(bus.run_dir)
    assert "a stranger on the CAN bus" in bus.stderr and f"pid {os.getpid()}" in bus.stderr


IMPOSTOR = textwrap.dedent('''
    import os, sys, time
    import can
    argv = sys.argv
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=int(argv[argv.index("--port") + 1]),
                  channel="vcan0")
    with open(argv[argv.index("--pid-file") + 1] + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(argv[argv.index("--pid-file") + 1] + ".tmp", argv[argv.index("--pid-file") + 1])
    time.sleep(60)
''')


def test_a_copied_rig_command_line_from_outside_the_run_is_a_stranger(bus, tmp_path):
    """The command line of a rig process is public (ps); one that was not started by whoever
    started the server (the supervisor) does not become "plant" by copying it."""
    script = tmp_path / "impostor.py"
    script.write_text(IMPOSTOR)
    pid_file = tmp_path / "impostor.pid"
    # started through a shell that exits at once: the impostor is re-parented away from this test
    wrapper = subprocess.run(
        ["sh", "-c", f'"{sys.executable}" "{script}" -m plant.main --config "{bus.run_dir / "config.json"}" '
                     f'--port {bus.port} --pid-file "{pid_file}" < /dev/null > /dev/null 2>&1 &'],
        cwd=REPO, env=env(), timeout=30)
    assert wrapper.returncode == 0
    impostor = int(wait_until(lambda: pid_file.exists() and pid_file.read_text(), what="the impostor's pid"))
    try:
        report = wait_until(lambda: (r := bus.report()) and r["totals"]["clients"] == 1
                            and r["totals"]["identify_pending"] == 0 and r, what="the impostor identified")
    finally:
        try:
            os.kill(impostor, signal.SIGKILL)
        except ProcessLookupError:
            pass
    [entry] = report["clients"]
    assert entry["pid"] == impostor and entry["own"] is False, entry
    assert entry["name"].startswith(f"stranger pid {impostor} claims plant but"), entry["name"]
    assert "not started by the rig" in entry["identified_by"]
    assert entry["config"] == os.path.realpath(bus.run_dir / "config.json")
    assert report["strangers"] == [entry]
    assert_nothing_negative(bus.stop())


class RawClient:
    def __init__(self, port: int, handshake: bool = True) -> None:
        self.sock = socket.create_connection((LOOPBACK, port), timeout=10)
        assert self.sock.recv(256) == b"< hi >"
        if handshake:
            for command in (b"< open vcan0 >", b"< rawmode >"):
                self.sock.sendall(command)
                assert self.sock.recv(256) == b"< ok >"

    def close(self) -> None:
        self.sock.close()


# each malformed command in raw mode, and the kind it is counted as
MALFORMED = [
    (b"< send 1234 8 0 0 0 0 0 0 0 0 >", "bad_id"),
    (b"< send 800 1 00 >", "bad_id"),
    (b"< send 101 9 0 0 0 0 0 0 0 0 0 >", "bad_dlc"),
    (b"< send 101 2 00 >", "bad_dlc"),
    (b"< send 101 1 100 >", "bad_byte"),
    (b"< send 10G 1 00 >", "bad_hex"),
    (b"< send +01 1 00 >", "bad_hex"),
    (b"< send 101 1 +1 >", "bad_hex"),
    (b"< send 101 >", "send_short"),
    (b"< >", "empty"),
    (b"< bogus >", "unsupported"),
    (b"< rawmode >", "unsupported"),
    (b"< open vcan1 >", "unsupported"),
    (b"< s\xffnd 101 0 >", "non_ascii"),
    (b"garbage ", "outside_brackets"),
    (b"< send 101 1 0", "unterminated"),   # the next '<' comes before its '>'
    (b"<" + b"x" * 600, "too_long"),
]


def test_malformed_and_random_input_is_counted_by_kind_and_the_bus_goes_on(bus, member_script):
    ecu = Member(member_script, "ecu.main", str(bus.run_dir / "config.json"), bus.port, ECU_IDS, cwd=REPO)
    plant = Member(member_script, "plant.main", str(bus.run_dir / "config.json"), bus.port, PLANT_IDS,
                   cwd=REPO)
    try:
        # one client speaks every malformed command once, then a good frame
        crafted = RawClient(bus.port)
        for data, _ in MALFORMED[:-2]:
            crafted.sock.sendall(data)
        crafted.sock.sendall(b"< send 0FF 1 AA >")
        for data, _ in MALFORMED[-2:]:  # these two last: they swallow what follows them
            crafted.sock.sendall(data)
        # another throws random bytes and random near-commands, without a handshake
        rng = random.Random(19)
        alphabet = b"<> send0123456789ABCDEFGxyz+-_\xff\n\t"
        shaken = RawClient(bus.port, handshake=False)
        for _ in range(200):
            if rng.random() < 0.5:
                chunk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 700)))
            else:
                chunk = bytes(rng.choice(alphabet) for _ in range(rng.randint(1, 120)))
            try:
                shaken.sock.sendall(chunk)
            except OSError:
                break
        # and one sends half a command and hangs up
        half = RawClient(bus.port)
        half.sock.sendall(b"< send 101 8 0 0")
        half.close()

        want = {}
        for _, kind in MALFORMED:
            want[kind] = want.get(kind, 0) + 1

        def crafted_counted():
            r = bus.report()
            if not r:
                return None
            entries = [c for c in r["clients"] if c["errors_total"] == len(MALFORMED)]
            return r if entries and r["totals"]["identify_pending"] == 0 else None
        report = wait_until(crafted_counted, what="the crafted client's errors in the report")
        [entry] = [c for c in report["clients"] if c["errors_total"] == len(MALFORMED)]
        assert entry["errors"] == dict(sorted(want.items())), entry["errors"]
        assert entry["frames_from"] == {"0FF": 1} and entry["own"] is False
        assert entry["pid"] == os.getpid()

        # the bus still carries the rig's frames, all of them
        ecu.go()
        plant.go()
        assert ecu.line() == "SENT" and plant.line() == "SENT"
        own_sent = N_PER_ID * (len(ECU_IDS) + len(PLANT_IDS))
        wait_until(lambda: (r := bus.report()) and r["totals"]["frames_out"] >= own_sent + 2,
                   what="the rig's frames delivered")
        got_ecu, got_plant = ecu.stop(), plant.stop()
        crafted.close()
        shaken.close()
    finally:
        ecu.kill()
        plant.kill()
    for can_id in PLANT_IDS:
        assert got_ecu[f"{can_id:03X}"] == N_PER_ID
    assert got_plant["101"] >= N_PER_ID and got_plant["102"] >= N_PER_ID
    assert got_ecu.get("0FF") == 1 and got_plant.get("0FF") == 1  # the crafted client's good frame

    report = bus.stop()
    print("[can-members] fuzz totals", json.dumps(report["totals"]))
    assert_nothing_negative(report)
    t = report["totals"]
    assert t["internal_errors"] == 0
    assert t["protocol_errors"] == sum(c["errors_total"] for c in report["clients"]) >= len(MALFORMED) + 10
    assert set(t["errors_by_kind"]) >= set(want)
    names = by_name(report)
    assert names["ecu"]["own"] and names["plant"]["own"] and names["ecu"]["errors"] == {}
    assert len(report["strangers"]) == 3
    half_entry = max(report["strangers"], key=lambda c: c["client"])  # the last to connect
    assert half_entry["bytes_from"] == len(b"< open vcan0 >< rawmode >< send 101 8 0 0")
    assert half_entry["frames_from"] == {} and half_entry["errors"] == {}
    # gone before its process could be looked up (or not): named by pid, or else by its address
    assert half_entry["pid"] in (None, os.getpid()), half_entry
    if half_entry["pid"] is None:
        assert half_entry["name"].startswith(f"stranger at {half_entry['address']}"), half_entry
    print("[can-members] a client that hung up at once:", half_entry["name"], "-", half_entry["identified_by"])
    assert all(s["pid"] == os.getpid() for s in report["strangers"] if s is not half_entry)


def test_a_stranger_that_connects_in_a_loop_does_not_grow_the_report_without_bound(tmp_path):
    from transport.socketcand_server import MAX_LISTED_CLOSED, VirtualCanServer
    with VirtualCanServer(run_dir=tmp_path, identify_peers=False) as server:
        n = MAX_LISTED_CLOSED + 40
        for _ in range(n):
            c = RawClient(server.port, handshake=False)
            c.sock.sendall(b"< bogus >")
            c.close()
        wait_until(lambda: server.members_report()["totals"]["connected"] == 0, what="all gone")
        report = server.members_report()
    t = report["totals"]
    assert t["clients"] == n and t["strangers"] == n and t["own"] == 0
    assert len(report["clients"]) == t["clients_listed"] == MAX_LISTED_CLOSED
    assert t["clients_not_listed"] == 40
    assert t["errors_by_kind"] == {"unsupported": n} and t["protocol_errors"] == n
    assert_nothing_negative(report)


def test_the_periodic_report_is_always_whole_json(bus):
    """Read the report while the server rewrites it every second: never half a file."""
    clients = []
    reads = 0
    stop = threading.Event()
    failures: list[str] = []

    def reader():
        nonlocal reads
        while not stop.is_set():
            try:
                json.loads(bus.report_file.read_text())
                reads += 1
            except FileNotFoundError:
                pass
            except ValueError as exc:
                failures.append(str(exc))
    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(5):
            clients.append(RawClient(bus.port))
            time.sleep(0.6)
    finally:
        stop.set()
        t.join()
        for c in clients:
            c.close()
    assert not failures and reads > 10, (failures[:3], reads)
    report = bus.stop()
    assert report["totals"]["clients"] == 5


def test_the_owner_of_a_socket_is_the_process_not_its_fork():
    """A process that starts a subprocess shares its sockets with the child between fork and exec
    (an ECU running `gcc --version` while the bus server looked it up, found in CI): the owner is
    the eldest holder, not the newest pid."""
    from transport.can_bus_peers import find_socket_owner
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        code = textwrap.dedent(f"""
            import os, socket, sys, time
            s = socket.create_connection(("127.0.0.1", {listener.getsockname()[1]}))
            child = os.fork()
            if child == 0:
                time.sleep(30)   # holds the socket, as a fork before its exec does
                os._exit(0)
            print(os.getpid(), child, s.getsockname()[1], flush=True)
            sys.stdin.read()
            os.kill(child, 9)
        """)
        p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            conn, peer = listener.accept()
            with conn:
                parent_pid, child_pid, port = map(int, p.stdout.readline().split())
                assert peer[1] == port
                pid, _uid, how = find_socket_owner(peer, conn.getsockname())
                assert pid == parent_pid != child_pid, how
        finally:
            p.stdin.close()
            p.wait(timeout=10)
