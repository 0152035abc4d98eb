"""The ``rig`` command line: a thin entry point over functions callable from Python (STYLE 14)."""
from __future__ import annotations

import argparse
import importlib.metadata
import logging
import os
import sys
from datetime import datetime
from pathlib import Path

from runtime.bytecode_cache import use_in_this_process
from runtime.errors import RigError, ScenarioError
from runtime.realtime_priority import DEFAULT_PRIORITY as DEFAULT_RT_PRIORITY


def _cmd_up(args: argparse.Namespace) -> int:
    from runtime.fork_start import one_blas_thread
    one_blas_thread()   # the supervisor forks its processes, which a process of one thread only may
    from rig.supervisor import EXIT_ERROR, UpOptions, up
    try:
        opts = UpOptions(scenario=args.scenario, out=args.out, replace=args.replace, realtime=args.realtime,
                         safety=not args.no_safety,
                         can_interface=args.can_interface, can_channel=args.can_channel,
                         can_host=args.can_host, can_port=args.can_port, seed=args.seed,
                         progress=not args.quiet, lateral=args.lateral,
                         impairment=impairment_from_args(args), rate_scale=args.rate_scale,
                         vve=vve_from_args(args), deployment=args.deployment, allow_network=args.allow_network,
                         lockstep_barrier=args.lockstep_barrier, rt_priority=args.rt_priority,
                         occlusion=None if args.occlusion is None else args.occlusion == "on",
                         sensor=args.sensor)
        return up(opts)
    except ScenarioError as exc:
        print(f"rig: scenario error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except (RigError, ValueError) as exc:
        print(f"rig: {exc}", file=sys.stderr)
        return EXIT_ERROR


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n or not all(v == v and abs(v) != float("inf") for v in values):
        raise ValueError(f"{what} takes {n} comma-separated numbers, got {text!r}")
    return values


def vve_from_args(args: argparse.Namespace):
    """The ``--vve`` options (None without ``--vve``)."""
    if not args.vve:
        if args.vru_trace:
            raise ValueError("--vru-trace needs --vve")
        for opt in ("trace", "trace_start", "vve_datum", "vve_rotation_deg", "vve_offset", "lever_arm", "gnss_mirror",
                    "gnss"):
            if getattr(args, opt) is not None:
                raise ValueError(f"--{opt.replace('_', '-')} needs --vve")
        if args.closed_loop:
            raise ValueError("--closed-loop needs --vve")
        if args.gnss_allow_network:
            raise ValueError("--gnss-allow-network needs --vve --gnss SOURCE")
        return None
    import math
    from rig.vve import VveOptions
    if args.trace is None and not args.closed_loop and args.gnss is None:
        raise ValueError("--vve needs --trace FILE (a recorded GNSS trace: NMEA log, RTKLIB .pos or UBX), "
                         "--gnss SOURCE (a live receiver: udp://ADDR:PORT, gpsd://HOST:PORT, serial:///dev/...) "
                         "or --closed-loop")
    if args.gnss_allow_network and args.gnss is None:
        raise ValueError("--gnss-allow-network needs --gnss SOURCE")
    return VveOptions(closed_loop=args.closed_loop, gnss_rate_hz=args.gnss_rate, gnss_latency_s=args.gnss_latency,
                      gnss_noise_m=args.gnss_noise, mirror=_host_port(args.gnss_mirror, "--gnss-mirror"),
        trace=args.trace, trace_start_s=args.trace_start,
        live=args.gnss, allow_network=args.gnss_allow_network, live_wait_s=args.gnss_wait,
        datum=_floats(args.vve_datum, 3, "--vve-datum") if args.vve_datum else None,
        rotation_rad=None if args.vve_rotation_deg is None else math.radians(args.vve_rotation_deg),
        offset_m=_floats(args.vve_offset, 2, "--vve-offset") if args.vve_offset else None,
        lever_arm_m=_floats(args.lever_arm, 3, "--lever-arm") if args.lever_arm else None,
        min_quality=args.gnss_min_quality, fix_lost_timeout_s=args.fix_lost_timeout,
        vru_traces=tuple(_vru_trace(t) for t in args.vru_trace))


def _host_port(text: str | None, option: str) -> tuple[str, int] | None:
    """``HOST:PORT`` (an optional ``udp://`` in front); ``ValueError`` naming ``option``."""
    if text is None:
        return None
    host, sep, port = text.removeprefix("udp://").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{option} takes HOST:PORT (e.g. 127.0.0.1:29470), got {text!r}")
    return host, int(port)


def _vru_trace(text: str) -> tuple[Path, tuple[float, float] | None]:
    """``FILE`` or ``FILE@X,Y`` (where the recording's first fix lands in the virtual world)."""
    path, sep, at = text.rpartition("@") if "@" in text else (text, "", "")
    return Path(path), (_floats(at, 2, "--vru-trace FILE@X,Y") if sep else None)


def _rt_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"--rt-priority takes 0 (off) or a SCHED_FIFO priority 1-99, got {text!r}")
    return value


def _rate_scale(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 100:
        raise argparse.ArgumentTypeError(f"--rate-scale takes a whole number from 1 to 100, got {text!r}")
    return n


def impairment_from_args(args: argparse.Namespace) -> dict:
    """The ``--delay/--jitter/--loss/--duplicate/--reorder`` options, per link, for the run's config."""
    if not any((args.delay, args.jitter, args.loss, args.duplicate, args.reorder, args.preserve_order)):
        return {}
    from transport.impairment_options import impairments_to_dict, parse_impairment_options
    return impairments_to_dict(parse_impairment_options(
        delay=args.delay, jitter=args.jitter, loss=args.loss, duplicate=args.duplicate,
        reorder=args.reorder, preserve_order=args.preserve_order))


def _add_impairment_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("link impairment (LINK is ecu-plant, plant-ecu, ecu-world or world-ecu)")
    g.add_argument("--delay", action="append", default=[], metavar="LINK=SECONDS", help="fixed delay")
    g.add_argument("--jitter", action="append", default=[], metavar="LINK=DIST",
                   help="extra delay drawn per message, e.g. normal:0.01, uniform:0,0.02, exponential:0.005")
    g.add_argument("--loss", action="append", default=[], metavar="LINK=P",
                   help="Bernoulli loss probability, or ge:p_gb,p_bg,loss_good,loss_bad (Gilbert-Elliott)")
    g.add_argument("--duplicate", action="append", default=[], metavar="LINK=P", help="duplication probability")
    g.add_argument("--reorder", action="append", default=[], metavar="LINK=P[,HOLD_S]",
                   help="probability that a message is held back (default 0.02 s) so that later ones overtake it")
    g.add_argument("--preserve-order", action="append", default=[], metavar="LINK",
                   help="jitter never reorders this link (a FIFO, like a CAN bus)")


def _numbers(text: str | None, kind: type, option: str) -> list:
    """``"1,2,3"`` as numbers of ``kind``; ``ValueError`` naming ``option``."""
    try:
        return [kind(v) for v in (text or "").split(",") if v]
    except ValueError:
        raise ValueError(f"{option}: expected comma-separated {kind.__name__} numbers, got {text!r}") from None


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rig.sweep import SweepOptions, sweep
    out = args.out or Path("runs") / f"sweep-{Path(args.scenario).stem}-{datetime.now():%Y%m%d-%H%M%S}"
    try:
        opts = SweepOptions(scenario=args.scenario, out=out, delays=args.delay, losses=args.loss,
                            laterals=[c for c in (args.lateral or "").split(",") if c],
                            seeds=_numbers(args.seeds, int, "--seeds"), extra_args=args.up_arg, jobs=args.jobs,
                            overlay_delays_s=_numbers(args.overlay, float, "--overlay"),
                            progress=not args.quiet, check=args.check, replace=args.replace,
                            executor=args.executor)
        return sweep(opts)
    except (ScenarioError, ValueError) as exc:
        print(f"rig sweep: {exc}", file=sys.stderr)
        return 2


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from runtime.scenario import SCENARIO_DIR, load_scenario
    status = 0
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        try:
            s = load_scenario(str(path))
            print(f"{s.name:<14} {s.title}")
        except ScenarioError as exc:
            print(f"{path.stem:<14} INVALID: {exc}")
            status = 2
    return status


def _cmd_catalogue(args: argparse.Namespace) -> int:
    from rig.catalogue import CatalogueOptions, catalogue
    out = args.out or Path("runs") / f"catalogue-{datetime.now():%Y%m%d-%H%M%S}"
    names = [n for n in (args.scenarios or "").split(",") if n]
    try:
        return catalogue(CatalogueOptions(out=out, scenarios=names or None, jobs=args.jobs, progress=not args.quiet,
                                          replace=args.replace, executor=args.executor, sensor=args.sensor,
                                          occlusion=args.occlusion))
    except ScenarioError as exc:
        print(f"rig: scenario error: {exc}", file=sys.stderr)
        return 2


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from rig.reproduce import ReproduceOptions, reproduce
    return reproduce(ReproduceOptions(out=args.out, figures=args.figures, fast=args.fast, retrain=args.retrain,
                                      jobs=args.jobs, replace=args.replace, progress=not args.quiet))


def _cmd_report(args: argparse.Namespace) -> int:
    from rig.report import ReportError, report
    try:
        report(args.run_dir, out=args.out)
    except ReportError as exc:
        print(f"rig report: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from ecu.learning.agents import parse_overrides
    from ecu.learning.train import TrainOptions, parse_env_kwargs, train
    try:
        opts = TrainOptions(task=args.task, seed=args.seed, steps=args.steps, out=args.out, replace=args.replace,
                            preset=args.preset,
                            overrides=parse_overrides(args.set), env_kwargs=parse_env_kwargs(args.env),
                            checkpoint_every=args.checkpoint_every,
                            eval_episodes=args.eval_episodes, progress=not args.quiet)
        result = train(opts)
    except (RigError, ValueError) as exc:
        print(f"rig train: {exc}", file=sys.stderr)
        return 2
    tr = result.card["training"]
    print(f"rig train: {result.out}: {tr['steps']} steps, {tr['episodes']} episodes, CPU {tr['cpu_time_s']} s, "
          f"{tr['steps_per_s']} steps/s; weights {result.out / result.card['weights']}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from ecu.learning.evaluate import EvalOptions, evaluate
    from ecu.learning.model_card import format_table
    from ecu.learning.train import parse_env_kwargs
    try:
        res = evaluate(EvalOptions(task=args.task, weights=args.weights, episodes=args.episodes, seed0=args.seed0,
                                   cbf=not args.no_cbf, out=args.out, replace=args.replace,
                                   update_card=args.update_card,
                                   progress=not args.quiet, env=parse_env_kwargs(args.env)))
    except (RigError, ValueError) as exc:
        print(f"rig eval: {exc}", file=sys.stderr)
        return 2
    print(f"{res['task']} ({res['env_id']}), {res['weights']}, seeds {res['seeds'][0]}..{res['seeds'][1]}")
    print(format_table([res["summary"]]))
    if res["inference"]:
        inf = res["inference"]
        print(f"per decision: numpy median {inf['numpy']['median_us']} us, p99 {inf['numpy']['p99_us']} us; "
              f"torch median {inf['torch']['median_us']} us, p99 {inf['torch']['p99_us']} us")
    print(f"results: {res['path']}")
    return 0


def _cmd_osi(args: argparse.Namespace) -> int:
    from rig.osi_export import export_osi
    out = args.out if args.out is not None else args.run / "osi_groundtruth.mcap"
    try:
        res = export_osi(args.run, out)
    except RigError as exc:
        print(f"rig osi: {exc}", file=sys.stderr)
        return 2
    print(f"{res['path']}: {res['ground_truth_messages']} osi3.GroundTruth, {res['sensor_messages']} SensorView and "
          f"SensorData ({res['sensor_kind']} sensor) (OSI {res['osi_version']})"
          + ("" if res["recording_complete"] else "; the recording ends early: up to its last whole chunk")
          + (f"; {res['ticks_without_plant_state']} ticks without a plant state left out"
             if res["ticks_without_plant_state"] else ""))
    return 0


def _add_learning_parsers(sub) -> None:
    # Not imported from ecu.learning.train (TASKS): that would load the environments for every rig command.
    aliases = "grid, grid_report, lane2, lane3, crosswalk, cartpole"
    t = sub.add_parser("train", help="train a DQN/DDQN decision maker on a gymnasium task")
    t.add_argument("task", metavar="TASK", help=f"a gymnasium id or an alias ({aliases})")
    t.add_argument("--seed", type=int, required=True, help="seeds the nets, exploration, replay and the env")
    t.add_argument("--steps", type=int, default=300_000, help="environment steps (default 300000)")
    t.add_argument("--out", type=Path, default=None, help="run folder, new or empty (default: a new one under runs/)")
    t.add_argument("--replace", action="store_true", help="--out holds an earlier training run: remove it first")
    t.add_argument("--preset", choices=["dqn", "ddqn"], default="ddqn", help="the seed's settings (default ddqn)")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one agent setting, e.g. eps_decay_steps=50000 or hidden=64,64 (repeatable)")
    t.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting of the training environment, e.g. time_limit_s=40 (repeatable; "
                        "rig eval uses the task's defaults unless given the same --env)")
    t.add_argument("--checkpoint-every", type=int, default=50_000, metavar="STEPS", help="default 50000")
    t.add_argument("--eval-episodes", type=int, default=0, metavar="N",
                   help="evaluate the final policy on N held-out seeds for the model card (default: no)")
    t.add_argument("--quiet", action="store_true", help="no progress line")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("eval", help="success rate and collisions of a trained policy over held-out seeds")
    e.add_argument("task", metavar="TASK", help=f"a gymnasium id or an alias ({aliases})")
    e.add_argument("--weights", type=Path, required=True, metavar="FILE.npz", help="policy from rig train")
    e.add_argument("--episodes", type=int, default=200, help="default 200")
    e.add_argument("--seed0", type=int, default=10_000, help="episode i uses seed SEED0 + i (default 10000)")
    e.add_argument("--no-cbf", action="store_true", help="make the env with cbf=False (no CBF-QP layer)")
    e.add_argument("--out", type=Path, default=None,
                   help="results JSON (default: runs/eval-TASK-TIME/eval_[no_]cbf.json; never over a tracked file)")
    e.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting of the environment over the task's defaults, e.g. stop_profile=constant_decel "
                        "for an agent trained with it (repeatable)")
    e.add_argument("--update-card", action="store_true", help="add the result to the model card by the weights")
    e.add_argument("--replace", action="store_true", help="overwrite an existing --out file")
    e.add_argument("--quiet", action="store_true", help="no progress line")
    e.set_defaults(func=_cmd_eval)


def _version() -> str:
    try:
        return importlib.metadata.version("vve-rig")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was not installed
        return "(not installed)"


def _add_up_parser(sub) -> None:
    u = sub.add_parser("up", help="run a scenario across the plant, ECU and world processes")
    u.add_argument("--scenario", required=True, help="scenario name (scenarios/NAME.toml) or a .toml path")
    u.add_argument("--out", type=Path, default=None,
                   help="folder for the run's files, new or empty (default: a new one under runs/)")
    u.add_argument("--replace", action="store_true",
                   help="--out holds an earlier run: remove it and write the new one")
    u.add_argument("--realtime", action="store_true", help="wall-clock 100 Hz instead of lockstep")
    u.add_argument("--no-safety", action="store_true", help="run with the ECU's safety filter off")
    u.add_argument("--can-interface", default="auto",
                   help="python-can interface; 'auto' = SocketCAN if the channel exists, else the rig's loopback bus")
    u.add_argument("--can-channel", default="vcan0", help="CAN channel (default vcan0)")
    u.add_argument("--can-host", default=None, help="server host for network CAN interfaces (socketcand)")
    u.add_argument("--can-port", type=int, default=None, help="server port for network CAN interfaces")
    u.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    u.add_argument("--lateral", default=None, help="lateral controller (overrides the scenario's ecu.lateral)")
    u.add_argument("--occlusion", choices=["on", "off"], default=None,
                   help="the sensor's occlusion by the map's occluders and the other actors (overrides the "
                        "scenario's [sensor] occlusion; off: every actor in range and field of view is seen)")
    u.add_argument("--sensor", choices=["ideal", "lidar"], default=None,
                   help="the ECU's object list: ideal (the world's object sensor) or lidar (the world's virtual "
                        "LiDAR, the ECU's perception); overrides the scenario's [sensor] kind")
    u.add_argument("--quiet", action="store_true", help="no progress line")
    u.add_argument("--deployment", type=Path, default=None, metavar="FILE",
                   help="which host each process runs on (TOML: [hosts.NAME] address, launch; [processes]); "
                        "default: all on this machine, loopback")
    u.add_argument("--allow-network", action="store_true",
                   help="let a --deployment put the rig's traffic (UDP, CAN over IP, Zenoh) off loopback")
    u.add_argument("--lockstep-barrier", choices=["udp", "zenoh"], default="udp",
                   help="lockstep: carry the ticks as loopback datagrams (default; Zenoh anyway when a deployment "
                        "leaves loopback) or on the Zenoh control plane (as before; for comparison)")
    u.add_argument("--rate-scale", type=_rate_scale, default=1, metavar="N",
                   help="load test: send every periodic CAN frame and datagram N times per cycle (1-100)")
    u.add_argument("--rt-priority", type=_rt_priority, default=DEFAULT_RT_PRIORITY, metavar="P",
                   help="real time: run the ECU's, plant's, world's and CAN bus's loops at SCHED_FIFO priority P "
                        f"(1-99, default {DEFAULT_RT_PRIORITY}; 0: the normal scheduler) where the system permits; "
                        "the summary says what each got")
    _add_impairment_options(u)
    _add_vve_options(u)
    u.set_defaults(func=_cmd_up)


def _add_vve_options(u: argparse.ArgumentParser) -> None:
    v = u.add_argument_group("VVE mode (a real car, live or recorded, in the virtual world)")
    v.add_argument("--vve", action="store_true",
                   help="the car is a live receiver (--gnss) or a recorded trace (--trace) instead of the plant")
    v.add_argument("--trace", type=Path, default=None, help="NMEA log, RTKLIB .pos or u-blox UBX file")
    v.add_argument("--gnss", default=None, metavar="SOURCE",
                   help="a live receiver: udp://ADDR:PORT[?from=HOST[:PORT]], gpsd://HOST:PORT or "
                        "serial:///dev/DEVICE[?baud=N] (real time only)")
    v.add_argument("--gnss-allow-network", action="store_true",
                   help="let --gnss listen on (or connect to) an address that is not loopback")
    v.add_argument("--gnss-wait", type=float, default=30.0, metavar="S",
                   help="--gnss: how long the set-up waits for the first good fix and heading (default 30)")
    v.add_argument("--closed-loop", action="store_true",
                   help="no trace: the plant plays the car and an RTK receiver model streams its motion as NMEA")
    v.add_argument("--gnss-rate", type=float, default=10.0, metavar="HZ", help="closed loop: epochs per second")
    v.add_argument("--gnss-latency", type=float, default=0.05, metavar="S", help="closed loop: receiver latency")
    v.add_argument("--gnss-mirror", default=None, metavar="HOST:PORT",
                   help="also send the run's GNSS stream (NMEA over UDP) here, e.g. to gpsd udp://HOST:PORT "
                        "or a logger (loopback only)")
    v.add_argument("--gnss-noise", type=float, default=0.015, metavar="M",
                   help="closed loop: white position noise per horizontal axis (plus a 1 cm slow bias)")
    v.add_argument("--trace-start", type=float, default=None, metavar="S",
                   help="start S seconds after the trace's first fix (default: when the car first moves "
                        "at 80 %% of the scenario's start speed)")
    v.add_argument("--vve-datum", default=None, metavar="LAT,LON,H", help="ENU datum (default: the first fix)")
    v.add_argument("--vve-rotation-deg", type=float, default=None, metavar="DEG",
                   help="explicit map rotation (with --vve-offset; default: start pose onto the spawn pose)")
    v.add_argument("--vve-offset", default=None, metavar="X,Y", help="explicit map offset [m]")
    v.add_argument("--lever-arm", default=None, metavar="X,Y,Z",
                   help="antenna position in the vehicle frame [m] (x forward, y left, z up)")
    v.add_argument("--vru-trace", action="append", default=[], metavar="FILE[@X,Y]",
                   help="a recorded pedestrian (GNSS trace) replayed into the world, through the run's "
                        "frame transform, or with its first fix placed at X,Y (repeatable)")
    v.add_argument("--gnss-min-quality", default=None,
                   choices=["rtk_fixed", "rtk_float", "dgps", "single"],
                   help="below this the RTK fix counts as lost (default: the scenario's [vve], else rtk_fixed)")
    v.add_argument("--fix-lost-timeout", type=float, default=None, metavar="S",
                   help="a lost fix puts the ECU in its safe state after S seconds (default: [vve], else 1)")


def _cmd_gnss_play(args: argparse.Namespace) -> int:
    from rig.gnss_play import play
    try:
        play(args.trace, _host_port(args.to, "--to"), args.start, args.duration, args.speed,
             say=lambda text: print(text, file=sys.stderr, flush=True))
    except (RigError, OSError, ValueError) as exc:
        print(f"rig: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


def _add_gnss_play_parser(sub) -> None:
    g = sub.add_parser("gnss-play", help="play a recorded GNSS trace as a live receiver streams it (NMEA over UDP)")
    g.add_argument("trace", type=Path, metavar="TRACE", help="NMEA log (sent as recorded), RTKLIB .pos or UBX")
    g.add_argument("--to", required=True, metavar="HOST:PORT", help="where to send (loopback), e.g. 127.0.0.1:10110")
    g.add_argument("--start", type=float, default=0.0, metavar="S", help="start S seconds after the first epoch")
    g.add_argument("--duration", type=float, default=None, metavar="S", help="play this long (default: to the end)")
    g.add_argument("--speed", type=float, default=1.0, metavar="X", help="play X times faster than recorded")
    g.set_defaults(func=_cmd_gnss_play)


def _add_run_set_parsers(sub) -> None:
    """sweep, scenarios, catalogue and report."""
    w = sub.add_parser("sweep", help="a grid of rig up runs in parallel, with CSV, JSON, plots and a table")
    w.add_argument("--scenario", required=True, help="scenario name (scenarios/NAME.toml) or a .toml path")
    w.add_argument("--out", type=Path, default=None, help="sweep folder (default: a new one under runs/)")
    w.add_argument("--delay", action="append", default=[], metavar="LINK=V1,V2,...", help="grid of delays [s]")
    w.add_argument("--loss", action="append", default=[], metavar="LINK=V1,V2,...", help="grid of loss probabilities")
    w.add_argument("--lateral", default=None, metavar="C1,C2,...", help="grid of lateral controllers")
    w.add_argument("--seeds", default=None, metavar="S1,S2,...", help="grid of seeds")
    w.add_argument("--overlay", default=None, metavar="D1,D2,...", help="delays [s] to draw trajectory overlays at")
    w.add_argument("--jobs", type=int, default=0, help="runs in parallel (default: the number of cores)")
    w.add_argument("--executor", default="local", metavar="local|dask://HOST:PORT",
                   help="where the runs run: this machine's cores (default), or a Dask distributed scheduler's "
                        "workers, each run's folder brought back into --out")
    w.add_argument("--up-arg", action="append", default=[], help="extra argument for every rig up (repeatable)")
    w.add_argument("--check", choices=["delay-tolerance"], default=None,
                   help="check a finding on the results (exit 1 if it does not hold)")
    w.add_argument("--replace", action="store_true", help="--out holds an earlier sweep: remove it first")
    w.add_argument("--quiet", action="store_true", help="no progress line")
    w.set_defaults(func=_cmd_sweep)
    s = sub.add_parser("scenarios", help="list the scenario files (scenarios/*.toml) and check each")
    s.set_defaults(func=_cmd_scenarios)
    c = sub.add_parser("catalogue", help="every catalogue scenario with the safety layer off and on: the table")
    c.add_argument("--scenarios", default=None, metavar="S1,S2,...", help="only these (default: catalogue = true)")
    c.add_argument("--out", type=Path, default=None, help="folder (default: a new one under runs/)")
    c.add_argument("--jobs", type=int, default=0, help="runs in parallel (default: the number of cores)")
    c.add_argument("--executor", default="local", metavar="local|dask://HOST:PORT",
                   help="where the runs run: this machine's cores (default), or a Dask distributed scheduler's "
                        "workers")
    c.add_argument("--sensor", choices=["ideal", "lidar"], default=None,
                   help="every run with this sensor (rig up --sensor; default: each scenario's own)")
    c.add_argument("--occlusion", choices=["on", "off"], default=None,
                   help="every run with occlusion on or off (rig up --occlusion; default: each scenario's own)")
    c.add_argument("--replace", action="store_true", help="--out holds an earlier catalogue: remove it first")
    c.add_argument("--quiet", action="store_true", help="no progress line")
    c.set_defaults(func=_cmd_catalogue)
    rp = sub.add_parser("reproduce", help="the seed report's figures: run what makes each, draw it, check it, "
                                          "one table")
    rp.add_argument("figures", nargs="*", metavar="FIGURE",
                    help="figure ids, e.g. 4.16 5.17 (default: every one; 4.3.2 = the computation times)")
    rp.add_argument("--out", type=Path, required=True, help="folder for the table, the figures and the runs")
    rp.add_argument("--fast", action="store_true",
                    help="only the quick rows (artefacts, in-process runs, one short lockstep run); the rest "
                         "listed as not run")
    rp.add_argument("--retrain", action="store_true",
                    help="train the agents of figs. 4.11 and 4.22 with the report's schedule (long) instead of "
                         "reading the shipped artefacts")
    rp.add_argument("--jobs", type=int, default=0, help="rig processes sets at a time (default: the number of cores)")
    rp.add_argument("--replace", action="store_true", help="--out holds an earlier reproduction: remove it first")
    rp.add_argument("--quiet", action="store_true", help="no progress lines")
    rp.set_defaults(func=_cmd_reproduce)
    r = sub.add_parser("report", help="plots, an HTML page and a Foxglove layout of a run, from its run.mcap")
    r.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run's folder (the one that holds run.mcap)")
    r.add_argument("--out", type=Path, default=None,
                   help="folder for the report, new, empty or an earlier report, which is replaced "
                        "(default: RUN_DIR/report)")
    r.set_defaults(func=_cmd_report)
    o = sub.add_parser("osi", help="a run's ground truth and its sensor as ASAM OSI GroundTruth, SensorView and "
                                   "SensorData messages in an OSI MCAP trace")
    o.add_argument("run", type=Path, metavar="RUN_DIR", help="the run's folder (the one that holds run.mcap)")
    o.add_argument("--out", type=Path, default=None, metavar="FILE.mcap",
                   help="the trace to write (default: RUN_DIR/osi_groundtruth.mcap; replaced if it exists)")
    o.set_defaults(func=_cmd_osi)


def _cmd_vcan_run(args: argparse.Namespace) -> int:
    from rig.vcan_vm import EXIT_VM_ERROR, VcanVmError, vcan_run
    command = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not command:
        print("rig vcan-run: give the command after --: rig vcan-run -- CMD ARGS...", file=sys.stderr)
        return 2
    try:
        return vcan_run(command, timeout_s=args.timeout, mem=args.mem)
    except VcanVmError as exc:
        print(f"rig vcan-run: {exc}", file=sys.stderr)
        return EXIT_VM_ERROR


def _add_vcan_run_parser(sub) -> None:
    v = sub.add_parser("vcan-run", help="run a command inside a User-Mode Linux kernel with SocketCAN vcan0 up",
                       description="Boot Debian's user-mode-linux kernel (linux.uml) with the host's files as its "
                                   "root, load the CAN modules, bring up vcan0 and run CMD there in this folder "
                                   "with this environment; its output streams here. Exit code: CMD's, 124 on "
                                   "--timeout, 125 when the kernel or its set-up failed.")
    v.add_argument("--timeout", type=float, default=1800.0, metavar="S",
                   help="kill the kernel after S seconds of wall time, boot included (default 1800)")
    v.add_argument("--mem", default="3G", help="the kernel's memory (default 3G)")
    v.add_argument("cmd", nargs=argparse.REMAINDER, metavar="-- CMD ARGS...", help="the command to run inside")
    v.set_defaults(func=_cmd_vcan_run)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rig", description="Vehicle HIL / VVE co-simulation rig")
    ap.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_up_parser(sub)
    _add_run_set_parsers(sub)
    _add_learning_parsers(sub)
    _add_gnss_play_parser(sub)
    _add_vcan_run_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    use_in_this_process()   # the rig's bytecode cache where PYTHONDONTWRITEBYTECODE turns Python's off
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:
        # `rig scenarios | head`: the reader left; say nothing more (Python's documented recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
