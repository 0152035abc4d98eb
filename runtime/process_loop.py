"""The one loop shape every rig process shares (STYLE 3): read -> step -> publish under a clock.

A process subclasses :class:`RigProcess`, builds its links in ``__init__`` and implements
``step()``. The base class owns the control plane: it reports health, waits for the start
command, then runs either on its own :class:`~runtime.clock.Ratekeeper` (real time) or on the
supervisor's ticks (lockstep). In lockstep each tick says how many messages of each kind the
process must have received before it steps (all that its peers sent up to the previous tick), so
every run with the same inputs computes the same thing no matter how the OS schedules it.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Protocol

from runtime.clock import ClockStats, Ratekeeper
from runtime.control_plane import ControlPlane, encode_json, encode_records, open_session
from runtime.errors import RigError, RigTimeoutError
from runtime.gc_pauses import freeze_long_lived
from runtime.lockstep_barrier import UdpBarrierMember, ZenohBarrierMember
from runtime.profiling import profiled
from runtime.realtime_priority import raise_to_realtime, scheduling_report
from runtime.run_config import RunConfig
from runtime.scenario import Scenario

log = logging.getLogger(__name__)

# Records go to the recorder in one Zenoh put per this many frames (0.1 s): a put wakes the router
# and the recorder, and one per frame and process cost more CPU than the frame's records. A
# process killed with SIGKILL loses at most these frames' records; any other end flushes them.
RECORD_BATCH_FRAMES = 10
INPUT_TIMEOUT_S = 10.0      # lockstep: inputs that were sent but have not arrived by then are lost
SUPERVISOR_TIMEOUT_S = 30.0  # lockstep: no tick for this long means the supervisor is gone
FINAL_DRAIN_TIMEOUT_S = 2.0


class InputReader(Protocol):
    """A link end a process receives on (``transport.links.LinkEnd``): ``poll(timeout)`` handles
    at most one message, ``counts`` says how many of each kind arrived."""

    counts: dict[str, int]

    def poll(self, timeout: float) -> bool: ...

    def drain(self) -> None: ...

    def end_of_frame(self, t_ns: int) -> None:
        """Called once a frame after the inputs were read."""

    def pump(self, t_ns: int) -> None:
        """Sends what the link's impairment releases by ``t_ns``."""


class RigProcess:
    name = "process"
    step_cpu_s = 0.0   # CPU time of the main thread in step(): the frame's work and the sends it makes

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.scenario = Scenario.from_dict(cfg.scenario)
        self.dt_s = cfg.dt_s
        self.readers: list[InputReader] = []
        self.sent: dict[str, int] = {}
        self._records: list[tuple[str, int, bytes]] = []
        self._batch = bytearray()       # encoded frames not yet put (see RECORD_BATCH_FRAMES)
        self._batch_records = 0
        self._batch_frames = 0
        self.records_published = 0
        self.stop_requested = False
        self.clock_stats = ClockStats()
        self.cp = ControlPlane(open_session("client", cfg.zenoh_endpoint, cfg.allow_network, cfg.zenoh_auth_file or None), cfg.run_id)
        self._cmd = self.cp.subscribe_queue("cmd")
        # lockstep: ticks as loopback datagrams, or on the control plane (runtime.lockstep_barrier)
        self._barrier = None
        self._last_tick = -1
        if cfg.time_mode == "lockstep":
            self._barrier = (UdpBarrierMember(cfg.lockstep_barrier.removeprefix("udp:"), self.name)
                             if cfg.lockstep_barrier.startswith("udp:") else ZenohBarrierMember(self.cp, self.name))
        self._last_op: str | None = None
        self._last_cmd: dict = {}
        self._scheduling = "normal (SCHED_OTHER): lockstep" if cfg.time_mode == "lockstep" else ""

    # --- for subclasses -------------------------------------------------------------------------
    def step(self, frame: int, t_s: float, frames_elapsed: int) -> dict:
        """One frame of work; returns a small status dict for the ack / progress."""
        raise NotImplementedError

    def report(self) -> dict:
        """Final counts and findings, sent to the supervisor when the run ends."""
        return {}

    def close(self) -> None:
        """Release links; called once, also after errors."""

    def on_start(self, t0_ns: int | None) -> None:
        """Called once as the run starts: real time, with the CLOCK_MONOTONIC time of frame 0;
        lockstep, with None."""

    def count_sent(self, name: str, n: int = 1) -> None:
        self.sent[name] = self.sent.get(name, 0) + n

    def record(self, topic: str, t_ns: int, data: dict | bytes) -> None:
        """One record: a JSON-ready dict, or its JSON already encoded (``encode_json``'s bytes)."""
        self._records.append((topic, t_ns, data if type(data) is bytes else encode_json(data)))

    # --- the loop ---------------------------------------------------------------------------------
    def _flush_records(self, tick: int | None = None, final: bool = False) -> None:
        """The frame's records join the batch (lockstep: led by their tick, which the recorder merges
        by); every RECORD_BATCH_FRAMES frames, and at the end, the batch goes to the recorder."""
        if self._records:
            self._batch += encode_records(self._records, tick)
            self._batch_records += len(self._records)
            self._records = []
        self._batch_frames += 1
        if self._batch and (final or self._batch_frames >= RECORD_BATCH_FRAMES):
            self.cp.put_bytes(bytes(self._batch), "rec", self.name)
            self.records_published += self._batch_records
            self._batch.clear()
            self._batch_records = 0
            self._batch_frames = 0

    def _health(self, state: str, **extra) -> None:
        self.cp.put_json({"state": state, "pid": os.getpid(), **extra}, "health", self.name)

    def _wait_inputs(self, expect: dict[str, int], timeout_s: float = INPUT_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        for reader in self.readers:
            counts = reader.counts
            # one message kind at a time: a poll takes in whatever arrives, so once the last kind
            # has its count every kind has (at --rate-scale 10 the ECU polls 50 times a frame, and
            # checking every kind after each poll was a tenth of its CPU)
            for m, n in expect.items():
                if m not in counts:
                    continue
                while counts[m] < n:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        short = {k: (counts.get(k, 0), v) for k, v in expect.items()
                                 if k in counts and counts.get(k, 0) < v}
                        raise RigTimeoutError(f"{self.name}: inputs did not arrive within {timeout_s} s "
                                              f"(received, expected): {short}")
                    reader.poll(min(remaining, 0.5))

    def _next_cmd(self, timeout: float) -> dict | None:
        try:
            _key, payload = self._cmd.get(timeout=timeout)
        except queue.Empty:
            return None
        return json.loads(payload)

    def _supervisor_alive(self) -> bool:
        return os.getppid() != 1

    def run(self) -> int:
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        status = 0
        freeze_long_lived()   # the links, models and codecs live for the run (runtime.gc_pauses)
        try:
            start = self._await_start()
            if start is not None:
                self.on_start(int(start["t0_ns"]) if self.cfg.time_mode != "lockstep" else None)
                if self.cfg.time_mode == "lockstep":
                    self._run_lockstep()
                else:
                    self._run_realtime(int(start["t0_ns"]))
                self._finish_inputs()
        except RigError as exc:
            log.error("%s", exc)
            self._health("error", error=str(exc))
            status = 2
        except Exception as exc:  # noqa: BLE001 - a crash must still be reported
            log.error("%s crashed: %s", self.name, traceback.format_exc())
            self._health("error", error=f"{type(exc).__name__}: {exc}")
            status = 2
        finally:
            try:
                # after the last tick (lockstep: as the tick after it, so that it is merged last)
                self._flush_records(None if self._barrier is None else self._last_tick + 1, final=True)
                self.cp.put_json({"sent": self.sent, "records": self.records_published,
                                  "scheduling": scheduling_report(self._scheduling),
                                  "clock": {**self.clock_stats.summary(), **self._step_cpu()}, **self.report()},
                                 "report", self.name)
                self._health("stopped" if status == 0 else "error")
            finally:
                self.close()
                if self._barrier is not None:
                    self._barrier.close()
                time.sleep(0.05)  # let Zenoh hand the last samples to the router
                self.cp.close()
        return status

    def _step_cpu(self) -> dict:
        """Mean CPU time per frame in step() (``*_time_us``: machine time, left out of repeat checks)."""
        n = self.clock_stats.frames
        return {"step_cpu_time_us": round(1e6 * self.step_cpu_s / n, 1) if n else None}

    def _finish_inputs(self) -> None:
        """Take in what the peers sent before they stopped, so that the counts add up.

        After a ``halt`` (real time) the process says how much it sent and waits for ``stop``;
        the stop command carries, per process, the totals its peers sent, and the process
        receives until it holds them (what does not arrive is then counted as dropped).
        """
        if self._last_op == "halt":
            self.cp.put_json({"sent": self.sent}, "halted", self.name)
            deadline = time.monotonic() + SUPERVISOR_TIMEOUT_S
            while self._last_op != "stop" and not self.stop_requested and time.monotonic() < deadline:
                cmd = self._next_cmd(0.1)
                if cmd is not None:
                    self._last_op, self._last_cmd = cmd.get("op"), cmd
        if self._last_op != "stop":
            return
        expect = self._last_cmd.get("expect", {}).get(self.name, {})
        try:
            self._wait_inputs(expect, timeout_s=FINAL_DRAIN_TIMEOUT_S)
        except RigTimeoutError as exc:
            log.warning("at the end of the run: %s", exc)

    def _on_signal(self, signum, _frame) -> None:
        self.stop_requested = True

    def _await_start(self) -> dict | None:
        while not self.stop_requested:
            self._health("ready")
            cmd = self._next_cmd(0.25)
            if cmd is None:
                if not self._supervisor_alive():
                    return None
                continue
            if cmd.get("op") == "start":
                return cmd
            if cmd.get("op") == "stop":
                return None
        return None

    def _run_lockstep(self) -> None:
        last_tick = time.monotonic()
        while not self.stop_requested:
            if self._poll_cmd() in ("stop", "halt"):
                return
            tick = self._barrier.next_tick(0.2)
            if tick is None:
                if time.monotonic() - last_tick > SUPERVISOR_TIMEOUT_S or not self._supervisor_alive():
                    raise RigTimeoutError(f"{self.name}: no lockstep tick for {SUPERVISOR_TIMEOUT_S} s")
                continue
            last_tick = time.monotonic()
            k = int(tick["k"])
            self._wait_inputs(tick.get("expect", {}).get(self.name, {}))
            self._end_of_inputs(k)
            c0 = time.thread_time()
            status = self.step(k, k * self.dt_s, 1)
            self.step_cpu_s += time.thread_time() - c0
            self._pump(k)
            self.clock_stats.frames += 1
            self._flush_records(k)
            self._last_tick = k
            self._barrier.ack({"k": k, "sent": self.sent, "status": status})

    def _end_of_inputs(self, frame: int) -> None:
        """The frame's inputs are in: let each link age its messages (E2E NO_NEW_DATA, staleness)."""
        t_ns = int(round(frame * self.dt_s * 1e9))
        for reader in self.readers:
            reader.end_of_frame(t_ns)

    def _pump(self, frame: int) -> None:
        """Send what the links' impairments release at this frame (held messages on idle links too)."""
        t_ns = int(round(frame * self.dt_s * 1e9))
        for reader in self.readers:
            reader.pump(t_ns)

    @property
    def rate_scale(self) -> int:
        """``--rate-scale N``: each periodic message goes on the wire N times per cycle (load tests)."""
        return int(self.cfg.options.get("rate_scale", 1))

    def _poll_cmd(self) -> str | None:
        cmd = self._next_cmd(0.0)
        if cmd is None:
            return None
        self._last_op, self._last_cmd = cmd.get("op"), cmd
        return self._last_op

    def _run_realtime(self, t0_ns: int) -> None:
        # the loop thread at real-time priority where permitted (runtime.realtime_priority)
        self._scheduling = raise_to_realtime(int(self.cfg.options.get("rt_priority", 0)), self.name)
        log.info("%s loop: %s", self.name, self._scheduling)
        rk = Ratekeeper(1.0 / self.dt_s, t0_ns)
        self.clock_stats = rk.stats
        last_health_frame = -1
        while not self.stop_requested:
            if self._poll_cmd() in ("stop", "halt"):
                return
            frame, elapsed = rk.wait()
            for reader in self.readers:
                reader.drain()
            self._end_of_inputs(frame)
            c0 = time.thread_time()
            status = self.step(frame, frame * self.dt_s, elapsed)
            self.step_cpu_s += time.thread_time() - c0
            self._pump(frame)
            self._flush_records()
            # every 10 frames' worth of time: a late process skips frames, and one that runs at half
            # speed on odd frames would never land on a multiple of 10 (the soak's "world sent no
            # heartbeat for 5.0 s, state R" at load 12)
            if frame // 10 != last_health_frame // 10 or status.get("done"):
                last_health_frame = frame
                self._health("running", k=frame, status=status)
                if not self._supervisor_alive():
                    return


def process_main(cls: type[RigProcess], argv: list[str] | None = None) -> int:
    """Entry point shared by the processes: ``python -m <pkg>.main --config run_dir/config.json``, or
    the same ``main(argv)`` forked from the supervisor (``runtime.fork_start``)."""
    ap = argparse.ArgumentParser(prog=f"rig-{cls.name}")
    ap.add_argument("--config", required=True, type=Path, help="the run's config.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {cls.name} %(levelname)s %(message)s")
    cfg = RunConfig.read(args.config)
    try:
        proc = cls(cfg)
    except Exception as exc:  # noqa: BLE001 - any failure to start is reported the same way
        detail = str(exc) if isinstance(exc, (RigError, ValueError, OSError)) else traceback.format_exc()
        log.error("%s failed to start: %s", cls.name, detail)
        logging.shutdown()
        # A half-built process may hold a Zenoh session whose threads would keep it alive; exit
        # now so that the supervisor sees the exit at once instead of waiting for its health.
        os._exit(2)
    return profiled(cls.name, proc.run)
