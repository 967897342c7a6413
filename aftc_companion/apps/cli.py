"""The ``aftc`` command line: an edge that uses both the core and the shim.

Sub-commands::

    aftc simulate   one seeded scenario in process (the contract in docs/simulate.md)
    aftc bench      speed benchmarks (prints what it measured)
    aftc warm-up    compile and cache everything before anything flies (after an install)
    aftc run        the companion daemon over MAVLink (docs/daemon.md)
    aftc sitl       the simulated vehicle as a PX4-like MAVLink vehicle (docs/mavlink.md)
    aftc demo       vehicle and daemon as processes over UDP, with a fault (docs/daemon.md)
    aftc replay     a real flight log through the daemon's assembler and diagnoser
    aftc report     PNG figures and a Markdown page from the others' JSON and traces (docs/report.md)
    aftc optimize   the forests' hyperparameters by SSA and LSSA (docs/optimize.md)

Bad arguments get a one-line error naming the argument and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from aftc_companion.io.argparsing import EXIT_USAGE, FAULT_HELP, OneLineParser, arg_type, bounded, parse_gust, parse_reference

__all__ = ["main", "build_parser"]


def _parse_fault(text: str):
    from aftc_companion.core.faults import parse_fault

    return parse_fault(text)


def _parse_reference(text: str):
    """``DEG@T,DEG@T...`` within the scenario runner's 3600 s."""
    return parse_reference(text, max_t_s=3600.0)


def _parse_gust(text: str):
    """``NM@T`` within the scenario runner's 3600 s."""
    return parse_gust(text, max_t_s=3600.0)


def _parse_methods(text: str):
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in methods if m not in ("paper", "contrast", "ours")]
    if bad or not methods:
        raise ValueError(f"methods are paper, contrast, ours; got {text!r}")
    return methods


def _add_profile_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", choices=("paper", "px4"), default="paper", help="sensing profile: paper (the reproduction's 1 kHz white-noise pitch, default) or px4 (an attitude estimate streamed as PX4 does, no applied control)")
    parser.add_argument("--rate-hz", type=bounded(50.0, 1000.0, "rate-hz"), default=None, metavar="HZ", help="rate of the attitude and IMU streams (px4 profile: 50-1000, default 250)")


def _add_simulate(sim: argparse.ArgumentParser) -> None:
    sim.add_argument("--controller", choices=("pftc", "aftc"), default="pftc", help="pftc: LADRC alone (default); aftc: with diagnosis and compensation")
    sim.add_argument("--fault", action="append", default=[], type=arg_type(_parse_fault, "fault"), metavar="[SENSOR=]KIND:SIZE@T", help=FAULT_HELP)
    sim.add_argument("--reference", type=arg_type(_parse_reference, "reference"), default=None, metavar="DEG@T,DEG@T...", help="pitch reference steps (default 10@0,8@2)")
    sim.add_argument("--roll-reference", type=arg_type(_parse_reference, "roll-reference"), default=None, metavar="DEG@T,DEG@T...", help="roll reference steps (px4 profile; default none: roll held at 0)")
    sim.add_argument("--gust", action="append", default=[], type=arg_type(_parse_gust, "gust"), metavar="NM@T", help="pitch moment step from T on (Fig. 5b: 0.01@1.5); repeatable")
    sim.add_argument("--duration", type=bounded(0.05, 3600.0, "duration"), default=3.0, metavar="S", help="run length in seconds (default 3)")
    sim.add_argument("--seed", type=bounded(0, 2**63 - 1, "seed", int), default=0, metavar="N", help="seed of model perturbation and noise (default 0)")
    sim.add_argument("--uncertainty", type=bounded(0.0, 0.49, "uncertainty"), default=None, metavar="FRACTION", help="model parameter uncertainty (default 0.10, paper Sec. 4)")
    sim.add_argument("--noise-scale", type=bounded(0.0, 100.0, "noise-scale"), default=1.0, metavar="X", help="scale every IMU noise figure (default 1; 0 = noise-free)")
    sim.add_argument("--method", choices=("ours", "paper", "contrast"), default="ours", help="with --controller aftc: ours (default), the paper's method, or the paper's sliding-window contrast")
    _add_profile_arguments(sim)
    sim.add_argument("--imus", type=bounded(1, 3, "imus", int), default=None, metavar="N", help="IMUs of the px4 profile's vehicle, 1-3 (default 2, as on Pixhawk-class boards; the paper profile has 1)")
    sim.add_argument("--endurance-flight", type=bounded(0, 99_999, "endurance-flight", int), default=None, metavar="I",
                     help="fly flight I of the endurance suite alone (its manoeuvres, gusts, fault, seed and envelope; not with --reference, --roll-reference, --fault, --gust or --seed)")
    sim.add_argument("--json", metavar="PATH", help="write the result document (- for stdout)")
    sim.add_argument("--trace", metavar="PATH", help="write the per-step trace (.csv, or .npz)")


def _add_evaluate(ev: argparse.ArgumentParser) -> None:
    ev.add_argument("--suite", choices=("paper", "holdout", "holdout-imu", "harm", "monte-carlo", "endurance"), default="paper", help="paper: the paper's setup; holdout: our own random held-out scenarios; holdout-imu: IMU faults on every channel with one and three IMUs, ours beside PX4's own checks (docs/px4.md); harm: real-time flights as processes, perturbed, against the same flights without a companion (docs/robustness.md); monte-carlo: the paper's Fig. 9 campaign, 2950 runs a method and setup (docs/campaigns.md); endurance: long flights across the envelope, false alarms per flight hour (docs/robustness.md)")
    ev.add_argument("--hours", type=bounded(0.001, 8000.0, "hours"), default=None, metavar="H", help="endurance: flight hours to fly (default 1)")
    ev.add_argument("--flight-s", type=bounded(60.0, 3600.0, "flight-s"), default=None, metavar="S", help="endurance: length of each flight (default 300)")
    ev.add_argument("--imus", type=bounded(1, 3, "imus", int), default=None, metavar="N", help="endurance: IMUs of the px4 profile's vehicle, 1-3 (default 2); holdout-imu: only this many (default 1 and 3)")
    ev.add_argument("--rows", metavar="PATH", default=None, help="endurance: append each flight's row to this JSON-lines file as it lands; the campaign's flights already in it are not flown again (an interrupted campaign resumes)")
    ev.add_argument("--dask-scaling", action="store_true", help="endurance: fly --hours on a Dask LocalCluster of 1 and then 2 workers and print the speed-up (the distributed extra)")
    ev.add_argument("--runs", type=bounded(1, 10000, "runs", int), default=None, metavar="N", help="noise seeds per fault size (paper, default 100; monte-carlo, default 5, at most 100), runs per class (holdout, default 100; holdout-imu, default 40) or flights (harm, default 210)")
    # campaigns (docs/campaigns.md)
    ev.add_argument("--scheduler", default=None, metavar="ADDRESS", help="run the suite's cases on the Dask cluster at this scheduler (tcp://HOST:8786; the distributed extra); not with harm")
    ev.add_argument("--setup", choices=("paper", "random", "both"), default=None, help="monte-carlo: Sec. 4's flight with faults at 1.5 s, random maneuvers and gusts with faults during maneuvers, or both (default)")
    ev.add_argument("--stride", type=bounded(1, 295, "stride", int), default=None, metavar="K", help="monte-carlo: every K-th fault size only (a quicker look; default 1, all 295)")
    ev.add_argument("--settle-runs", type=bounded(1, 10000, "settle-runs", int), default=20, metavar="N", help="seeds per AFTC settling scenario (default 20)")
    ev.add_argument("--workers", type=bounded(1, 64, "workers", int), default=None, metavar="N", help="worker processes (default: all cores)")
    ev.add_argument("--methods", type=arg_type(_parse_methods, "methods"), default=None, metavar="M,M", help="subset of paper,contrast,ours (default: all three for paper, ours for holdout)")
    ev.add_argument("--json", metavar="PATH", help="write rows and summary as JSON")
    _add_profile_arguments(ev)


def _add_train(tr: argparse.ArgumentParser) -> None:
    tr.add_argument("--out", required=True, metavar="DIR", help="output directory (the shipped models/ only with --overwrite-shipped)")
    tr.add_argument("--overwrite-shipped", action="store_true", help="allow --out to be the shipped models/ directory (rebuilding them)")
    tr.add_argument("--config", metavar="FILE", help="training configuration (TOML; default the shipped models/training.toml)")
    tr.add_argument("--seed", type=bounded(0, 2**31 - 1, "seed", int), default=None, metavar="N", help="training seed (default the configuration's, 0)")
    tr.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None, help="progress bars on stderr (default: only on a terminal)")
    tr.add_argument("--workers", type=bounded(1, 64, "workers", int), default=1, metavar="N", help="worker processes for the training data's simulated runs (default 1: in process); the same bytes")
    tr.add_argument("--scheduler", default=None, metavar="ADDRESS", help="fly the training data's runs on the Dask cluster at this scheduler (tcp://HOST:8786; the distributed extra); the forests are fitted here")


def _add_optimize(opt: argparse.ArgumentParser) -> None:
    from aftc_companion.research.optimize_cli import add_optimize_arguments

    add_optimize_arguments(opt)


def _add_bench(bench: argparse.ArgumentParser) -> None:
    bench.add_argument("suite", choices=("all", "decision", "diagnoser", "daemon", "sim", "models", "suite", "cli"), nargs="?", default="all", help="one section (default all)")
    bench.add_argument("--quick", action="store_true", help="shorter runs (CI): fails only on errors, never on timings")
    bench.add_argument("--json", metavar="PATH", help="write every figure as JSON")
    bench.add_argument("--profile", action="store_true", help="with diagnoser: a pyinstrument profile of the 1 kHz per-sample path")
    bench.add_argument("--batch", type=bounded(1, 4096, "batch", int), default=256, metavar="N", help="sim: batch size (default 256)")
    bench.add_argument("--repeat", type=bounded(1, 1000, "repeat", int), default=20, metavar="N", help="sim: repetitions of the single run (default 20)")
    bench.add_argument("--duration", type=bounded(1.0, 3600.0, "duration"), default=None, metavar="S", help="daemon: seconds of real-time flight per rate (default 60; --quick 5)")
    bench.add_argument("--rate-hz", type=bounded(50.0, 1000.0, "rate-hz"), default=None, metavar="HZ", help="daemon: the px4 run's stream rate (50-1000, default 250)")
    bench.add_argument("--cpu-quota", type=bounded(0.001, 1.0, "cpu-quota"), default=None, metavar="SHARE", help="daemon: run the daemon as a slow computer, under a CPU quota of SHARE of one core (a cgroup's CPU bandwidth; root; skipped with a reason where the kernel offers none)")
    bench.add_argument("--quota-period-ms", type=bounded(1.0, 1000.0, "quota-period-ms"), default=None, metavar="MS", help="with --cpu-quota: the quota's period (default 10 ms, longer below a share of 0.1 so the quota is the kernel's least, 1 ms); a throttled daemon stalls up to period x (1 - SHARE)")
    bench.add_argument("--quota-runs", action="store_true", help="daemon: add the goal table's slow computers (px4 250 Hz under 0.10, paper 1 kHz under 0.25) to the free runs (the full bench does)")


def _add_run(run: argparse.ArgumentParser) -> None:
    from aftc_companion.apps.daemon import add_run_arguments

    add_run_arguments(run)


def _add_sitl(sitl: argparse.ArgumentParser) -> None:
    from sitl_shim.mavlink.cli import add_sitl_arguments

    add_sitl_arguments(sitl)


def _add_demo(demo: argparse.ArgumentParser) -> None:
    from aftc_companion.apps.demo import add_demo_arguments

    add_demo_arguments(demo)


def _add_replay(rep: argparse.ArgumentParser) -> None:
    from aftc_companion.apps.replay import add_replay_arguments

    add_replay_arguments(rep)


def _add_report(report: argparse.ArgumentParser) -> None:
    from aftc_companion.research.report import add_report_arguments

    add_report_arguments(report)


def _add_monitor(mon: argparse.ArgumentParser) -> None:
    from aftc_companion.apps.monitor import add_monitor_arguments

    add_monitor_arguments(mon)


def _add_warmup(w: argparse.ArgumentParser) -> None:
    w.add_argument("--models-dir", metavar="DIR", default=None, help="the models whose forests' arrays to cache (default the shipped ones, or $AFTC_MODELS_DIR)")
    w.add_argument("--jit-only", action="store_true", help="only fill numba's caches and the forests' arrays; no ahead-of-time build")
    w.add_argument("--require-aot", action="store_true", help="exit 1 unless the kernels were built ahead of time and checked (the Makefile's set-up)")


#: Every sub-command: (name, help, description, the function adding its arguments). Only the
#: command run has its arguments built (and their modules imported): ``aftc --help`` and
#: ``aftc run`` import neither the simulator nor the research code.
COMMANDS: tuple[tuple[str, str, str, Callable[[argparse.ArgumentParser], None]], ...] = (
    ("simulate", "run one seeded fault scenario in process", "Run one seeded scenario of the simulated quadrotor (paper Sec. 4 defaults).", _add_simulate),
    ("evaluate", "reproduce the paper's tables, ours beside theirs", "Reproduce the paper's Tables 3-8 and Fig. 10-13 (docs/evaluation.md).", _add_evaluate),
    ("train", "train the shipped models", "Train the default models from a configuration (default the committed models/training.toml) into a directory; the same configuration and seed give the same bytes (docs/diagnosis.md).", _add_train),
    ("optimize", "forest hyperparameters by the sparrow searches SSA and LSSA (Table 2, Fig. 8)", "Search Table 2's forests' trees and max_features by the vanilla sparrow search and the improved one (LSSA, paper Sec. 3.2.2); print the optima beside Table 2's and compare the curves (docs/optimize.md).", _add_optimize),
    ("bench", "speed and size, each beside a baseline (prints what it measured)", "Benchmarks: decision, Diagnoser.update, the daemon over UDP, the simulator, models, the paper suite's pool, the CLI; each figure beside its baseline and goal (docs/evaluation.md).", _add_bench),
    ("warm-up", "compile and cache everything before anything flies (after an install)", "Build the core's kernels ahead of time and check them against numba's JIT, fill numba's caches for the vehicle and the research code, cache the forests' arrays (docs/evaluation.md).", _add_warmup),
    ("run", "the companion daemon over MAVLink", "The AFTC companion daemon: diagnose pitch-sensor faults over MAVLink (docs/daemon.md).", _add_run),
    ("sitl", "the simulated vehicle over MAVLink", "The simulated quadrotor as a PX4-like MAVLink vehicle (docs/mavlink.md).", _add_sitl),
    ("demo", "vehicle and daemon over UDP with a fault", "Start the simulated vehicle and the daemon as processes over UDP on PX4's ports, inject a fault, report (docs/daemon.md).", _add_demo),
    ("replay", "a real flight log through the daemon's diagnosis", "Replay a PX4 ULog or a MAVLink .tlog through the daemon's assembler and diagnoser at the log's timing (docs/replay.md).", _add_replay),
    ("report", "PNG figures and a Markdown page from runs' JSON and traces", "Figures in the manner of the paper from the outputs of aftc simulate, evaluate, replay and demo, and report.md embedding them (docs/report.md).", _add_report),
    ("monitor", "live ground-station dashboard of the companion's reports", "Watch every vehicle on a ground-station link: the companion's state, faults, measured against corrected pitch, events (docs/monitor.md).", _add_monitor),
)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``aftc`` parser with every sub-command's arguments, or (``only``) just that one's."""
    parser = OneLineParser(prog="aftc", description="Sensor-fault-tolerant attitude companion for quadrotors.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name, help_, description, add in COMMANDS:
        p = sub.add_parser(name, help=help_, description=description)
        if only is None or only == name:
            add(p)
    return parser


def _evaluate(args: argparse.Namespace) -> int:
    if args.suite == "harm":
        from aftc_companion.research.harm import run_harm_suite

        doc = run_harm_suite(runs=args.runs or 210, json_rows=Path(args.json) if args.json else None)
        return 0 if all(r["ok"] for r in doc["rows"]) else 1
    if args.suite == "endurance":
        from aftc_companion.research.endurance import FLIGHT_S, run_endurance_suite

        if args.dask_scaling:
            from aftc_companion.research.endurance import run_dask_scaling

            doc = run_dask_scaling(args.hours or 0.5, profile=args.profile, rate_hz=args.rate_hz, imus=args.imus, flight_s=args.flight_s or FLIGHT_S)
        else:
            doc = run_endurance_suite(args.hours or 1.0, profile=args.profile, rate_hz=args.rate_hz, imus=args.imus, workers=args.workers, scheduler=args.scheduler, flight_s=args.flight_s or FLIGHT_S,
                                      rows=Path(args.rows) if args.rows else None)
    elif args.suite == "monte-carlo":
        from aftc_companion.research.montecarlo import SETUPS, run_monte_carlo

        setups = SETUPS if args.setup in (None, "both") else (args.setup,)
        doc = run_monte_carlo(runs=args.runs or 5, workers=args.workers, methods=args.methods or ("paper", "ours"), setups=setups, scheduler=args.scheduler, stride=args.stride or 1)
    elif args.suite == "holdout-imu":
        from aftc_companion.research.holdout_imu import run_holdout_imu_suite

        doc = run_holdout_imu_suite(runs=args.runs or 40, workers=args.workers, imus=(args.imus,) if args.imus else (1, 3), scheduler=args.scheduler)
    elif args.suite == "holdout":
        from aftc_companion.research.holdout import run_holdout_suite

        doc = run_holdout_suite(runs=args.runs or 100, workers=args.workers, methods=args.methods or ("ours",), profile=args.profile, rate_hz=args.rate_hz, scheduler=args.scheduler)
    else:
        from aftc_companion.core.diagnosis import METHODS
        from aftc_companion.research.evaluate import run_paper_suite

        doc = run_paper_suite(runs=args.runs or 100, settle_runs=args.settle_runs, workers=args.workers, methods=args.methods or (METHODS if args.profile == "paper" else ("ours",)), profile=args.profile, rate_hz=args.rate_hz, scheduler=args.scheduler)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2, default=str)
            fh.write("\n")
    return 0


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:  # argparse keeps the subcommands' parsers on this action
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[name]
    return parser


def _check(sub: argparse.ArgumentParser, args: argparse.Namespace, extra: list[str]) -> None:
    """Refuse, before any work, what a subcommand could only fail on at its end: an argument
    it does not know, an output file in a missing or read-only folder, a fault after the end
    of the flight, shipped models about to be overwritten. Errors name the subcommand."""
    from aftc_companion.io.processes import output_path_problem

    if extra:
        sub.error(f"unrecognized arguments: {' '.join(extra)}")
    for opt in ("json", "trace"):
        path = getattr(args, opt, None)
        if path and path != "-" and (problem := output_path_problem(path)):
            sub.error(f"argument --{opt}: {problem}")
    duration = getattr(args, "duration", None)
    faults = getattr(args, "fault", None) or []
    if args.command == "simulate" and args.endurance_flight is not None:
        for opt, given in (("reference", args.reference is not None), ("roll-reference", args.roll_reference is not None), ("fault", bool(args.fault)), ("gust", bool(args.gust)), ("seed", args.seed != 0)):
            if given:
                sub.error(f"argument --{opt}: not with --endurance-flight (the flight brings its own)")
    if args.command in ("simulate", "sitl") and duration is not None and any(f.t_s >= duration for f in faults):
        sub.error(f"argument --fault: every fault must start before --duration ({duration:g} s)")
    if args.command == "evaluate":
        if args.scheduler is not None and args.suite == "harm":
            sub.error("argument --scheduler: the harm suite flies processes in real time on this machine; use it with paper, holdout or monte-carlo")
        for opt in ("setup", "stride"):
            if args.suite != "monte-carlo" and getattr(args, opt) is not None:
                sub.error(f"argument --{opt}: only with --suite monte-carlo")
        if args.dask_scaling and (args.suite != "endurance" or args.scheduler is not None or args.workers is not None):
            sub.error("argument --dask-scaling: only with --suite endurance, and without --scheduler or --workers (it starts its own clusters)")
        if args.rows is not None and (args.suite != "endurance" or args.dask_scaling):
            sub.error("argument --rows: only with --suite endurance (not with --dask-scaling)")
        for opt in ("hours", "flight_s", "imus"):
            if args.suite != "endurance" and getattr(args, opt) is not None and not (opt == "imus" and args.suite == "holdout-imu"):
                sub.error(f"argument --{opt.replace('_', '-')}: only with --suite endurance" + (" or holdout-imu" if opt == "imus" else ""))
        if args.suite == "holdout-imu" and (args.methods is not None or args.rate_hz is not None):
            sub.error("argument --methods/--rate-hz: the holdout-imu suite flies ours at the px4 profile's 250 Hz")
        if args.suite == "endurance" and (args.runs is not None or args.methods is not None):
            sub.error("argument --runs/--methods: the endurance suite flies --hours of ours")
        if args.imus is not None and args.profile != "px4" and args.suite != "holdout-imu":
            sub.error("argument --imus: only with --profile px4 (the paper profile's vehicle has one IMU)")
        if args.suite == "monte-carlo" and args.profile != "paper":
            sub.error("argument --profile: the monte-carlo suite flies the paper's profile only")
        if args.suite == "monte-carlo" and (args.runs or 5) > 100:
            sub.error("argument --runs: the monte-carlo suite takes at most 100 noise seeds per size")
    if args.command == "bench":
        for opt in ("rate_hz", "cpu_quota", "quota_period_ms", "quota_runs"):
            if getattr(args, opt) not in (None, False) and args.suite not in ("daemon", "all"):
                sub.error(f"argument --{opt.replace('_', '-')}: only with the daemon section (or all)")
        if args.quota_period_ms is not None and args.cpu_quota is None:
            sub.error("argument --quota-period-ms: only with --cpu-quota")
        if args.quota_runs and args.cpu_quota is not None:
            sub.error("argument --quota-runs: not with --cpu-quota (which runs both rates under its own share)")
        if args.cpu_quota is not None:
            from aftc_companion.io.cpu_quota import CpuQuota

            try:
                CpuQuota(args.cpu_quota, args.quota_period_ms)
            except ValueError as exc:
                sub.error(f"argument --cpu-quota: {exc}")
    if args.command == "train":
        from aftc_companion.io.models import default_models_dir

        out = Path(args.out)
        if out.exists() and not out.is_dir():
            sub.error(f"argument --out: {out} is not a directory")
        if out.resolve() == default_models_dir().resolve() and not args.overwrite_shipped:
            sub.error(f"argument --out: {out} holds the shipped models; add --overwrite-shipped to rebuild them")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=command if command in {c[0] for c in COMMANDS} else "")
    args, extra = parser.parse_known_args(argv)
    _check(_subparser(parser, args.command), args, extra)
    from aftc_companion.core.errors import ModelArtifactError

    try:
        if args.command == "simulate":
            from aftc_companion.research.simulate import run_simulate

            return run_simulate(args)
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "train":
            from aftc_companion.research.training import load_training_config, train_default_models

            try:
                config = load_training_config(args.config)
            except ValueError as exc:
                _subparser(parser, "train").error(f"argument --config: {exc}")
            train_default_models(args.out, config, seed=args.seed, progress=args.progress, workers=args.workers, scheduler=args.scheduler)
            return 0
        if args.command == "optimize":
            from aftc_companion.research.optimize_cli import run_optimize_command

            return run_optimize_command(args, _subparser(parser, "optimize").error)
        if args.command == "warm-up":
            from aftc_companion.research.warmup import run_warmup

            return run_warmup(args)
        if args.command == "bench":
            from aftc_companion.research.bench import run_bench

            return run_bench(args)
        if args.command == "run":
            from aftc_companion.apps.daemon import run_daemon

            args.prog = "aftc run"
            return run_daemon(args)
        if args.command == "sitl":
            from sitl_shim.mavlink.cli import run_sitl

            args.prog = "aftc sitl"
            return run_sitl(args)
        if args.command == "replay":
            from aftc_companion.apps.replay import run_replay

            args.prog = "aftc replay"
            return run_replay(args)
        if args.command == "report":
            from aftc_companion.apps.replay import replay_again
            from aftc_companion.research.report import run_report

            args.prog = "aftc report"
            return run_report(args, replayer=replay_again)
        if args.command == "monitor":
            from aftc_companion.apps.monitor import run_monitor

            args.prog = "aftc monitor"
            return run_monitor(args)
        if args.command == "demo":
            from aftc_companion.apps.demo import run_demo

            args.prog = "aftc demo"
            return run_demo(args)
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except ModelArtifactError as exc:  # a missing, corrupt or foreign model file: one line
        print(f"aftc {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        from aftc_companion.research.jobs import CampaignError

        if not isinstance(exc, CampaignError):  # no distributed, no scheduler there: one line
            raise
        print(f"aftc {args.command}: error: {exc}", file=sys.stderr)
        return 1
    parser.error(f"unknown command {args.command!r}")
    return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
