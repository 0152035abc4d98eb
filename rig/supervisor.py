"""``rig up``: start the processes, check health, drive the clock, stop everything, give a verdict.

Exit codes: 0 the scenario passed, 1 it failed (collision, or a VRU closer than the pass distance,
or the ego did not finish), 2 the rig itself failed (a process died or hung, a link broke, bad
configuration). Every run leaves ``config.json``, ``run.mcap``, ``can.log``, ``summary.json`` and
one log per process in its folder.
"""
from __future__ import annotations

import dataclasses
import json
import math
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import traceback
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from runtime.bytecode_cache import child_env
from runtime.child_process import die_with_parent
from runtime.clock import process_start_monotonic
from runtime.fork_start import ForkedProcess, StartGate, fork_refusal, preload
from runtime.free_ports import free_port
from runtime.lockstep_barrier import RESEND_S, UdpBarrierServer, ZenohBarrierServer
from runtime.output_dir import check_output_dir, make_output_dir
from runtime.realtime_priority import DEFAULT_PRIORITY as DEFAULT_RT_PRIORITY
from rig.deployment import Deployment, load_deployment
from rig.process_table import CAN_BUS_MODULE, processes_for
from rig.summary import build_summary, format_summary, safety_words
from rig.vve import VveOptions, prepare_vve
from runtime.control_plane import ControlPlane, key_source, open_session, write_credentials
from runtime.errors import RigError, RigInitializationError, RigOperationError, RigTimeoutError
from runtime.run_config import CanConfig, RunConfig
from runtime.scenario import SENSOR_KINDS, Scenario, load_scenario
from transport.message_table import message_consumers
from transport.udp_link import is_loopback

log = logging.getLogger("rig")

EXIT_PASS, EXIT_FAIL, EXIT_ERROR = 0, 1, 2
HEALTH_TIMEOUT_S = 90.0
ACK_TIMEOUT_S = 15.0        # the first ticks (lazy imports, solver set-up) may be slow
HANG_TIMEOUT_S = 0.4        # after that, a process that does not answer for this long hangs
# ... unless its main thread is running and using CPU (busy on a loaded machine, not stopped or
# stuck waiting): such a process gets more time, up to this long without an answer
BUSY_LIMIT_S = 5.0
# A silent process that sleeps (state S) waits on something: on a loaded machine, often a peer
# that is itself starved (a Zenoh publish that blocks while the subscriber cannot keep up, a TCP
# send); a deadlock looks the same, so it gets this long, not BUSY_LIMIT_S.
WAITING_LIMIT_S = 2.0
REPORT_TIMEOUT_S = 10.0
STOP_GRACE_S = 3.0
DT_S = 0.01
PROGRESS_TTY_S = 0.1     # terminal: redraw the progress line at most this often (wall time)
PROGRESS_PIPE_S = 5.0    # pipe or file: one progress line per this much simulated time


@dataclass
class UpOptions:
    scenario: str
    out: Path | None = None
    replace: bool = False                               # --replace: an earlier run in ``out`` is removed first
    realtime: bool = False
    safety: bool = True
    can_interface: str = "auto"
    can_channel: str = "vcan0"
    can_host: str | None = None
    can_port: int | None = None
    seed: int | None = None
    progress: bool = True
    lateral: str | None = None                          # overrides the scenario's ecu.lateral
    occlusion: bool | None = None                       # overrides the scenario's [sensor] occlusion
    sensor: str | None = None                           # overrides the scenario's [sensor] kind (ideal, lidar)
    impairment: dict = field(default_factory=dict)      # link -> ImpairmentSpec.to_dict()
    rate_scale: int = 1                                 # every periodic message sent this many times per cycle
    rt_priority: int = DEFAULT_RT_PRIORITY              # real time: SCHED_FIFO priority of the loops with deadlines; 0 off
    vve: VveOptions | None = None                     # VVE mode: a recorded GNSS trace plays the car
    deployment: Path | None = None                      # --deployment FILE: processes on the lab's hosts
    allow_network: bool = False                         # --allow-network: a deployment may leave loopback
    lockstep_barrier: str = "udp"                       # udp (loopback datagrams) or zenoh; off loopback: zenoh
    options: dict = field(default_factory=dict)


def _stat_fields(path: str) -> list[str]:
    """The fields of a /proc stat file after the command name (state first)."""
    return Path(path).read_text().rsplit(")", 1)[1].split()


def _cpu_ticks(path: str) -> int:
    """User + system CPU time in clock ticks from a /proc stat file (a process's: all its threads)."""
    f = _stat_fields(path)
    return int(f[11]) + int(f[12])


def new_run_dir(scenario: str, out: Path | None, replace: bool = False) -> Path:
    """The run's folder: ``out`` (new or empty, or an earlier run with ``replace``), else a new one
    under ``runs/``. Never an earlier run's or a user's files mixed with the new ones."""
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{stamp}-{scenario}-{uuid.uuid4().hex[:6]}"
    make_output_dir(out, "run", replace)
    (out / "logs").mkdir(exist_ok=True)
    return out


def _check_lateral_option(name: str) -> None:
    from ecu.controllers import known_controllers
    if name not in known_controllers("lateral"):
        raise ValueError(f"--lateral: unknown lateral controller {name!r}; known: "
                         f"{', '.join(known_controllers('lateral'))}")


class Supervisor:
    def __init__(self, opts: UpOptions) -> None:
        self.opts = opts
        self.started_mono = process_start_monotonic()   # `rig up` itself, interpreter included
        self.first_tick_mono: float | None = None        # lockstep tick 0 sent; real time: frame 0's instant
        self.run_cpu_s: dict[str, float] = {}            # CPU time each process spent in the run phase
        # Everything is checked before the run folder is made: a run that cannot start leaves nothing.
        self.scenario: Scenario = load_scenario(opts.scenario)
        if opts.lateral:
            _check_lateral_option(opts.lateral)
            self.scenario = dataclasses.replace(
                self.scenario, ecu=dataclasses.replace(self.scenario.ecu, lateral=opts.lateral))
        if opts.occlusion is not None:
            self.scenario = dataclasses.replace(
                self.scenario, sensor=dataclasses.replace(self.scenario.sensor, occlusion=opts.occlusion))
        if opts.sensor is not None:
            if opts.sensor not in SENSOR_KINDS:
                raise ValueError(f"--sensor: expected one of {', '.join(SENSOR_KINDS)}, got {opts.sensor!r}")
            self.scenario = dataclasses.replace(
                self.scenario, sensor=dataclasses.replace(self.scenario.sensor, kind=opts.sensor))
        self._check_controllers()
        if opts.out is not None:
            check_output_dir(opts.out, "run", opts.replace)
        self.deployment = (load_deployment(opts.deployment, opts.allow_network) if opts.deployment
                           else Deployment())
        self.vve: dict | None = None
        if opts.vve is not None and opts.vve.live is not None and not opts.realtime:
            # a receiver on a car does not wait for lockstep's simulated clock
            self._say("VVE live: running in real time (lockstep cannot pace a live receiver)")
            self.opts = opts = dataclasses.replace(opts, realtime=True)
        if opts.vve is not None:
            self.scenario, self.vve = prepare_vve(self.scenario, opts.vve, say=self._say)
        self.run_dir = new_run_dir(self.scenario.name, opts.out, opts.replace)
        self.processes = processes_for(self.vve["mode"] if self.vve else None)
        self.lockstep_names = tuple(p.name for p in self.processes if p.lockstep)
        self.procs: dict[str, subprocess.Popen | ForkedProcess] = {}
        self.started_by: dict[str, str] = {}   # name -> "fork" or "exec" (runtime.fork_start)
        self._modules: dict[str, str] = {}
        self.fork_refused: str | None = None   # why the processes were exec'd instead, if they were
        self._gate: StartGate | None = None    # forked processes wait here until the router is open
        self.cp: ControlPlane | None = None
        self.reports: dict[str, dict] = {}
        self.health: dict[str, dict] = {}
        self.world_status: dict = {}
        self.gnss_status: dict = {}   # VVE live: the bridge's (the source ending ends the run)
        self.error: str | None = None
        self.frames_run = 0
        self.wall_s = 0.0
        self._interrupted = False
        self._tty = sys.stderr.isatty()
        self._last_progress = -math.inf        # wall time of the last redraw (terminal)
        self._last_progress_bucket = -1        # the last 5 s of simulated time printed (pipe)
        self._sent_total: dict[str, int] = {}
        self._consumers = message_consumers()
        self.dt_s = DT_S
        self.can_description: str | None = None
        self._heard: dict[str, float] = {}   # real time: when each process was last heard of
        self._failed: set[str] = set()
        self.barrier = None   # lockstep: the tick carrier (runtime.lockstep_barrier), made in _configure
        self._cpu_seen: dict[str, tuple[int, int]] = {}  # (main thread, whole process) CPU ticks
        self.busy_extensions = 0  # times a silent process was found busy and given more time
        self.error_detected_ns: int | None = None  # CLOCK_MONOTONIC when the rig error was noticed       # processes that died or hung; nothing more is awaited from them

    # --- set-up ------------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def _spawn(self, name: str, module: str, args: list[str]) -> subprocess.Popen | ForkedProcess:
        logf = open(self.run_dir / "logs" / f"{name}.log", "wb")
        env = child_env(dict(os.environ, PYTHONUNBUFFERED="1"))
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        launch = list(self.deployment.launch_of(name))   # e.g. ip netns exec HOST, or ssh HOST
        # _preload has refused already where any process is launched through a command
        refusal = self.fork_refused = self.fork_refused or fork_refusal()
        if refusal is None:
            inherited = [self.barrier.sock.fileno()] if isinstance(self.barrier, UdpBarrierServer) else []
            p = ForkedProcess(module, args, logf.fileno(), env, self._gate, close_fds=inherited, title=f"rig-{name}")
        else:
            p = subprocess.Popen([*launch, sys.executable, "-m", module, *args], stdout=logf, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                 preexec_fn=die_with_parent)
        logf.close()
        self.procs[name] = p
        self._modules[name] = module
        self.started_by[name] = "fork" if refusal is None else "exec"
        self._write_process_table()
        return p

    def _write_process_table(self) -> None:
        """RUN/processes.json: each process's PID and how it was started. A forked process's command
        line is the supervisor's, so the CAN bus server recognises the run's processes by this."""
        table = {"supervisor_pid": os.getpid(),
                 "processes": {n: {"pid": p.pid, "module": self._modules[n], "start": self.started_by[n]}
                               for n, p in self.procs.items()}}
        tmp = self.run_dir / "processes.json.tmp"
        tmp.write_text(json.dumps(table, indent=1))
        tmp.replace(self.run_dir / "processes.json")

    def _preload(self) -> None:
        """Import the processes' modules here, to fork them (runtime.fork_start), unless a process is
        launched through a command (ip netns exec, ssh) or forking is turned off."""
        launched = [n for n in (*(p.name for p in self.processes), "canbus") if self.deployment.launch_of(n)]
        self.fork_refused = (f"{launched[0]} is launched with {self.deployment.launch_of(launched[0])[0]}"
                             if launched else fork_refusal(preloading=True))
        if self.fork_refused is None:
            preload([p.module for p in self.processes] + [CAN_BUS_MODULE])

    def _can_config(self) -> CanConfig:
        from transport.can_bus import vcan_available
        o = self.opts
        if o.can_interface == "auto" and vcan_available(o.can_channel):
            return CanConfig("socketcan", o.can_channel, description=f"SocketCAN {o.can_channel}")
        if o.can_interface == "auto":
            ready = self.run_dir / "canbus.port"
            ready.unlink(missing_ok=True)
            host = self.deployment.supervisor.address   # every host reaches the bus server over IP
            # the server names its clients (the run's processes by their --config, the rest as
            # strangers) in RUN/canbus.json, which the summary reads
            self._spawn("canbus", CAN_BUS_MODULE, ["--host", host, "--port", "0", "--ready-file", str(ready),
                                                   "--report-file", str(self.run_dir / "canbus.json"),
                                                   "--run-dir", str(self.run_dir),
                                                   "--rt-priority", str(self._rt_priority()),
                                                   *(["--allow-non-loopback"] if not is_loopback(host) else [])])
            deadline = time.monotonic() + 20
            while not ready.exists() or not ready.read_text().strip():
                if self.procs["canbus"].poll() is not None or time.monotonic() > deadline:
                    raise RigInitializationError("the rig's virtual CAN bus did not start; see "
                                                 f"{self.run_dir / 'logs' / 'canbus.log'}")
                time.sleep(0.02)
            port = int(ready.read_text().strip())
            return CanConfig("socketcand", o.can_channel, host, port,
                             f"SocketCAN {o.can_channel} not found in this kernel; using the rig's "
                             f"{'loopback ' if is_loopback(host) else ''}virtual CAN bus (socketcand protocol "
                             f"on {host}:{port})")
        return CanConfig(o.can_interface, o.can_channel, o.can_host, o.can_port,
                         f"python-can interface {o.can_interface!r} channel {o.can_channel!r}")

    def _check_controllers(self) -> None:
        """Build each of the scenario's controllers once, so a bad name or parameter is a
        scenario error naming the key, not a process that dies at start."""
        from ecu.controllers import SLOTS, known_controllers, make_controller
        from runtime.errors import ScenarioError
        ecu = self.scenario.ecu
        for slot in SLOTS:
            name = getattr(ecu, slot)
            if name not in known_controllers(slot):
                raise ScenarioError(self.scenario.path, f"ecu.{slot}",
                                    f"unknown controller {name!r}; known: {known_controllers(slot)}")
            try:
                make_controller(slot, name, ecu.params.get(slot))
            except (ValueError, TypeError) as exc:
                raise ScenarioError(self.scenario.path, f"ecu.params.{slot}", str(exc)) from exc

    def _udp_ports(self) -> dict[str, list]:
        """The UDP sockets of the run, each bound on its process's host (loopback unless a deployment
        says otherwise): ECU and world, and in VVE mode the GNSS sender's one socket per destination
        (``gnss_<dest>``; the replayer's or bridge's, in closed loop the plant's) and each receiver's
        (``<dest>_gnss``)."""
        owners = {"ecu": "ecu", "world": "world"}
        if self.vve:
            sender = "plant" if self.vve["mode"] == "closed_loop" else "gnss"
            owners.update(gnss_ecu=sender, gnss_world=sender, ecu_gnss="ecu", world_gnss="world")
        return {n: [self.deployment.address_of(p), free_port(socket.SOCK_DGRAM)] for n, p in owners.items()}

    def _configure(self) -> RunConfig:
        from plant.fmu_build import ensure_fmu
        t0 = time.monotonic()
        fmu = ensure_fmu()
        if time.monotonic() - t0 > 1.0:
            self._say(f"built the vehicle FMU in {time.monotonic() - t0:.1f} s: {fmu}")
        if not self.opts.realtime:
            # ticks as loopback datagrams when every lockstep process is on this host; through the
            # (authenticated) control plane when a deployment puts any of them elsewhere
            local = not self.deployment.leaves_loopback
            if self.opts.lockstep_barrier == "udp" and local:
                self.barrier = UdpBarrierServer()
        can_cfg = self._can_config()
        self.can_description = can_cfg.description
        self._say(f"CAN: {can_cfg.description}")
        cfg = RunConfig(
            run_id=uuid.uuid4().hex[:12], run_dir=str(self.run_dir.resolve()),
            zenoh_endpoint=f"tcp/{self._zenoh_host()}:{free_port(host=self.deployment.supervisor.address)}",
            time_mode="realtime" if self.opts.realtime else "lockstep", dt_s=DT_S,
            seed=self.scenario.seed if self.opts.seed is None else self.opts.seed,
            safety=self.opts.safety, can=can_cfg,
            udp=self._udp_ports(), allow_network=self.deployment.leaves_loopback, wall_t0_ns=time.time_ns(),
            lockstep_barrier=f"udp:{self.barrier.address}" if isinstance(self.barrier, UdpBarrierServer) else "",
            lockstep_processes=() if self.opts.realtime else tuple(self.lockstep_names),
            # off loopback the control plane admits only sessions with this run's credentials
            zenoh_auth_file=str(write_credentials(self.run_dir / "zenoh.credentials"))
            if self.deployment.leaves_loopback else "",
            scenario=self.scenario.to_dict(), fmu_path=str(fmu),
            options={**self.opts.options, "impairment": self.opts.impairment,
                     "rate_scale": self.opts.rate_scale,
                     "rt_priority": self._rt_priority(), **({"vve": self.vve} if self.vve else {})})
        cfg.write(self.run_dir / "config.json")
        return cfg

    def _rt_priority(self) -> int:
        """The SCHED_FIFO priority the loops with deadlines ask for: real time only (lockstep has none)."""
        return self.opts.rt_priority if self.opts.realtime else 0

    def _zenoh_host(self) -> str:
        host = self.deployment.supervisor.address
        return f"[{host}]" if ":" in host else host

    def _main_thread(self, name: str) -> tuple[str, int, int] | None:
        """(state, user + system CPU ticks) of a process's main thread, and the CPU ticks of the
        whole process (all its threads: Zenoh's and the transports' too), from /proc."""
        try:
            pid = self.procs[name].pid
            f = _stat_fields(f"/proc/{pid}/task/{pid}/stat")
            return f[0], int(f[11]) + int(f[12]), _cpu_ticks(f"/proc/{pid}/stat")
        except (OSError, IndexError, KeyError, ValueError):
            return None

    def _cpu_s(self) -> dict[str, float]:
        """CPU time (user + system, all threads) of each process and of the supervisor, from /proc."""
        out, tck = {}, os.sysconf("SC_CLK_TCK")
        for name, p in [*self.procs.items(), ("supervisor", None)]:
            try:
                out[name] = _cpu_ticks(f"/proc/{'self' if p is None else p.pid}/stat") / tck
            except (OSError, IndexError, ValueError):
                pass
        return out

    def _busy(self, names, silent_since: float | dict[str, float]) -> set[str]:
        """Those of ``names`` whose main thread is running or waiting for a CPU (state R or D), or
        has used CPU since the last look and is not stopped, while they have been silent for less
        than ``BUSY_LIMIT_S``; or sleeps (state S), silent for less than ``WAITING_LIMIT_S``, or
        less than ``BUSY_LIMIT_S`` while its other threads use CPU (a main thread blocked in a
        Zenoh publish while Zenoh's own threads push the data out to a starved peer): slow (a
        loaded machine), not stopped or stuck waiting. A deadlocked process uses no CPU at all.
        ``silent_since``: when each went silent (a mapping), or one time for all of them."""
        busy = set()
        for n in names:
            since = silent_since[n] if isinstance(silent_since, dict) else silent_since
            silent_s = time.monotonic() - since  # each its own: another's long silence is not this one's
            if silent_s >= BUSY_LIMIT_S:
                continue
            now = self._main_thread(n)
            last = self._cpu_seen.get(n)
            if now is not None and (now[0] in "RD" or (now[0] not in "Tt" and last is not None
                                                        and (now[1] > last[0] or now[2] > last[1]))
                                    or (now[0] == "S" and silent_s < WAITING_LIMIT_S)):
                busy.add(n)
            if now is not None and last is None:
                # CPU is counted from the first look of this silence, not the previous look: the
                # counters tick every 10 ms, and a starved process may not earn a tick between two
                # looks 20 ms apart while it still makes progress over the silence
                self._cpu_seen[n] = (now[1], now[2])
        if busy:
            self.busy_extensions += 1
        return busy

    def _hang_reason(self, names) -> str:
        """What the OS says about processes that stopped answering (stopped by a signal, or busy)."""
        states = []
        for n in sorted(names):
            try:
                state = Path(f"/proc/{self.procs[n].pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, IndexError, KeyError):
                state = "?"
            states.append(f"{n} is {'stopped (SIGSTOP?)' if state in 'Tt' else 'hung (state ' + state + ')'}")
        return "; ".join(states)

    def _check_alive(self) -> None:
        for name, p in self.procs.items():
            rc = p.poll()
            if rc is not None:
                self._failed.add(name)
                tail = self._log_tail(name)
                raise RigOperationError(f"process {name} exited with code {rc} during the run"
                                        + (f"; its log ends:\n{tail}" if tail else ""))

    def _log_tail(self, name: str, lines: int = 8) -> str:
        try:
            text = (self.run_dir / "logs" / f"{name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + l for l in text[-lines:])

    def _drain_health(self) -> None:
        while True:
            try:
                key, payload = self._health_q.get_nowait()
            except queue.Empty:
                return
            msg = json.loads(payload)
            src = key_source(key)
            self.health[src] = msg
            if src in self._heard:
                self._heard[src] = time.monotonic()
            if msg.get("state") == "error":
                raise RigOperationError(f"process {src} reported an error: {msg.get('error', '?')}")
            if src == "world" and "status" in msg:
                self.world_status = msg["status"]
            if src == "gnss" and "status" in msg:
                self.gnss_status = msg["status"]

    def _wait_healthy(self, names: list[str]) -> None:
        deadline = time.monotonic() + HEALTH_TIMEOUT_S
        while True:
            self._drain_health()
            self._check_alive()
            waiting = [n for n in names if self.health.get(n, {}).get("state") != "ready"]
            if not waiting:
                return
            if time.monotonic() > deadline:
                raise RigTimeoutError(f"processes not healthy within {HEALTH_TIMEOUT_S:.0f} s: {waiting}")
            time.sleep(0.02)

    # --- running -----------------------------------------------------------------------------------
    def _progress(self, t_s: float, final: bool = False) -> None:
        """The progress line: redrawn at most every 0.1 s of wall time on a terminal, else one line
        per 5 s of simulated time; in both time modes (real time samples ``t_s`` off the clock)."""
        if not self.opts.progress:
            return
        st = self.world_status
        d = st.get("min_distance_m")
        line = (f"t={t_s:6.2f} s  ego {st.get('ego_speed_mps', 0.0):5.2f} m/s  "
                f"min distance {'-' if d is None else f'{d:6.2f} m'}  "
                f"{'COLLISION' if st.get('collision') else ''}")
        now = time.monotonic()
        if self._tty:
            if final or now - self._last_progress >= PROGRESS_TTY_S:
                print("\r" + line.ljust(78), end="\n" if final else "", file=sys.stderr, flush=True)
                self._last_progress = now
        else:
            bucket = int(t_s // PROGRESS_PIPE_S)
            if final or bucket > self._last_progress_bucket:
                self._say(line)
                self._last_progress_bucket = bucket

    def _run_lockstep(self, max_frames: int) -> None:
        sent_total = self._sent_total
        if self.barrier is None:
            self.barrier = ZenohBarrierServer(self.cp)
        barrier = self.barrier
        self.cp.put_json({"op": "start"}, "cmd")

        def waiting() -> None:
            self._drain_health()
            self._check_alive()

        try:
            barrier.start(self.lockstep_names, ACK_TIMEOUT_S, waiting)
        except TimeoutError as exc:
            raise RigTimeoutError(str(exc)) from None
        self.first_tick_mono = time.monotonic()
        for k in range(max_frames):
            if self._interrupted:
                raise RigOperationError("interrupted by the user")
            barrier.tick({"k": k, "t_ns": int(round(k * DT_S * 1e9)), "expect": self._expect()})
            pending = set(self.lockstep_names)
            timeout = ACK_TIMEOUT_S if k < 10 else HANG_TIMEOUT_S
            t_tick = time.monotonic()
            deadline = t_tick + timeout
            resend_at = t_tick + RESEND_S
            sampled = False
            while pending:
                got = barrier.recv_ack(0.05)
                if got is None:
                    waiting()
                    now = time.monotonic()
                    if now > resend_at:   # a lost datagram (udp); the process answers a repeat without stepping
                        barrier.resend(pending)
                        resend_at = now + RESEND_S
                    if not sampled and now - t_tick > timeout / 2:
                        # a slow tick: note the CPU time now, so that the deadline can tell busy from stuck
                        sampled = True
                        for n in pending:
                            seen = self._main_thread(n)
                            if seen is not None:
                                self._cpu_seen[n] = (seen[1], seen[2])
                    if time.monotonic() > deadline and pending <= self._busy(pending, t_tick):
                        deadline = time.monotonic() + HANG_TIMEOUT_S  # all still working: wait on
                    if time.monotonic() > deadline:
                        self._failed |= pending
                        raise RigTimeoutError(f"process {', '.join(sorted(pending))} did not acknowledge lockstep "
                                              f"tick {k} within {timeout:g} s: {self._hang_reason(pending)}")
                    continue
                src, ack = got
                if ack.get("k") != k:
                    if isinstance(ack.get("k"), int) and ack["k"] < k:
                        # the repeat of an acknowledgement that had arrived after all: a slow process
                        # answers the tick sent again after RESEND_S with the acknowledgement it sent
                        # (found on UML's one slow CPU, where a tick can take longer than RESEND_S)
                        continue
                    raise RigOperationError(f"{src} acknowledged tick {ack.get('k')} while tick {k} ran")
                if src not in pending:
                    continue       # the same acknowledgement twice (a tick sent again)
                pending.discard(src)
                for msg, n in ack.get("sent", {}).items():
                    sent_total[msg] = n
                if src == "world":
                    self.world_status = ack.get("status", {})
            self.frames_run = k + 1
            self._progress(k * DT_S)
            if self.world_status.get("done"):
                break

    def _expect(self) -> dict[str, dict[str, int]]:
        """Per receiving process: how many of each message its peers have sent so far."""
        expect: dict[str, dict[str, int]] = {}
        for msg, n in self._sent_total.items():
            dest = self._consumers.get(msg)
            if dest is not None:
                expect.setdefault(dest, {})[msg] = n
        return expect

    def _run_realtime(self, max_frames: int) -> None:
        t0_ns = time.monotonic_ns() + 300_000_000
        self.first_tick_mono = t0_ns / 1e9
        self.cp.put_json({"op": "start", "t0_ns": t0_ns}, "cmd")
        try:
            self._pace_realtime(t0_ns, max_frames)
        finally:  # also after an interrupt or an error: the summary says how far the run got
            self._drain_health_quietly()
            t_s = float(self.world_status.get("t_s", 0.0))
            self.frames_run = int(t_s / DT_S) + 1 if self.world_status else 0
            self.wall_s = max(0.0, (time.monotonic_ns() - t0_ns) / 1e9)

    def _drain_health_quietly(self) -> None:
        try:
            self._drain_health()
        except RigError:
            pass

    def _pace_realtime(self, t0_ns: int, max_frames: int) -> None:
        end_ns = t0_ns + int(max_frames * DT_S * 1e9)
        last_print = 0.0
        self._heard = {n: time.monotonic() + 1.0 for n in self.lockstep_names}
        while time.monotonic_ns() < end_ns + 2_000_000_000:
            if self._interrupted:
                raise RigOperationError("interrupted by the user")
            self._drain_health()
            self._check_alive()
            silent = [n for n, t in self._heard.items() if time.monotonic() - t > HANG_TIMEOUT_S]
            for n in set(self._cpu_seen) - set(silent):
                del self._cpu_seen[n]  # heard again: its next silence is judged from its own start
            if silent:
                busy = self._busy(silent, {n: self._heard[n] for n in silent})
                silent = [n for n in silent if n not in busy]
            if silent:
                self._failed |= set(silent)
                quiet_s = time.monotonic() - min(self._heard[n] for n in silent)
                raise RigTimeoutError(f"process {', '.join(silent)} sent no heartbeat for {quiet_s:.1f} s: "
                                      f"{self._hang_reason(silent)}")
            t_s = max(0.0, (time.monotonic_ns() - t0_ns) / 1e9)
            if time.monotonic() - last_print > 0.2:
                self._progress(t_s)
                last_print = time.monotonic()
            if self.world_status.get("done") or self.gnss_status.get("source_ended_t_s") is not None:
                break
            time.sleep(0.01)

    def _stop(self) -> None:
        """Stop the lockstep processes, collect their reports, then close the recording."""
        if self.cp is None:
            return
        reports_q = self._reports_q
        want = [n for n in self.lockstep_names if n in self.procs and n not in self._failed]
        if self.opts.realtime:
            # Real time: halt everyone first, so that the final sent counts are known.
            halted_q = self.cp.subscribe_queue("halted", "*")
            time.sleep(0.05)
            self.cp.put_json({"op": "halt"}, "cmd")
            halted: set[str] = set()
            deadline = time.monotonic() + REPORT_TIMEOUT_S
            while halted < set(want) and time.monotonic() < deadline:
                try:
                    key, payload = halted_q.get(timeout=0.1)
                except queue.Empty:
                    if all(self.procs[n].poll() is not None for n in want if n not in halted):
                        break
                    continue
                halted.add(key_source(key))
                self._sent_total.update(json.loads(payload).get("sent", {}))
        self.cp.put_json({"op": "stop", "expect": self._expect()}, "cmd")
        deadline = time.monotonic() + REPORT_TIMEOUT_S
        while any(n not in self.reports for n in want) and time.monotonic() < deadline:
            try:
                key, payload = reports_q.get(timeout=0.1)
                self.reports[key_source(key)] = json.loads(payload)
            except queue.Empty:
                if all(self.procs[n].poll() is not None for n in want if n not in self.reports):
                    break
        if "recorder" in self.procs and self.procs["recorder"].poll() is None:
            expected = {n: r.get("records", 0) for n, r in self.reports.items() if n in want}
            self.cp.put_json({"op": "finish", "expected_records": expected}, "cmd")
            deadline = time.monotonic() + REPORT_TIMEOUT_S + 10
            while "recorder" not in self.reports and time.monotonic() < deadline:
                try:
                    key, payload = reports_q.get(timeout=0.1)
                    self.reports[key_source(key)] = json.loads(payload)
                except queue.Empty:
                    if self.procs["recorder"].poll() is not None:
                        break

    def _terminate_all(self) -> None:
        """SIGINT, then SIGKILL after a grace period; the CAN bus last."""
        order = [n for n in reversed(list(self.procs)) if n != "canbus"] + (["canbus"] if "canbus" in self.procs else [])
        for name in order:
            p = self.procs[name]
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGCONT)  # a stopped process could not take its SIGINT
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + STOP_GRACE_S
        for name in order:
            p = self.procs[name]
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s of SIGINT; killing it", name, STOP_GRACE_S)
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()

    def run(self) -> int:
        prev = signal.signal(signal.SIGINT, lambda *_: setattr(self, "_interrupted", True))
        prev_term = signal.signal(signal.SIGTERM, lambda *_: setattr(self, "_interrupted", True))
        t_wall = time.monotonic()
        try:
            self._preload()
            cfg = self._configure()
            # absolute: a process may change its working directory while it runs (fmpy enters the
            # FMU's binaries folder to load it), and the bus server resolves a relative --config
            # against the working directory it finds, which once named the run's own plant a stranger
            argv = ["--config", str((self.run_dir / "config.json").resolve())]
            if self.fork_refused is None:
                # forked before the router opens (its threads would not survive a fork), they wait
                # for it at the gate
                self._gate = StartGate()
                for spec in self.processes:
                    if fork_refusal() is not None:
                        break   # the rest are exec'd once the router is open
                    self._spawn(spec.name, spec.module, argv)
            self.cp = ControlPlane(open_session("router", cfg.zenoh_endpoint, cfg.allow_network, cfg.zenoh_auth_file or None), cfg.run_id)
            self._health_q = self.cp.subscribe_queue("health", "*")
            self._reports_q = self.cp.subscribe_queue("report", "*")
            if self._gate is not None:
                self._gate.open()
            for spec in self.processes:
                if spec.name not in self.procs:
                    self._spawn(spec.name, spec.module, argv)
            self._say(f"{self.scenario.name}: {self.scenario.title}\n"
                      f"run folder {self.run_dir}; {cfg.time_mode}; "
                      f"{safety_words(cfg.safety, self.scenario.ecu.safety)}")
            self._wait_healthy([p.name for p in self.processes])
            max_frames = int(round(self.scenario.end.duration_s / DT_S))
            cpu0 = self._cpu_s()
            try:
                if cfg.time_mode == "lockstep":
                    t_run = time.monotonic()
                    try:
                        self._run_lockstep(max_frames)
                    finally:  # also after an interrupt: the wall time the frames run took
                        self.wall_s = time.monotonic() - t_run
                else:
                    self._run_realtime(max_frames)
            finally:   # what the run phase cost each process (the kernel's 10 ms ticks of CPU time)
                cpu1 = self._cpu_s()
                self.run_cpu_s = {n: cpu1[n] - cpu0[n] for n in cpu1 if n in cpu0}
            self._progress(self.frames_run * DT_S, final=True)
        except (RigError, ValueError, OSError) as exc:
            self.error = str(exc)
            self.error_detected_ns = time.monotonic_ns()
            if self._tty:
                print(file=sys.stderr)
            self._say(f"rig error: {exc}")
        finally:
            try:
                self._stop()
            except Exception as exc:  # noqa: BLE001 - shutdown must go on
                self.error = self.error or f"stopping the processes failed: {exc}"
            self._terminate_all()
            if self.barrier is not None:
                self.barrier.close()
            if self.cp is not None:
                self.cp.close()
            (self.run_dir / "zenoh.credentials").unlink(missing_ok=True)   # good for this run only
            signal.signal(signal.SIGINT, prev)
            signal.signal(signal.SIGTERM, prev_term)
        try:
            summary = build_summary(self, time.monotonic() - t_wall)
            text = format_summary(summary)
        except Exception:  # noqa: BLE001 - a run's end must still leave a verdict and its files
            log.exception("building the summary failed")
            summary = {"scenario": self.scenario.name, "run_dir": str(self.run_dir), "verdict": "error",
                       "reason": f"the summary could not be built: {traceback.format_exc(limit=1).strip()}",
                       "rig_error": self.error, "reports": self.reports}
            text = f"{self.scenario.name}: VERDICT: ERROR: {summary['reason']}"
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        print(text)
        return {"pass": EXIT_PASS, "replayed": EXIT_PASS, "fail": EXIT_FAIL}.get(summary["verdict"], EXIT_ERROR)


def up(opts: UpOptions) -> int:
    return Supervisor(opts).run()
