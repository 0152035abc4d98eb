"""The kernel's netem against the rig's own impairment of the same delay, on the world -> ECU UDP link.

    python benchmarks/netem_vs_impairment.py [--count 400] [--block 100] [--orders scheduler,ecu-first]
                                             [--json OUT] [--raw OUT] [--timeout S]
    rig vcan-run -- python benchmarks/netem_vs_impairment.py --inside [--count 400] [--out FILE]

The host has no netem (``sch_netem``), but Debian's User-Mode Linux kernel has it as a module, so
the measurement runs inside ``rig vcan-run`` (``--inside``: checks ``tc``, loads ``sch_netem``,
``sch_prio`` and ``cls_u32``, proves netem works on ``lo``, then measures). Without ``--inside`` the
script starts ``rig vcan-run`` itself, reads the raw samples back (hostfs: the guest writes the
host's files), prints the table and checks the tolerance. The guest has one slow CPU, on which a
whole ``rig up --realtime`` does not keep real time, so the comparison is at the link level, with
the rig's own link ends in two processes (their stdin/stdout carry one JSON line per run):

* **world**: the rig's :class:`~transport.links.UdpLinkEnd` on the world's port, paced by the
  rig's :class:`~runtime.clock.Ratekeeper` at 100 Hz from a start instant shared with the ECU, as
  the world's process loop is: each frame it drains its inputs, sends an ``ObjectList`` (3
  objects, 168 bytes) in the first frame of every 50 ms sensor period (20 Hz), stamped with the
  frame's time on the CLOCK_MONOTONIC run clock (``frame * 10 ms`` from the shared start, the
  ``t_ns`` the world stamps and submits with), then calls ``pump(t_ns)``, as the loop's ``_pump``.
* **ECU**: the rig's ``UdpLinkEnd`` on the ECU's port, in the ECU's loop: ``Ratekeeper.wait``,
  ``drain``, ``end_of_frame``, on the same 10 ms grid.

The endpoint under both link ends is the rig's ``UdpEndpoint`` with a note of the time: the world's
of each ``sendto`` (and its frame), the ECU's of each ``recv`` together with the kernel's receive
timestamp of that datagram (``SIOCGSTAMPNS``, the ``skb`` time stamp taken as loopback hands it
to the receiving stack, CLOCK_REALTIME, converted to CLOCK_MONOTONIC with an offset measured per
run). Per datagram, in ms after its sender time:

* (a) **arrival** at the ECU's socket (the kernel's timestamp). On one CPU a receiver's own clock
  reading can only be taken when it gets the CPU, and in a once-a-frame drain that is the frame,
  so the kernel's stamp, read at the recv, is what "arrival" means here;
* (b) **what the ECU sees**: the time of the ECU frame whose drain read it (a multiple of 10 ms);
* the **release** frame (the world frame that put it on the wire) and the time **on the wire**
  (arrival - the world's sendto; netem's own delay on the netem path).

Paths: **rig** -- the rig's impairment on ``world-ecu`` (``ImpairmentSpec(delay_s=D, jitter=...)``
through ``build_impairments``, as the world process builds it), nothing on ``lo``; **netem** -- no
impairment in the rig, the kernel's netem on ``lo`` for the ECU's port only::

    tc qdisc add dev lo root handle 1: prio
    tc qdisc add dev lo parent 1:3 handle 30: netem delay Dms [Jms distribution normal]
    tc filter add dev lo parent 1: protocol ip prio 1 u32 match ip protocol 17 0xff \\
        match ip dport ECU_PORT 0xffff flowid 1:3

(prio's default priomap never uses band 3, so only the filtered datagrams meet netem.) Cases:
``baseline`` (D = 0: no impairment; netem ``delay 0ms``), ``d20`` (20 ms, no jitter), ``d50j10``
(50 ms, normal jitter with a 10 ms standard deviation). Read orders: ``scheduler`` (the guest's
scheduler decides whether the world or the ECU runs first when their frames start together on the
one CPU) and ``ecu-first`` (the ECU's process is SCHED_FIFO, so it reads at its frame's start, as
on a core of its own; the lab's order). Each (order, case) runs ``--count`` lists per path in
blocks of ``--block``, the paths alternating block by block so both see the same host load.

Reported per order, case and path: mean, 5 %-trimmed mean, p10, median, p90, p99; the two-sample
Kolmogorov-Smirnov statistic (``scipy.stats.ks_2samp``) between the netem and the rig sample of
(a) and (b), and between the rig's release frames and netem's own delay put up to the frame grid.

**Tolerance** (the constants below; :func:`checks`; docs/impairment.md, "Against the kernel's
netem", gives the reasons and the measured table): no datagram lost; netem's own fixed delay
within 0.5 ms of D in the median (its timer on the guest); with jitter, netem's own delay within
2 ms plus 3 standard errors of the rig's draws in the median, of the same shape (KS, medians put
together, below its 1 % critical value against 10 000 draws of the rig's impairment), its p10-p90
spread that of the normal within 3 % plus 3 standard errors, and at least 99 % of the rig's lists
released at the first frame the world ran at or after their draw; (a) of a fixed delay, less the
world's own send latency, within 0.5 ms in the median; (b) within one 10 ms frame (5 %-trimmed
means, plus 3 standard errors; fixed delays: medians, equal in the ``ecu-first`` order); in the
``ecu-first`` order at least 95 % of the rig's lists read at the ECU's first frame after their
release frame.

Exit code (host mode): 0 when every check passes, 1 when one fails, 2 when the measurement could
not be made (the message says why: no UML kernel, no netem module, no tc, ...).
"""
from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SIOCGSTAMPNS = 0x8907            # the kernel's receive timestamp of the last datagram read
TIMESPEC = struct.Struct("@ll")
FRAME_NS = 10_000_000              # the rig's 100 Hz frame
SENSOR_FRAMES = 5                  # ObjectList at 20 Hz: one per 5 frames
WORLD_PORT, ECU_PORT = 47131, 47132
SEED = 13                          # the rig's impairment seed of block b of order o: SEED + 100 o + b
# name, fixed delay (s), normal jitter standard deviation (s) or None
CASES = (("baseline", 0.0, None), ("d20", 0.020, None), ("d50j10", 0.050, 0.010))
PATHS = ("rig", "netem")
# who reads first when the world's and the ECU's frames start together on the guest's one CPU:
# "scheduler" -- the guest's scheduler decides (both processes SCHED_OTHER); "ecu-first" -- the ECU's
# process is SCHED_FIFO, so it reads at its frame's start as it would on a core of its own
ORDERS = ("scheduler", "ecu-first")
NETEM_MODULES = ("sch_netem", "sch_prio", "cls_u32")
UML_MODULES = Path("/usr/lib/uml/modules")
START_MARGIN_NS = 250_000_000      # t0 this far after both processes said they are ready
TAIL_S = 0.25                      # frames run after the last send (plus D + 6 sigma), so nothing is in flight
DEFAULT_BLOCK = 100                # lists per block; the two paths alternate block by block (same host load)
CAP_FRAMES = 300                   # a starved guest gets 3 s more to finish the sends before the case stops
STARVED_RETRIES = 2                # a block that hit its cap is measured again this many times at most

# the tolerance (module docstring; docs/impairment.md, "Against the kernel's netem", explains each)
NETEM_MEDIAN_TOL_MS = 0.5          # netem's own fixed delay: its hrtimer on the guest, in the median
NETEM_JITTER_MEDIAN_TOL_MS = 2.0   # netem's jittered delay: its releases fall late while the guest's CPU is
                                   # busy (measured +0.9 to +1.7 ms in the median), plus 3 standard errors
REFERENCE_DRAWS = 10_000           # draws of the rig's impairment that stand for its delay distribution
NETEM_SPREAD_TOL = 0.03            # netem's p10-p90 spread vs the normal's 2.563 sigma (its draws come from a
                                   # table), on top of 3 standard errors of the sample's spread
ARRIVAL_MEDIAN_TOL_MS = 0.5        # (a) less the world's send latency, fixed delay: netem vs rig, median
KS_ALPHA = 0.01                    # KS: "same distribution" rejected at 1 %
SEEN_TOL_MS = 10.0                 # (b): one frame (mean: plus 3 standard errors; fixed delay: median)
TRIM = 0.05                        # (b): the means compared leave out 5 % at each end (the guest's stalls)
RIG_AT_CEIL_MIN = 0.99             # the rig's pump releases a list at the first frame the world runs at or
                                   # after its draw (by design: all of them)
RIG_NEXT_FRAME_MIN = 0.95          # ecu-first: the ECU reads the rig's list at its first frame after the release
QUANTILES = (("p10", 10), ("median", 50), ("p90", 90), ("p99", 99))


class MeasurementError(RuntimeError):
    """The measurement cannot be made here; the message says what is missing."""


# ---------------------------------------------------------------------------- the two processes

def _objects():
    from transport.udp_codec import ObjectRecord
    return [ObjectRecord(i, kind, 20.0 + 5 * i, -1.5 + i, 0.1 * i, 1.2, 0.0, 0.6 if kind != "vehicle" else 4.5,
                         0.6 if kind != "vehicle" else 1.8)
            for i, kind in enumerate(("pedestrian", "bicyclist", "vehicle"))]


def _stamped_endpoint_class():
    from transport.udp_link import UdpEndpoint

    class StampedEndpoint(UdpEndpoint):
        """The rig's UDP endpoint, noting the time of every sendto, and of every recv with the
        kernel's receive timestamp of the datagram it returned (SIOCGSTAMPNS, CLOCK_REALTIME)."""

        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            self.wire_ns: list[list[int]] = []   # [sequence, monotonic before sendto, frame time]
            self.frame_ns = 0                     # the sender's frame time, set by its loop
            self.last_recv_ns = 0
            self.last_kernel_ns = 0
            try:  # the first ask switches the kernel's receive timestamps on (there is none yet)
                fcntl.ioctl(self.fileno(), SIOCGSTAMPNS, bytes(16))
            except OSError:
                pass

        def send(self, datagram: bytes) -> None:
            self.wire_ns.append([int.from_bytes(datagram[8:12], "little"), time.monotonic_ns(), self.frame_ns])
            super().send(datagram)

        def recv(self, timeout: float | None = 0.0) -> bytes | None:
            data = super().recv(timeout)
            if data is not None:
                self.last_recv_ns = time.monotonic_ns()
                sec, nsec = TIMESPEC.unpack(fcntl.ioctl(self.fileno(), SIOCGSTAMPNS, bytes(16)))
                self.last_kernel_ns = sec * 1_000_000_000 + nsec
            return data

    return StampedEndpoint


def realtime_offset_ns() -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC, from the tightest of a few sandwiched readings."""
    best = None
    for _ in range(20):
        m1 = time.monotonic_ns()
        r = time.time_ns()
        m2 = time.monotonic_ns()
        if best is None or m2 - m1 < best[0]:
            best = (m2 - m1, r - (m1 + m2) // 2)
    return best[1]


def _run_world(run: dict) -> dict:
    """One case's sending side: returns per datagram the frame it was sent in and when it hit the wire."""
    from runtime.clock import Ratekeeper
    from transport import udp_codec
    from transport.impairment import ImpairmentSpec
    from transport.links import UdpLinkEnd, build_impairments

    t0 = run["t0_ns"]
    spec = ImpairmentSpec(delay_s=run["delay_s"],
                          jitter="none" if run["jitter_s"] is None else f"normal:{run['jitter_s']!r}")
    imps = build_impairments({"world-ecu": spec.to_dict()}, "world", run["seed"]) if run["path"] == "rig" else {}
    ep = _stamped_endpoint_class()(("127.0.0.1", WORLD_PORT), ("127.0.0.1", ECU_PORT))
    link = UdpLinkEnd(ep, sends=[udp_codec.ObjectList.NAME], receives=[udp_codec.EgoState.NAME],
                      sent={}, record=lambda *_: None, impairments=imps)
    objects = _objects()
    rk = Ratekeeper(1e9 / FRAME_NS, t0)
    late: list[float] = []       # ms after each frame's deadline, as the loop starts the frame's work
    frames: list[int] = []       # the frames it ran (a late loop skips some)
    sends, period, list_id = [], -1, 0
    try:
        while True:
            frame, _elapsed = rk.wait()
            late.append((time.monotonic_ns() - t0 - frame * FRAME_NS) / 1e6)
            frames.append(frame)
            t_ns = ep.frame_ns = frame * FRAME_NS
            link.drain()                                   # the world reads its inputs (none come)
            if frame // SENSOR_FRAMES != period and list_id < run["count"]:
                period = frame // SENSOR_FRAMES            # a new sensor period: this frame sends
                sends.append([list_id, t_ns, time.monotonic_ns() - t0])
                for part in udp_codec.ObjectList.split(list_id, objects):
                    link.send(part, t_ns)
                list_id += 1
            link.pump(t_ns)                                # as the loop's _pump, after step
            held = sum(imp.pending() for imp in link.impairments.values())
            if (list_id == run["count"] and not held and frame >= run["last_frame"]) or frame >= run["cap_frame"]:
                break
        pending = sum(imp.pending() for imp in link.impairments.values())
        capped = list_id < run["count"] or pending > 0
    finally:
        ep.shutdown()
    return {"sends": sends, "wire": [[seq, w - t0, f] for seq, w, f in ep.wire_ns], "pending_at_end": pending,
            "capped": capped,
            "impairment": {k: v.stats() for k, v in link.impairments.items()},
            "lateness_ms": late, "frames_run": frames, "frames_skipped": rk.frame + 1 - len(late)}


def _run_ecu(run: dict) -> dict:
    """One case's receiving side, the ECU's loop: wait for the frame, drain, age. Per datagram:
    sequence, sender time, kernel arrival at the socket, the read in the drain, the frame's time."""
    from runtime.clock import Ratekeeper
    from transport import udp_codec
    from transport.links import UdpLinkEnd

    t0 = run["t0_ns"]
    ep = _stamped_endpoint_class()(("127.0.0.1", ECU_PORT), ("127.0.0.1", WORLD_PORT))
    link = UdpLinkEnd(ep, sends=[udp_codec.EgoState.NAME], receives=[udp_codec.ObjectList.NAME],
                      sent={}, record=lambda *_: None)
    rows: list[list[int]] = []   # [sequence, sender time, kernel arrival (monotonic), read, seen]
    frame_ns = [0]
    off0 = realtime_offset_ns()
    link.on_message = lambda h, _m: rows.append([h.sequence, h.sender_time_ns, ep.last_kernel_ns - off0 - t0,
                                                 ep.last_recv_ns - t0, frame_ns[0]])
    rk = Ratekeeper(1e9 / FRAME_NS, t0)
    late: list[float] = []
    frames: list[int] = []
    if run["order"] == "ecu-first":  # as on its own core: nothing keeps it from its frame's read
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    try:
        while True:
            frame, _elapsed = rk.wait()
            late.append((time.monotonic_ns() - t0 - frame * FRAME_NS) / 1e6)
            frames.append(frame)
            frame_ns[0] = frame * FRAME_NS
            link.drain()                                   # the ECU's once-a-frame read
            link.end_of_frame(frame_ns[0])
            if (len(rows) >= run["count"] and frame >= run["last_frame"]) or frame >= run["cap_frame"]:
                break
    finally:
        ep.shutdown()
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return {"rows": rows, "capped": len(rows) < run["count"], "lateness_ms": late, "frames_run": frames,
            "frames_skipped": rk.frame + 1 - len(late),
            "clock_offset_drift_ns": realtime_offset_ns() - off0,
            "dropped": dict(link.errors), "foreign": ep.stats.foreign_dropped}


def _role_main(role: str) -> int:
    """A child of ``--inside``: says ``ready``, then runs one case per JSON line on stdin."""
    import transport.links  # noqa: F401  (the imports are the slow part on the guest: done before ready)
    run_one = _run_world if role == "world" else _run_ecu
    print("ready", flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        run = json.loads(line)
        try:
            out = {"ok": True, **run_one(run)}
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which stops
            out = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(out), flush=True)
    return 0


# ---------------------------------------------------------------------------- inside the guest

def _sh(cmd: list[str], what: str) -> str:
    p = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    if p.returncode != 0:
        raise MeasurementError(f"{what}: `{' '.join(cmd)}` exited {p.returncode}: "
                               f"{(p.stderr or p.stdout).strip()}")
    return p.stdout


def module_paths(version: str, root: Path = UML_MODULES) -> dict[str, Path]:
    """The netem, prio and u32 modules of the UML kernel ``version``; MeasurementError if one is missing."""
    out, missing = {}, []
    for name in NETEM_MODULES:
        hits = sorted((root / version).rglob(f"{name}.ko*")) if (root / version).is_dir() else []
        if hits:
            out[name] = hits[0]
        else:
            missing.append(name)
    if missing:
        raise MeasurementError(f"no {', '.join(missing)} module for kernel {version} under {root / version} "
                               "(Debian package user-mode-linux has them)")
    return out


def _tc() -> str:
    tc = shutil.which("tc") or next((p for p in ("/usr/sbin/tc", "/sbin/tc") if os.access(p, os.X_OK)), None)
    if not tc:
        raise MeasurementError("tc not found (Debian package iproute2)")
    return tc


def _load_netem(tc: str) -> str:
    """insmod the qdisc modules (unless loaded) and prove netem works on lo; returns tc's version."""
    version = os.uname().release
    insmod = shutil.which("insmod") or "/usr/sbin/insmod"
    for name, path in module_paths(version).items():
        if not Path(f"/sys/module/{name}").exists():
            _sh([insmod, str(path)], f"loading {name}")
    _netem_off(tc)
    try:
        _sh([tc, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", "1ms", "distribution", "normal"],
            "netem on lo (with the normal distribution table)")
    finally:
        _netem_off(tc)
    return _sh([tc, "-V"], "tc -V").strip()


def _netem_off(tc: str) -> None:
    subprocess.run([tc, "qdisc", "del", "dev", "lo", "root"], capture_output=True, stdin=subprocess.DEVNULL)


def netem_commands(delay_s: float, jitter_s: float | None) -> list[list[str]]:
    """The tc commands (without ``tc``) that put netem on lo for the ECU's port alone."""
    netem = ["delay", f"{delay_s * 1e3:g}ms"]
    if jitter_s is not None:
        netem += [f"{jitter_s * 1e3:g}ms", "distribution", "normal"]
    return [["qdisc", "add", "dev", "lo", "root", "handle", "1:", "prio"],
            ["qdisc", "add", "dev", "lo", "parent", "1:3", "handle", "30:", "netem", *netem],
            ["filter", "add", "dev", "lo", "parent", "1:", "protocol", "ip", "prio", "1", "u32",
             "match", "ip", "protocol", "17", "0xff", "match", "ip", "dport", str(ECU_PORT), "0xffff",
             "flowid", "1:3"]]


def _tc_batch(tc: str, cmds: list[list[str]], *opts: str) -> subprocess.CompletedProcess:
    """One tc process for several commands (starting a process is slow on the guest)."""
    return subprocess.run([tc, *opts, "-batch", "-"], input="\n".join(" ".join(c) for c in cmds) + "\n",
                          capture_output=True, text=True)


def _netem_on(tc: str, cmds: list[list[str]]) -> None:
    p = _tc_batch(tc, cmds)
    if p.returncode != 0:
        raise MeasurementError(f"setting up netem: tc -batch exited {p.returncode}: {(p.stderr or p.stdout).strip()} "
                               f"(commands: {'; '.join(' '.join(c) for c in cmds)})")


def _netem_stats_and_off(tc: str) -> str:
    p = _tc_batch(tc, [["qdisc", "show", "dev", "lo"], ["qdisc", "del", "dev", "lo", "root"]], "-s", "-force")
    return p.stdout.strip()


class _Child:
    def __init__(self, role: str) -> None:
        self.role = role
        self.p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--role", role], cwd=REPO,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def line(self) -> dict | str:
        text = self.p.stdout.readline()
        if not text:
            raise MeasurementError(f"the {self.role} process stopped (exit {self.p.wait()})")
        text = text.strip()
        return text if text == "ready" else json.loads(text)

    def send(self, run: dict) -> None:
        self.p.stdin.write(json.dumps(run) + "\n")
        self.p.stdin.flush()

    def close(self) -> None:
        if self.p.stdin:
            self.p.stdin.close()
        try:
            self.p.wait(20)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


def inside(count: int, out: Path | None, orders: tuple[str, ...] = ORDERS, block: int = DEFAULT_BLOCK) -> int:
    try:
        tc = _tc()
        tc_version = _load_netem(tc)
    except MeasurementError as exc:
        print(f"netem_vs_impairment: cannot measure here: {exc}", file=sys.stderr)
        return 2
    meta = {"kernel": os.uname().release, "tc": tc_version, "count": count, "block": block, "seed": SEED,
            "frame_ms": FRAME_NS / 1e6, "world_port": WORLD_PORT, "ecu_port": ECU_PORT,
            "cpus": os.cpu_count(), "clock": str(time.get_clock_info("monotonic")), "remeasured": []}
    print(f"inside: kernel {meta['kernel']}, {meta['cpus']} CPU, {tc_version}; netem, prio and u32 loaded; "
          f"{count} object lists per case, path and read order, in blocks of {block}, the paths alternating",
          flush=True)
    t_start = time.monotonic()
    world, ecu = _Child("world"), _Child("ecu")
    runs = []
    try:
        for child in (world, ecu):
            if child.line() != "ready":
                raise MeasurementError(f"the {child.role} process did not say ready")
        sizes = [min(block, count - i) for i in range(0, count, block)]
        plan = [(o, c, b, n, p) for o in orders for c in CASES for b, n in enumerate(sizes) for p in PATHS]
        for order, (name, delay_s, jitter_s), blk, n_lists, path in plan:
            cmds = netem_commands(delay_s, jitter_s) if path == "netem" else []
            if cmds:
                _netem_on(tc, cmds)
            tail = delay_s + 6 * (jitter_s or 0.0) + TAIL_S
            last_frame = SENSOR_FRAMES * (n_lists - 1) + math.ceil(tail * 1e9 / FRAME_NS)
            for attempt in range(STARVED_RETRIES + 1):
                t0 = time.monotonic_ns() + START_MARGIN_NS
                run = {"order": order, "case": name, "block": blk, "seed": SEED + 100 * ORDERS.index(order) + blk,
                       "path": path, "delay_s": delay_s,
                       "jitter_s": jitter_s, "count": n_lists, "t0_ns": t0, "last_frame": last_frame,
                       "cap_frame": last_frame + CAP_FRAMES}
                t_case = time.monotonic()
                ecu.send(run)
                world.send(run)
                got = {"world": world.line(), "ecu": ecu.line()}
                for role, r in got.items():
                    if not r.get("ok"):
                        raise MeasurementError(f"{order}/{name}/{path}: the {role} process failed: {r.get('error')}")
                starved = [role for role, r in got.items() if r.get("capped")]
                if not starved or attempt == STARVED_RETRIES:
                    break
                # the guest (one host process) was starved past the case's cap: a measurement of the
                # host's load, not of either path; that block is measured again and the report says so
                meta["remeasured"].append({"order": order, "case": name, "block": blk, "path": path,
                                           "starved": starved, "wall_s": round(time.monotonic() - t_case, 2)})
                print(f"inside: {order:9s} {name:8s} block {blk + 1}/{len(sizes)} {path:5s} the guest was starved "
                      f"({', '.join(starved)} stopped at the cap, {time.monotonic() - t_case:.1f} s): measured again",
                      flush=True)
                if cmds:   # the qdisc's counters start afresh with the block
                    _netem_stats_and_off(tc)
                    _netem_on(tc, cmds)
            qdisc = _netem_stats_and_off(tc) if cmds else ""
            runs.append({**run, "netem": ["tc " + " ".join(c) for c in cmds], "qdisc_stats": qdisc,
                         "world": got["world"], "ecu": got["ecu"]})
            print(f"inside: {order:9s} {name:8s} block {blk + 1}/{len(sizes)} {path:5s} "
                  f"{len(got['ecu']['rows'])}/{n_lists} received, "
                  f"{time.monotonic() - t_case:.1f} s", flush=True)
    except MeasurementError as exc:
        print(f"netem_vs_impairment: {exc}", file=sys.stderr)
        return 2
    finally:
        world.close()
        ecu.close()
        _netem_off(tc)
    meta["wall_s"] = time.monotonic() - t_start
    result = {"meta": meta, "runs": runs}
    if out is not None:
        out.write_text(json.dumps(result))
    else:
        print(format_report(analyse(result)))
    return 0


# ---------------------------------------------------------------------------- analysis

def _describe(x_ms) -> dict:
    import numpy as np
    x = np.asarray(x_ms, dtype=float)
    if x.size == 0:
        return {"n": 0}
    from scipy.stats import trim_mean
    d = {"n": int(x.size), "mean": float(x.mean()), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
         "trimmed_mean": float(trim_mean(x, TRIM))}
    for key, q in QUANTILES:
        d[key] = float(np.percentile(x, q))
    d["min"], d["max"] = float(x.min()), float(x.max())
    return d


def samples(runs: list[dict]) -> dict:
    """Per datagram of one run, in ms: ``arrival`` (a) and ``seen`` (b) as in the module docstring;
    ``read``, the drain's recv - sender time; ``wire``, arrival - the moment the world handed it to
    sendto (netem's own delay on the netem path, the loopback's on the other); ``release``, the
    world's frame that put it on the wire - sender time (the rig's release frame); ``send_latency``,
    that frame's deadline to the sendto (the world's wake-up and work); ``arrival_less_send_latency``,
    (a) without it; whether the ECU read it in the release frame, and at its first frame after it."""
    import numpy as np
    parts = []
    for run in runs:
        rows = np.asarray(run["ecu"]["rows"], dtype=np.int64).reshape(-1, 5)
        wire = {int(seq): (w, f) for seq, w, f in run["world"]["wire"]}
        w = np.asarray([wire.get(int(seq), (-1, -1))[0] for seq in rows[:, 0]], dtype=np.int64)
        f = np.asarray([wire.get(int(seq), (-1, -1))[1] for seq in rows[:, 0]], dtype=np.int64)
        ok = w >= 0
        ecu_frames = np.asarray(run["ecu"]["frames_run"], dtype=np.int64) * FRAME_NS
        nxt = np.searchsorted(ecu_frames, f[ok], side="right")   # the ECU's first frame after the release
        next_read = np.where(nxt < len(ecu_frames), ecu_frames[np.minimum(nxt, len(ecu_frames) - 1)], -1)
        parts.append({
            "arrival": (rows[:, 2] - rows[:, 1]) / 1e6, "read": (rows[:, 3] - rows[:, 1]) / 1e6,
            "seen": (rows[:, 4] - rows[:, 1]) / 1e6, "wire": (rows[ok, 2] - w[ok]) / 1e6,
            "release": (f[ok] - rows[ok, 1]) / 1e6,               # the world frame that sent it
            "send_latency": (w[ok] - f[ok]) / 1e6,                # that frame's deadline to the sendto
            "arrival_less_send_latency": (rows[ok, 2] - w[ok] + f[ok] - rows[ok, 1]) / 1e6,
            "seen_in_release_frame": rows[ok, 4] == f[ok],
            "seen_at_next_ecu_frame": rows[ok, 4] == next_read,
            "lost": [len(run["world"]["sends"]) - len(set(rows[:, 0].tolist()))]})
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["sent"] = sum(len(run["world"]["sends"]) for run in runs)
    out["lost"] = int(out["lost"].sum())
    return out


def _draws_ns(delay_s: float, jitter_s: float | None, seed: int, n: int) -> dict[int, int]:
    """The delays a rig impairment of this spec and seed on ``world-ecu`` draws for its first ``n``
    messages (every one submitted at 0 and released at its draw), by message number, in ns."""
    from transport.impairment import ImpairmentSpec, LinkImpairment
    spec = ImpairmentSpec(delay_s=delay_s, jitter="none" if jitter_s is None else f"normal:{jitter_s!r}")
    imp = LinkImpairment(spec, seed, "world-ecu")
    for i in range(n):
        imp.submit_ns(i, 0)
    out = {}
    while (t := imp.next_release_ns()) is not None:
        for i in imp.due_ns(t):
            out[i] = t
    return out


def rig_draws_ns(run: dict) -> dict[int, int]:
    """The delay the rig's impairment drew for each list of a rig run, by sequence number (the same
    spec, seed and link as the world's)."""
    return _draws_ns(run["delay_s"], run["jitter_s"], run["seed"], len(run["world"]["sends"]))


def frame_ceil(x_ms):
    """A delay put up to the next frame, as the rig's pump releases it (the first frame at or after it)."""
    import numpy as np
    f = FRAME_NS / 1e6
    return np.ceil(np.round(np.asarray(x_ms, dtype=float) / f, 9)) * f


def ks_critical(n: int, m: int, alpha: float = KS_ALPHA) -> float:
    """The two-sample KS statistic above which "same distribution" is rejected at ``alpha`` (asymptotic)."""
    return math.sqrt(-0.5 * math.log(alpha / 2)) * math.sqrt((n + m) / (n * m))


def _ks(x, y) -> dict:
    from scipy.stats import ks_2samp
    r = ks_2samp(x, y)
    return {"statistic": float(r.statistic), "pvalue": float(r.pvalue),
            "critical": ks_critical(len(x), len(y))}


def analyse(result: dict) -> dict:
    """Statistics per read order, case and path, the KS statistics, and the checks (:func:`checks`)."""
    import numpy as np
    by: dict[tuple, list[dict]] = {}
    for r in result["runs"]:
        by.setdefault((r.get("order", ORDERS[0]), r["case"], r["path"]), []).append(r)
    out = []
    for order in ORDERS:
        for name, delay_s, jitter_s in CASES:
            if (order, name, "rig") not in by or (order, name, "netem") not in by:
                continue
            s = {p: samples(by[(order, name, p)]) for p in PATHS}
            c = {"order": order, "case": name, "delay_ms": delay_s * 1e3,
                 "jitter_ms": None if jitter_s is None else jitter_s * 1e3, "paths": {}}
            for p in PATHS:
                runs = by[(order, name, p)]
                c["paths"][p] = {
                    "sent": s[p]["sent"], "lost": s[p]["lost"],
                    "arrival": _describe(s[p]["arrival"]), "seen": _describe(s[p]["seen"]),
                    "read": _describe(s[p]["read"]), "wire": _describe(s[p]["wire"]),
                    "release": _describe(s[p]["release"]),
                    "world_late": _describe([x for r in runs for x in r["world"]["lateness_ms"]]),
                    "ecu_late": _describe([x for r in runs for x in r["ecu"]["lateness_ms"]]),
                    "frames_skipped": {"world": sum(r["world"]["frames_skipped"] for r in runs),
                                       "ecu": sum(r["ecu"]["frames_skipped"] for r in runs)},
                    "clock_offset_drift_ns": max(abs(r["ecu"]["clock_offset_drift_ns"]) for r in runs),
                    "netem": runs[0]["netem"], "qdisc_stats": [r["qdisc_stats"] for r in runs],
                    "impairment": [r["world"]["impairment"] for r in runs]}
            for what in ("arrival", "seen"):
                c[f"ks_{what}"] = _ks(s["netem"][what], s["rig"][what])
            if jitter_s is not None:
                # the rig's release frame against netem's own delay (less the loopback's) put up to the frame
                netem_grid = frame_ceil(s["netem"]["wire"] - c["paths"]["rig"]["wire"]["median"])
                c["netem_delay_on_grid"] = _describe(netem_grid)
                c["ks_release_vs_netem_on_grid"] = _ks(netem_grid, s["rig"]["release"])
            if jitter_s is not None:
                # the rig's own draws (rebuilt from its seed) against netem's delays; and whether the
                # rig released each list at the first frame at or after its draw
                draws, at_ceil = [], []
                for run in by[(order, name, "rig")]:
                    d = rig_draws_ns(run)
                    sent_at = {seq: t for seq, t, _actual in run["world"]["sends"]}
                    released = {int(seq): f for seq, _w, f in run["world"]["wire"]}
                    ran = np.asarray(run["world"]["frames_run"], dtype=np.int64) * FRAME_NS
                    for k in sorted(d):
                        draws.append(d[k] / 1e6)
                        if k in released:   # the first frame the world ran at or after submit + draw
                            i = int(np.searchsorted(ran, sent_at[k] + d[k], side="left"))
                            at_ceil.append(i < len(ran) and released[k] == ran[i])
                netem_delay = s["netem"]["wire"] - c["paths"]["rig"]["wire"]["median"]
                c["rig_draws"] = _describe(draws)
                c["ks_rig_draws_vs_netem_delay"] = _ks(netem_delay, np.asarray(draws))
                # the rig's delay distribution itself, from many draws of its impairment: netem's
                # location (median) against it, and its shape with the medians put together
                ref = np.asarray(list(_draws_ns(delay_s, jitter_s, SEED + 10_000, REFERENCE_DRAWS).values())) / 1e6
                c["rig_reference"] = _describe(ref)
                c["ks_shape_netem_vs_rig"] = _ks(netem_delay - np.median(netem_delay), ref - np.median(ref))
                c["rig_released_at_first_frame_after_draw"] = float(np.mean(at_ceil)) if at_ceil else 0.0
            for p in PATHS:
                c["paths"][p]["send_latency"] = _describe(s[p]["send_latency"])
                c["paths"][p]["arrival_less_send_latency"] = _describe(s[p]["arrival_less_send_latency"])
            c["rig_seen_in_release_frame"] = float(np.mean(s["rig"]["seen_in_release_frame"]))
            c["rig_seen_at_next_ecu_frame"] = float(np.mean(s["rig"]["seen_at_next_ecu_frame"]))
            out.append(c)
    an = {"meta": result["meta"], "cases": out}
    an["checks"] = checks(an)
    return an


def checks(an: dict) -> list[dict]:
    """Every stated tolerance with its measured value (module docstring, docs/impairment.md)."""
    out = []

    def add(c, name, value, limit, lo=None):
        ok = value <= limit and (lo is None or value >= lo)
        out.append({"check": f"{c['order']} {c['case']}: {name}", "value": round(float(value), 4),
                    "limit": limit if lo is None else [lo, limit], "ok": bool(ok)})

    for c in an["cases"]:
        rig, net = c["paths"]["rig"], c["paths"]["netem"]
        d, j = c["delay_ms"], c["jitter_ms"]
        for p in PATHS:
            add(c, f"{p}: datagrams sent and not received", c["paths"][p]["lost"], 0)
        # netem did what it was told: its own delay (arrival - sendto, less the loopback's) is D
        if j is None:
            add(c, "netem: |median time on the wire - loopback - D| ms",
                abs(net["wire"]["median"] - rig["wire"]["median"] - d), NETEM_MEDIAN_TOL_MS)
        else:   # location: against the rig's own draws (their median is D), within netem's timer + 3 SE
            se = 1.2533 * j / math.sqrt(net["wire"]["n"])          # standard error of a normal's median
            add(c, "netem's own delay vs the rig's draws: |median - median| ms",
                abs(net["wire"]["median"] - rig["wire"]["median"] - c["rig_reference"]["median"]),
                round(NETEM_JITTER_MEDIAN_TOL_MS + 3 * se, 3))
            ks = c["ks_shape_netem_vs_rig"]
            add(c, "netem's own delay vs the rig's draws, medians put together: KS", ks["statistic"],
                round(ks["critical"], 4))
            # the p10-p90 spread of a normal is 2.563 sigma; its relative standard error 0.943 / sqrt(n)
            tol = round(NETEM_SPREAD_TOL + 3 * 0.943 / math.sqrt(net["wire"]["n"]), 3)
            add(c, "netem: (p90 - p10 on the wire) / (2.563 sigma)",
                (net["wire"]["p90"] - net["wire"]["p10"]) / (2.5631 * j), 1 + tol, 1 - tol)
        # (a) the arrival: the same for a fixed delay; with jitter, the rig's is netem's put up to the frame
        if j is None:   # less the world's own send latency, which the host's load moves from block to block
            add(c, "(a) arrival less the world's send latency: |median netem - median rig| ms",
                abs(net["arrival_less_send_latency"]["median"] - rig["arrival_less_send_latency"]["median"]),
                ARRIVAL_MEDIAN_TOL_MS)
        if j is not None:   # the rig releases its draw at the first frame at or after it
            add(c, "rig: share released at the first frame at or after its draw",
                c["rig_released_at_first_frame_after_draw"], 1.0, RIG_AT_CEIL_MIN)
        # (b) what the ECU sees: within one frame, beyond the sampling error of the two means (of a
        # delay with the jitter's sigma and a frame's quantisation, at most 5 ms). The means are
        # trimmed by TRIM at each end: a stall of the guest (the host is busy) delays a few datagrams
        # by up to hundreds of ms on either path, and is no property of either
        se = math.sqrt(((j or 0.0) ** 2 + 25.0) * (1 / net["seen"]["n"] + 1 / rig["seen"]["n"]))
        add(c, "(b) ECU sees |trimmed mean netem - rig| ms",
            abs(net["seen"]["trimmed_mean"] - rig["seen"]["trimmed_mean"]), round(SEEN_TOL_MS + 3 * se, 3))
        if j is None:   # a fixed delay: in the lab's order the same frame, else within one
            add(c, "(b) ECU sees |median netem - median rig| ms", abs(net["seen"]["median"] - rig["seen"]["median"]),
                0.0 if c["order"] == "ecu-first" else SEEN_TOL_MS)
        if c["order"] == "ecu-first":
            add(c, "(b) rig: share read at the ECU's first frame after its release frame",
                c["rig_seen_at_next_ecu_frame"], 1.0, RIG_NEXT_FRAME_MIN)
    return out


def _f(x) -> str:
    return f"{x:6.2f}"


def _row(c, label, what, p, d, ks="") -> str:
    return (f"| {c['order']} | {c['case']} | {label} | {p} | {d['n']} | {_f(d['mean'])} | {_f(d['trimmed_mean'])} | "
            f"{_f(d['p10'])} | "
            f"{_f(d['median'])} | {_f(d['p90'])} | {_f(d['p99'])} | {ks} |")


def format_report(an: dict) -> str:
    m = an["meta"]
    lines = [f"netem vs the rig's impairment: world -> ECU ObjectList at 20 Hz, 10 ms frames; UML kernel "
             f"{m['kernel']}, {m['cpus']} CPU, {m['count']} lists per case, path and order, "
             f"{m['wall_s']:.0f} s inside the guest"
             + (f"; {len(m['remeasured'])} block(s) measured again after the guest was starved past the cap ("
                + ", ".join(f"{r['order']} {r['case']} {r['path']}" for r in m["remeasured"]) + ")"
                if m.get("remeasured") else ""), "",
             "| order | case | delay | path | n | mean | trimmed mean | p10 | median | p90 | p99 "
             "| KS netem/rig (1% crit.) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in an["cases"]:
        for what, label in (("arrival", "(a) arrival"), ("seen", "(b) ECU sees")):
            ks = c[f"ks_{what}"]
            lines.append(_row(c, label, what, "rig", c["paths"]["rig"][what]))
            lines.append(_row(c, label, what, "netem", c["paths"]["netem"][what],
                              f"{ks['statistic']:.3f} ({ks['critical']:.3f})"))
        if "rig_draws" in c:
            ks = c["ks_rig_draws_vs_netem_delay"]
            lines.append(_row(c, "drawn delay", "", "rig", c["rig_draws"]))
            lines.append(_row(c, "own delay (on the wire)", "", "netem", c["paths"]["netem"]["wire"],
                              f"{ks['statistic']:.3f} ({ks['critical']:.3f})"))
        if "rig_reference" in c:
            ks = c["ks_shape_netem_vs_rig"]
            lines.append(_row(c, f"drawn, {REFERENCE_DRAWS} more", "", "rig", c["rig_reference"],
                              f"shape {ks['statistic']:.3f} ({ks['critical']:.3f})"))
        if "netem_delay_on_grid" in c:
            ks = c["ks_release_vs_netem_on_grid"]
            lines.append(_row(c, "release frame", "release", "rig", c["paths"]["rig"]["release"]))
            lines.append(_row(c, "netem's delay up to the frame", "", "netem", c["netem_delay_on_grid"],
                              f"{ks['statistic']:.3f} ({ks['critical']:.3f})"))
    lines += ["", "ms after the sender time (the world's frame time). (a): the kernel's receive timestamp at the "
              "ECU's socket; (b): the ECU frame whose drain read it; drawn delay: what the rig's impairment drew "
              "(D + J, rebuilt from its seed); own delay: netem's, arrival - sendto; release frame: the world frame "
              "that put it on the wire; netem's delay up to the frame: netem's own delay (less the loopback's) put "
              "up to the next 10 ms frame. KS: two-sample Kolmogorov-Smirnov statistic (scipy.stats.ks_2samp), in "
              f"brackets the value above which 'same distribution' is rejected at {KS_ALPHA:g}.", "",
              "| order | case | path | sent / lost | on the wire median / p99 / max | world late median / p99 "
              "| ECU late median / p99 | world send latency median / p99 | frames skipped world / ECU "
              "| rig read in its release frame / the ECU's next |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for c in an["cases"]:
        for p in PATHS:
            d = c["paths"][p]
            w, e, t = d["world_late"], d["ecu_late"], d["wire"]
            lines.append(f"| {c['order']} | {c['case']} | {p} | {d['sent']} / {d['lost']} | {t['median']:.3f} / "
                         f"{t['p99']:.3f} / {t['max']:.3f} | {w['median']:.2f} / {w['p99']:.2f} | "
                         f"{e['median']:.2f} / {e['p99']:.2f} | {d['send_latency']['median']:.2f} / "
                         f"{d['send_latency']['p99']:.2f} | {d['frames_skipped']['world']} / "
                         f"{d['frames_skipped']['ecu']} | " + (
                             f"{100 * c['rig_seen_in_release_frame']:.0f} % / "
                             f"{100 * c['rig_seen_at_next_ecu_frame']:.0f} % |" if p == "rig" else " |"))
    lines.append("")
    for c in an["cases"]:
        if "rig_released_at_first_frame_after_draw" in c:
            lines.append(f"{c['order']} {c['case']}: the rig released "
                         f"{100 * c['rig_released_at_first_frame_after_draw']:.1f} % of the lists at the first "
                         f"frame at or after their drawn delay")
    bad = [k for k in an["checks"] if not k["ok"]]
    lines += ["", f"tolerance checks: {len(an['checks']) - len(bad)} of {len(an['checks'])} hold"]
    lines += [f"  FAILS: {k['check']} = {k['value']}, limit {k['limit']}" for k in bad]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- on the host

def host(count: int, timeout_s: float, json_out: Path | None, raw_out: Path | None,
         orders: tuple[str, ...] = ORDERS, block: int = DEFAULT_BLOCK) -> int:
    from rig.runner import rig_command
    from rig.vcan_vm import VcanVmError, find_uml
    try:
        setup = find_uml()
        module_paths(setup.version)
        _tc()
    except (VcanVmError, MeasurementError) as exc:
        print(f"netem_vs_impairment: cannot measure here: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="netem-vs-impairment-", dir="/tmp") as tmp:
        raw = Path(tmp) / "raw.json"
        cmd = [*rig_command(), "vcan-run", "--timeout", f"{timeout_s:g}", "--", sys.executable,
               str(Path(__file__).resolve()), "--inside", "--count", str(count), "--orders", ",".join(orders),
               "--block", str(block), "--out", str(raw)]
        rc = subprocess.run(cmd, cwd=REPO, stdin=subprocess.DEVNULL).returncode
        if rc != 0 or not raw.exists():
            print(f"netem_vs_impairment: rig vcan-run exited {rc}" + ("" if raw.exists() else ", no samples"),
                  file=sys.stderr)
            return 2
        result = json.loads(raw.read_text())
        if raw_out is not None:
            raw_out.write_text(json.dumps(result))
    an = analyse(result)
    print(format_report(an))
    if json_out is not None:
        json_out.write_text(json.dumps(an, indent=1))
    return 0 if all(k["ok"] for k in an["checks"]) else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inside", action="store_true", help="measure (inside rig vcan-run, as root)")
    ap.add_argument("--role", choices=("world", "ecu"), help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=400, help="object lists per case and path (default 400)")
    ap.add_argument("--orders", default=",".join(ORDERS),
                    help=f"which read orders to measure, comma-separated (default {','.join(ORDERS)})")
    ap.add_argument("--block", type=int, default=DEFAULT_BLOCK,
                    help=f"lists per block, the paths alternating block by block (default {DEFAULT_BLOCK})")
    ap.add_argument("--out", type=Path, default=None, help="--inside: write the raw samples here (JSON)")
    ap.add_argument("--json", type=Path, default=None, help="host: write the statistics and checks here")
    ap.add_argument("--raw", type=Path, default=None, help="host: keep the raw samples here")
    ap.add_argument("--timeout", type=float, default=None, help="host: rig vcan-run --timeout (default: from --count)")
    args = ap.parse_args(argv)
    if args.count < 20 or args.block < 10:
        ap.error("--count must be at least 20 and --block at least 10")
    orders = tuple(o.strip() for o in args.orders.split(",") if o.strip())
    if not orders or set(orders) - set(ORDERS):
        ap.error(f"--orders: pick from {', '.join(ORDERS)}")
    if args.role:
        return _role_main(args.role)
    if args.inside:
        return inside(args.count, args.out, orders, args.block)
    # twice the sending time of every run, and two minutes for boot, imports and tc
    runs_s = len(orders) * len(CASES) * len(PATHS) * args.count * SENSOR_FRAMES * FRAME_NS / 1e9
    timeout = args.timeout or 120 + 2 * runs_s
    return host(args.count, timeout, args.json, args.raw, orders, args.block)


if __name__ == "__main__":
    sys.exit(main())
