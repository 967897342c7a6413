"""``aftc demo``: the simulated vehicle and the companion daemon as processes over UDP.

An edge module. It starts ``python -m aftc_companion.apps.daemon`` (the companion,
``udpin://127.0.0.1:14540``) and ``python -m sitl_shim.mavlink.vehicle`` (the
vehicle: onboard link 14580 -> 14540, GCS link -> 14550, PX4 SITL's ports, so
QGroundControl or MAVProxy on 14550 can watch), with a scripted fault, then
prints what happened: the decision (time, class, size), the fault settling from
the vehicle's trace (:func:`sitl_shim.metrics.compute_metrics`), the
corrections the firmware used and the lockstep timeouts.

Real time by default (about 15 s, long enough to watch on a ground station);
``--fast`` runs lockstep as fast as the machine allows. Child processes are
always reaped, on Ctrl-C too. Exit code 0 when every injected fault was
detected as its class after its onset, 1 otherwise (or when a child failed).

:class:`ChildProcess` and :func:`start_pair` are shared with ``aftc bench daemon``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ChildProcess", "ProcessPair", "start_pair", "add_demo_arguments", "run_demo", "DEFAULT_FAULT", "DEFAULT_DURATION_S"]

EXIT_OK = 0
EXIT_NOT_DETECTED = 1
EXIT_USAGE = 2

#: The paper's reference fault (Fig. 10a: a 2 deg hard-over), a few seconds into the flight.
DEFAULT_FAULT = "hard_over:2@5"
DEFAULT_DURATION_S = 15.0
READY_TIMEOUT_S = 60.0  # the daemon loads its forests (a few seconds on a small machine)
EXIT_TIMEOUT_S = 10.0
LOCALHOST = "127.0.0.1"


class ChildProcess:
    """A child Python process whose stdout and stderr lines are collected on threads.

    A waiter thread reaps the child with ``os.wait4`` (so its CPU use is known
    exactly) and signals an event; every wait here is on that event or on a
    condition, never a poll. :meth:`close` always reaps the process (SIGTERM,
    then SIGKILL after a timeout).
    """

    def __init__(self, name: str, argv: Sequence[str], *, echo: bool = False, cwd: str | Path | None = None) -> None:
        self.name = name
        self.lines: list[str] = []  # stderr (the logs)
        self.stdout_lines: list[str] = []
        self.echo = echo
        self.rusage = None
        self.returncode: int | None = None
        self._cond = threading.Condition()
        self._exited = threading.Event()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, *argv], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
        )
        self._threads = [
            threading.Thread(target=self._read, args=(self.proc.stderr, self.lines), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout_lines), daemon=True),
            threading.Thread(target=self._reap, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _read(self, stream, sink: list[str]) -> None:
        for line in stream:
            line = line.rstrip("\n")
            with self._cond:
                sink.append(line)
                self._cond.notify_all()
            if self.echo:
                print(f"{self.name:>9} | {line}", file=sys.stderr, flush=True)
        stream.close()

    def _reap(self) -> None:
        _, status, usage = os.wait4(self.proc.pid, 0)
        with self._cond:
            self.rusage = usage
            self.returncode = self.proc.returncode = os.waitstatus_to_exitcode(status)
            self._exited.set()
            self._cond.notify_all()

    @property
    def running(self) -> bool:
        return not self._exited.is_set()

    def wait_for_line(self, text: str, timeout_s: float) -> str | None:
        """The first stderr line containing ``text``; None when the timeout passes or the process ends first."""

        def found():
            return next((l for l in self.lines if text in l), None)

        with self._cond:
            self._cond.wait_for(lambda: found() is not None or self._exited.is_set(), timeout_s)
            return found()

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to end by itself; TimeoutError if it does not (it keeps running)."""
        if not self._exited.wait(timeout_s):
            raise TimeoutError(f"{self.name} did not exit within {timeout_s:g} s")
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        with self._cond:
            if not self._exited.is_set():
                os.kill(self.proc.pid, sig)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = EXIT_TIMEOUT_S) -> int:
        """Signal the process and wait for it (SIGKILL after ``timeout_s``)."""
        self.send_signal(sig)
        if not self._exited.wait(timeout_s):
            self.send_signal(signal.SIGKILL)
            self._exited.wait()
        return self.returncode  # type: ignore[return-value]

    def close(self) -> None:
        """Reap the process whatever state it is in, and join the reader threads."""
        self.stop()
        for t in self._threads:
            t.join(EXIT_TIMEOUT_S)

    @property
    def cpu_s(self) -> float:
        """User + system CPU seconds of the reaped process (NaN before)."""
        return math.nan if self.rusage is None else self.rusage.ru_utime + self.rusage.ru_stime


@dataclass
class ProcessPair:
    """The daemon and the vehicle processes of one run, and where they write."""

    daemon: ChildProcess
    vehicle: ChildProcess | None
    workdir: Path
    summary_path: Path
    trace_path: Path | None

    def close(self) -> None:
        for child in (self.vehicle, self.daemon):
            if child is not None:
                child.close()


def start_pair(
    workdir: Path,
    *,
    vehicle_args: Sequence[str],
    daemon_args: Sequence[str] = (),
    onboard_port: int = 14540,
    onboard_local_port: int = 14580,
    gcs_port: int = 14550,
    gcs_local_port: int = 18570,
    trace: bool = True,
    wait_ready: bool = True,
    echo: bool = False,
) -> ProcessPair:
    """Start the daemon, wait until it is ready (``wait_ready``), then the vehicle.

    The daemon listens on ``udpin://127.0.0.1:onboard_port``; the vehicle's
    onboard link sends there from ``onboard_local_port``, its GCS link to
    ``gcs_port`` from ``gcs_local_port``. On any failure both are reaped.
    """
    summary = workdir / "summary.json"
    trace_path = workdir / "trace.npz" if trace else None
    daemon = ChildProcess(
        "companion",
        ["-m", "aftc_companion.apps.daemon", "--connection", f"udpin://{LOCALHOST}:{onboard_port}", "--summary-json", str(summary), *daemon_args],
        echo=echo,
    )
    pair = ProcessPair(daemon, None, workdir, summary, trace_path)
    try:
        if wait_ready and daemon.wait_for_line("companion ready", READY_TIMEOUT_S) is None:
            raise RuntimeError(f"the daemon did not get ready: {' / '.join(daemon.lines[-5:]) or 'no output'}")
        argv = [
            "-m", "sitl_shim.mavlink.vehicle",
            "--host", LOCALHOST,
            "--onboard-port", str(onboard_port), "--onboard-local-port", str(onboard_local_port),
            "--gcs-port", str(gcs_port), "--gcs-local-port", str(gcs_local_port),
            *vehicle_args,
        ]
        if trace_path is not None:
            argv += ["--trace", str(trace_path)]
        pair.vehicle = ChildProcess("vehicle", argv, echo=echo)
    except BaseException:
        pair.close()
        raise
    return pair


# --- the demo ---------------------------------------------------------------------------

def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc demo`` options to ``parser``."""
    from aftc_companion.io.argparsing import arg_type, bounded, parse_reference

    from aftc_companion.core.faults import parse_fault

    parser.add_argument("--fault", action="append", default=[], type=arg_type(parse_fault, "fault"), metavar="KIND:SIZE@T", help=f"fault to inject, as aftc simulate; repeatable (default {DEFAULT_FAULT}: the paper's 2 deg hard-over)")
    parser.add_argument("--reference", type=arg_type(parse_reference, "reference"), default=None, metavar="DEG@T,DEG@T...", help="pitch reference steps (default the paper's 10@0,8@2)")
    parser.add_argument("--duration", type=bounded(0.5, 3600, "duration"), default=DEFAULT_DURATION_S, metavar="S", help=f"simulated seconds to fly (default {DEFAULT_DURATION_S:g})")
    parser.add_argument("--fast", action="store_true", help="lockstep, as fast as the machine allows (default: real time)")
    parser.add_argument("--seed", type=bounded(0, 2**63 - 1, "seed", int), default=0, metavar="N", help="seed of model perturbation and noise (default 0)")
    parser.add_argument("--method", choices=("ours", "paper", "contrast"), default="ours", help="diagnosis method of the daemon (default ours)")
    parser.add_argument("--gcs-port", type=bounded(1, 65535, "gcs-port", int), default=14550, metavar="PORT", help="where the vehicle's GCS link sends (default 14550: QGroundControl, MAVProxy)")
    parser.add_argument("--gcs-local-port", type=bounded(0, 65535, "gcs-local-port", int), default=18570, metavar="PORT", help="the vehicle's GCS link local port (default 18570)")
    parser.add_argument("--onboard-port", type=bounded(1, 65535, "onboard-port", int), default=14540, metavar="PORT", help="the daemon's port (default 14540)")
    parser.add_argument("--onboard-local-port", type=bounded(0, 65535, "onboard-local-port", int), default=14580, metavar="PORT", help="the vehicle's onboard link local port (default 14580)")
    parser.add_argument("--workdir", metavar="DIR", default=None, help="keep the trace, summary and tlog here (default: a temporary directory, removed)")
    parser.add_argument("--quiet", action="store_true", help="do not echo the children's log lines")


def _fmt(v: float | None, unit: str, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}{unit}"


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo from parsed :func:`add_demo_arguments` options; returns the exit code."""
    prog = getattr(args, "prog", None) or "aftc demo"
    faults = list(args.fault) if args.fault else [_default_fault()]
    if any(f.t_s >= args.duration for f in faults):
        print(f"{prog}: error: argument --fault: every fault must start before --duration ({args.duration:g} s)", file=sys.stderr)
        return EXIT_USAGE
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="aftc-demo-"))
    workdir.mkdir(parents=True, exist_ok=True)
    vehicle_args = ["--duration", f"{args.duration:g}", "--seed", str(args.seed), "--log-level", "warning"]
    vehicle_args += ["--lockstep", "--lockstep-timeout-ms", "5000"] if args.fast else []
    for f in faults:
        vehicle_args += ["--fault", _fault_arg(f)]
    if args.reference is not None:
        vehicle_args += ["--reference", ",".join(f"{math.degrees(r):.9g}@{t:g}" for t, r in args.reference)]
    daemon_args = ["--method", args.method, "--tlog", str(workdir / "companion.tlog"), "--log-level", "info"]
    mode = "lockstep (--fast)" if args.fast else "real time"
    print(f"aftc demo: vehicle and companion over UDP, {mode}, {args.duration:g} s, faults: {', '.join(_fault_arg(f) for f in faults)}")
    print(f"  vehicle GCS link -> udp {LOCALHOST}:{args.gcs_port} (QGroundControl / MAVProxy --master=udpin:{LOCALHOST}:{args.gcs_port}); "
          f"onboard {LOCALHOST}:{args.onboard_local_port} -> companion {LOCALHOST}:{args.onboard_port}", flush=True)
    pair: ProcessPair | None = None
    previous = _sigterm_as_interrupt()
    try:
        pair = start_pair(
            workdir, vehicle_args=vehicle_args, daemon_args=daemon_args,
            onboard_port=args.onboard_port, onboard_local_port=args.onboard_local_port,
            gcs_port=args.gcs_port, gcs_local_port=args.gcs_local_port, echo=not args.quiet,
        )
        budget = (args.duration * 20 if args.fast else args.duration * 1.5) + 30.0
        code = pair.vehicle.wait(budget)
        if code != 0:
            print(f"{prog}: error: the vehicle exited with code {code}: {' / '.join(pair.vehicle.lines[-3:])}", file=sys.stderr)
            return EXIT_NOT_DETECTED
        dcode = pair.daemon.stop(signal.SIGTERM)
        if dcode != 0:
            print(f"{prog}: error: the companion exited with code {dcode}: {' / '.join(pair.daemon.lines[-3:])}", file=sys.stderr)
            return EXIT_NOT_DETECTED
        return _report(pair, faults, args)
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted, stopping the vehicle and the companion", file=sys.stderr)
        return 130
    except (RuntimeError, TimeoutError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_NOT_DETECTED
    finally:
        if pair is not None:
            pair.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if not args.workdir:
            shutil.rmtree(workdir, ignore_errors=True)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _sigterm_as_interrupt():
    """SIGTERM to the demo ends it like Ctrl-C (children reaped); returns the previous handler."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def _default_fault():
    from aftc_companion.core.faults import parse_fault

    return parse_fault(DEFAULT_FAULT)


def _fault_arg(f) -> str:
    size = f.display_size()
    return f"{f.kind.label}:{'hold' if size is None else format(size, 'g')}@{f.t_s:g}"


def _effect(data, reference, t_f: float, dt: float, args) -> float | None:
    """Fault-effect settling against the same seed flown without the fault (in process, passive)."""
    from sitl_shim import kernel as K
    from sitl_shim.scenario import ReferenceStep, ScenarioConfig, run_scenario

    from aftc_companion.research.evaluate import fault_effect_settling

    cfg = ScenarioConfig(seed=args.seed, duration_s=len(data) * dt, reference=tuple(ReferenceStep(t_s=t, pitch_rad=r) for t, r in reference))
    twin = run_scenario(cfg).trace.data
    n = min(len(twin), len(data))
    max_ref = max(abs(r) for _, r in reference)
    return fault_effect_settling(data[:n, K.T_PITCH_TRUE], twin[:n, K.T_PITCH_TRUE], data[:n, K.T_REF], t_f, dt, max_ref)


def _report(pair: ProcessPair, faults, args) -> int:
    import numpy as np

    from sitl_shim import kernel as K
    from sitl_shim.metrics import compute_metrics
    from sitl_shim.scenario import DEFAULT_REFERENCE

    summary = json.loads(pair.summary_path.read_text(encoding="utf-8"))
    npz = np.load(pair.trace_path)
    data = np.column_stack([npz[name] for name in K.TRACE_NAMES])
    reference = [(r.t_s, r.pitch_rad) for r in DEFAULT_REFERENCE] if args.reference is None else list(args.reference)
    onsets = [f.t_s for f in faults]
    dt = float(data[1, K.T_TIME] - data[0, K.T_TIME]) if len(data) > 1 else 1e-3
    m = compute_metrics(data[:, K.T_TIME], data[:, K.T_PITCH_TRUE], data[:, K.T_REF], data[:, K.T_REF_TD], reference, onsets, dt)
    vline = next((l for l in pair.vehicle.stdout_lines if l.startswith("sitl:")), "")
    print()
    print(f"vehicle:   {vline}")
    stats = summary["stats"]
    print(f"companion: {stats['samples']} samples, {stats['corrections_sent']} corrections (quality -1: {stats['corrections_failed']}), "
          f"{stats['decisions']} decisions, latency max {stats['max_latency_ms']:.2f} ms mean {stats['mean_latency_ms']:.3f} ms")
    used = re.search(r"corrections used (\d+) \(flown (\d+)", vline)
    timeouts = re.search(r"lockstep timeouts (\d+)", vline)
    steps = len(data)
    if used:
        print(f"firmware:  flew {used.group(2)} of {steps} steps on the companion's pitch ({100 * int(used.group(2)) / max(1, steps):.1f} %); "
              f"lockstep timeouts {timeouts.group(1) if timeouts else 'n/a'}")
    ok = True
    ordered = sorted(faults, key=lambda f: f.t_s)
    for i, f in enumerate(ordered):
        t_next = ordered[i + 1].t_s if i + 1 < len(ordered) else math.inf
        hits = [d for d in summary["detections"] if f.t_s - 1e-9 <= d["t_s"] < t_next]
        right = [d for d in hits if d["kind"] == f.kind.label]
        print(f"fault:     {_fault_arg(f)}")
        if not hits:
            print("  NOT DETECTED")
            ok = False
            continue
        d = (right or hits)[0]
        size = "" if d.get("size_est") is None else f", size {d['size_est']:.4g}" + (f" (refined {d['size_final']:.4g})" if d.get("size_final") is not None else "")
        print(f"  decision {d['kind']} at {d['t_s']:.3f} s, {1e3 * (d['t_s'] - f.t_s):.0f} ms after the onset{size}")
        if not right:
            print(f"  WRONG CLASS: expected {f.kind.label}")
            ok = False
    early = [d for d in summary["detections"] if d["t_s"] < ordered[0].t_s - 1e-9]
    for d in early:
        print(f"  early (false) detection: {d['kind']} at {d['t_s']:.3f} s")
    effect = _effect(data, reference, ordered[0].t_s, dt, args)
    print(f"metrics:   fault effect settled {_fmt(effect, ' s')} after the onset (true pitch against the same flight without the fault, 2 % band); "
          f"strict fault settling {_fmt(m.fault_settling_time_s, ' s')} (set by the 0.08 deg noise jitter, docs/simulate.md)")
    print(f"           max error {m.max_abs_error_deg:.3f} deg, steady-state error {m.steady_state_error_deg:.3f} deg, "
          f"lost control {'no' if m.lost_control_t_s is None else f'at {m.lost_control_t_s:.3f} s'}")
    if args.workdir:
        print(f"files:     {pair.trace_path}, {pair.summary_path}, {pair.workdir / 'companion.tlog'}")
    print("result:    " + ("every fault detected and classified" if ok else "FAULT NOT DETECTED (exit 1)"))
    return EXIT_OK if ok else EXIT_NOT_DETECTED
