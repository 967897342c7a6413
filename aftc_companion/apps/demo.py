"""``aftc demo``: the simulated vehicle and the companion daemon as processes over UDP.

An app: it imports the core and ``aftc_companion.io``, and starts the two processes by
module name through :func:`aftc_companion.io.processes.start_pair`: the companion
(``python -m aftc_companion.apps.daemon``, ``udpin://127.0.0.1:14540``) and the vehicle
(``python -m sitl_shim.mavlink``: onboard link 14580 -> 14540, GCS link -> 14550, PX4
SITL's ports, so QGroundControl or MAVProxy on 14550 can watch), with a scripted fault.
Then it prints what happened, read from the two summary JSON files the processes write
at exit (never from their text output): the vehicle's counters, the faults it went
through and its metrics (``docs/mavlink.md``), and the daemon's decisions and counters
(``docs/daemon.md``).

Real time by default (about 15 s, long enough to watch on a ground station);
``--lockstep`` (once ``--fast``) runs lockstep as fast as the machine allows. Child processes
are always reaped, on Ctrl-C too. The verdict is computed from what happened
(:func:`report`): exit code 0 when every fault the vehicle went through was detected as its
class after its onset, nothing was detected before it, the vehicle ended compensated and it
flew on the companion's pitch; 1 otherwise (or when a child failed).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from aftc_companion.core.faults import FaultSpec, parse_fault
from aftc_companion.io.argparsing import EXIT_USAGE, arg_type, bounded, parse_reference
from aftc_companion.io.processes import LOCALHOST, ProcessPair, read_summary, sitl_summary_line, start_pair

__all__ = ["add_demo_arguments", "run_demo", "report", "Verdict", "DEFAULT_FAULT", "DEFAULT_DURATION_S"]

EXIT_OK = 0
EXIT_NOT_DETECTED = 1
EXIT_INTERRUPTED = 130

#: The paper's reference fault (Fig. 10a: a 2 deg hard-over), a few seconds into the flight.
DEFAULT_FAULT = "hard_over:2@5"
DEFAULT_DURATION_S = 15.0
ONSET_TOLERANCE_S = 1e-9  # a decision stamped at the onset counts as after it
#: Compensated: the vehicle's steady-state error (true against commanded pitch) below this (deg).
COMPENSATED_SSE_DEG = 0.3
#: Least share of the vehicle's steps flown on the companion's pitch for a pass.
MIN_FLOWN_SHARE = 0.9


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``aftc demo`` options to ``parser``."""
    parser.add_argument("--fault", action="append", default=[], type=arg_type(parse_fault, "fault"), metavar="[SENSOR=]KIND:SIZE@T", help=f"fault to inject, as aftc simulate; repeatable (default {DEFAULT_FAULT}: the paper's 2 deg hard-over)")
    parser.add_argument("--reference", type=arg_type(parse_reference, "reference"), default=None, metavar="DEG@T,DEG@T...", help="pitch reference steps (default the paper's 10@0,8@2)")
    parser.add_argument("--duration", type=bounded(0.5, 3600, "duration"), default=DEFAULT_DURATION_S, metavar="S", help=f"simulated seconds to fly (default {DEFAULT_DURATION_S:g})")
    parser.add_argument("--lockstep", "--fast", dest="lockstep", action="store_true", help="lockstep: the vehicle waits for each correction, as fast as the machine allows (default: real time; --fast is the old name)")
    parser.add_argument("--seed", type=bounded(0, 2**63 - 1, "seed", int), default=0, metavar="N", help="seed of model perturbation and noise (default 0)")
    parser.add_argument("--method", choices=("ours", "paper", "contrast"), default="ours", help="diagnosis method of the daemon (default ours)")
    parser.add_argument("--gcs-port", type=bounded(1, 65535, "gcs-port", int), default=14550, metavar="PORT", help="where the vehicle's GCS link sends (default 14550: QGroundControl, MAVProxy)")
    parser.add_argument("--gcs-local-port", type=bounded(0, 65535, "gcs-local-port", int), default=18570, metavar="PORT", help="the vehicle's GCS link local port (default 18570)")
    parser.add_argument("--onboard-port", type=bounded(1, 65535, "onboard-port", int), default=14540, metavar="PORT", help="the daemon's port (default 14540)")
    parser.add_argument("--onboard-local-port", type=bounded(0, 65535, "onboard-local-port", int), default=14580, metavar="PORT", help="the vehicle's onboard link local port (default 14580)")
    parser.add_argument("--profile", choices=("paper", "px4"), default="paper", help="the vehicle's sensing: paper (1 kHz, default) or px4 (an attitude estimate streamed as PX4 does: 250 Hz, no ACTUATOR_CONTROL_TARGET)")
    parser.add_argument("--rate-hz", type=bounded(50.0, 1000.0, "rate-hz"), default=None, metavar="HZ", help="px4 profile: the attitude and IMU stream rate (default 250)")
    parser.add_argument("--imus", type=bounded(1, 3, "imus", int), default=None, metavar="N", help="px4 profile: the vehicle's IMUs, 1-3 (default 2); a fault of imuN.CHANNEL needs that IMU")
    parser.add_argument("--imu-failover", action="store_true", help="px4 profile: the daemon's opt-in IMU failover (imu_failover): an IMU the vote names as failed is disabled by its priority parameter, and the verdict asks that the vehicle left it")
    parser.add_argument("--workdir", metavar="DIR", default=None, help="keep the trace, summaries and tlog here (default: a temporary directory, removed)")
    parser.add_argument("--quiet", action="store_true", help="do not echo the children's log lines")
    parser.add_argument("--cpu-quota", type=bounded(0.01, 1.0, "cpu-quota"), default=None, metavar="SHARE", help="run the companion as on a slower computer: under a CPU quota of SHARE of one core (a cgroup's CPU bandwidth, docs/evaluation.md; root; a one-line error where the kernel offers none)")
    parser.add_argument("--no-signing", dest="signing", action="store_false", help="run the onboard link unsigned (default: MAVLink 2 signing with a fresh random key in the workdir)")


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo from parsed :func:`add_demo_arguments` options; returns the exit code."""
    prog = getattr(args, "prog", None) or "aftc demo"
    faults = list(args.fault) if args.fault else [parse_fault(DEFAULT_FAULT)]
    if any(f.t_s >= args.duration for f in faults):
        print(f"{prog}: error: argument --fault: every fault must start before --duration ({args.duration:g} s)", file=sys.stderr)
        return EXIT_USAGE
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="aftc-demo-"))
    workdir.mkdir(parents=True, exist_ok=True)
    vehicle_args = ["--duration", f"{args.duration:g}", "--seed", str(args.seed), "--log-level", "warning"]
    vehicle_args += ["--lockstep", "--lockstep-timeout-ms", "5000"] if args.lockstep else []
    vehicle_args += ["--profile", args.profile] + (["--rate-hz", f"{args.rate_hz:g}"] if args.rate_hz is not None else [])
    imus = getattr(args, "imus", None)
    failover = getattr(args, "imu_failover", False)
    if (imus is not None or failover) and args.profile != "px4":
        print(f"{prog}: error: argument {'--imus' if imus is not None else '--imu-failover'}: the px4 profile only (--profile px4)", file=sys.stderr)
        return EXIT_USAGE
    if imus is not None:
        vehicle_args += ["--imus", str(imus)]
    for f in faults:
        vehicle_args += ["--fault", f.text()]
    if args.reference is not None:
        vehicle_args += ["--reference", ",".join(f"{math.degrees(r):.9g}@{t:g}" for t, r in args.reference)]
    daemon_args = ["--method", args.method, "--tlog", str(workdir / "companion.tlog"), "--log-level", "info"] + (["--imu-failover"] if failover else [])
    signing = getattr(args, "signing", True)
    if signing:  # a fresh key for this flight, readable by this user only
        key_path = workdir / "signing.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(os.urandom(32))
        vehicle_args += ["--signing-key-file", str(key_path)]
        daemon_args += ["--signing-key-file", str(key_path)]
    mode = "lockstep" if args.lockstep else "real time"
    mode += ", onboard link signed (MAVLink 2)" if signing else ", onboard link unsigned"
    quota = getattr(args, "cpu_quota", None)
    if quota is not None:
        from aftc_companion.io.cpu_quota import quota_unavailable_reason

        why = quota_unavailable_reason()
        if why is not None:
            print(f"{prog}: error: argument --cpu-quota: {why}", file=sys.stderr)
            return EXIT_USAGE
        mode += f", the companion under a CPU quota of {100 * quota:g} % of one core"
    print(f"aftc demo: vehicle and companion over UDP, {mode}, {args.duration:g} s, faults: {', '.join(f.text() for f in faults)}")
    print(f"  vehicle GCS link -> udp {LOCALHOST}:{args.gcs_port} (QGroundControl / MAVProxy --master=udpin:{LOCALHOST}:{args.gcs_port}); "
          f"onboard {LOCALHOST}:{args.onboard_local_port} -> companion {LOCALHOST}:{args.onboard_port}", flush=True)
    pair: ProcessPair | None = None
    previous = _sigterm_as_interrupt()
    try:
        pair = start_pair(
            workdir, vehicle_args=vehicle_args, daemon_args=daemon_args,
            onboard_port=args.onboard_port, onboard_local_port=args.onboard_local_port,
            gcs_port=args.gcs_port, gcs_local_port=args.gcs_local_port, echo=not args.quiet, daemon_cpu_quota=quota,
        )
        budget = (args.duration * 20 if args.lockstep else args.duration * 1.5) + 30.0
        code = pair.vehicle.wait(budget)
        if code != 0:
            print(f"{prog}: error: the vehicle exited with code {code}: {' / '.join(pair.vehicle.lines[-3:])}", file=sys.stderr)
            return EXIT_NOT_DETECTED
        dcode = pair.daemon.stop(signal.SIGTERM)
        if dcode != 0:
            print(f"{prog}: error: the companion exited with code {dcode}: {' / '.join(pair.daemon.lines[-3:])}", file=sys.stderr)
            return EXIT_NOT_DETECTED
        vehicle = read_summary(pair.vehicle_summary_path, "vehicle")
        daemon = read_summary(pair.daemon_summary_path, "companion")
        print()
        verdict = report(vehicle, daemon, failover=failover)
        if args.workdir:
            print(f"files:     {pair.trace_path}, {pair.vehicle_summary_path}, {pair.daemon_summary_path}, {workdir / 'companion.tlog'}")
        print("result:    " + verdict.line)
        return EXIT_OK if verdict else EXIT_NOT_DETECTED
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted, stopping the vehicle and the companion", file=sys.stderr)
        return EXIT_INTERRUPTED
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


def _fmt(v: float | None, unit: str, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}{unit}"


def _judge_failover(imu: int, ds: Mapping, vehicle: Mapping, out: TextIO) -> list[str]:
    """The failover of IMU ``imu``: the daemon's request confirmed, and the vehicle's voter off it."""
    reqs = [r for r in ds.get("imu_failovers", []) if r["imu"] == imu]
    if not reqs:
        print(f"  failover: imu{imu} NOT ASKED to stop", file=out)
        return [f"imu{imu} not disabled"]
    r = reqs[0]
    print(f"  failover: {r['parameter']} 0 asked for the detection at {r['t_s']:.3f} s, {r['outcome']} after {r['tries']} request(s)", file=out)
    moves = [e for e in vehicle.get("imu_events", []) if e["kind"] == "failover" and e["imu"] == imu]
    for e in moves:
        print(f"  vehicle:  its voter left imu{imu}'s {e['sensor']} for imu{e['selected']} at {e['t_s']:.3f} s ({e['reason']})", file=out)
    if r["outcome"] != "confirmed":
        return [f"imu{imu} failover {r['outcome']}"]
    if not moves:
        return [f"the vehicle did not leave imu{imu}"]
    return []


@dataclass(frozen=True)
class Verdict:
    """The demo's verdict, computed from what happened; true when nothing failed."""

    failures: tuple[str, ...]

    def __bool__(self) -> bool:
        return not self.failures

    @property
    def line(self) -> str:
        if not self.failures:
            return "every fault detected, identified and compensated; no false detection; flown on the companion"
        return "FAILED (exit 1): " + "; ".join(self.failures)


def report(vehicle: Mapping, daemon: Mapping, out: TextIO | None = None, *, failover: bool = False) -> Verdict:
    """Print what happened from the vehicle's and the daemon's summary JSON, and judge it.

    The faults judged are those the vehicle went through (its ``faults``); a run with none
    is not a success. A fault counts as detected by the first decision between its onset
    and the next fault's; an earlier decision is a false detection. The run passes when
    every fault was detected as its class, nothing was detected before the first fault,
    the vehicle ended compensated (steady-state error below
    :data:`COMPENSATED_SSE_DEG` of the true against the commanded pitch, control never
    lost), and at least :data:`MIN_FLOWN_SHARE` of its steps flew on the companion's pitch.
    A fault of an IMU channel must be found on that channel, and of that IMU where the vote
    names one (two IMUs cannot name a bias's); with ``failover`` (the daemon's
    ``imu_failover``), an IMU named failed must have been disabled (confirmed) and the vehicle's
    voter must have left it.
    """
    out = sys.stdout if out is None else out
    failures: list[str] = []
    vs, ds = vehicle["stats"], daemon["stats"]
    detections = list(daemon["detections"])
    print(f"vehicle:   {sitl_summary_line(vs)}", file=out)
    mode = ds.get("mode", "nominal")
    rate = f" at {ds['rate_hz']:.0f} Hz" if ds.get("rate_hz") else ""
    decisions = f", {ds['decisions']} forest decisions" if mode == "nominal" else ""
    print(f"companion: {ds['samples']} samples, {mode} diagnosis{rate}, {ds['corrections_sent']} corrections (quality -1: {ds['corrections_failed']})"
          f"{decisions}, latency max {ds['max_latency_ms']:.2f} ms mean {ds['mean_latency_ms']:.3f} ms", file=out)
    steps = vs["steps"]
    if vs.get("signed_ok") or vs.get("bad_signature") or vs.get("unsigned_refused"):
        print(f"signing:   vehicle took {vs['signed_ok']} signed frames, refused {vs['bad_signature']} badly signed and {vs['unsigned_refused']} unsigned; "
              f"companion took {ds.get('signed_ok', 0)}, refused {ds.get('bad_signature', 0)} and {ds.get('unsigned_refused', 0)}", file=out)
    print(f"firmware:  flew {vs['steps_on_correction']} of {steps} steps on the companion's pitch ({100 * vs['steps_on_correction'] / max(1, steps):.1f} %); "
          f"corrections used {vs['corrections_used']}; lockstep timeouts {vs['lockstep_timeouts']}", file=out)
    ordered = sorted(vehicle["faults"], key=lambda f: f["t_s"])
    if not ordered:
        print("fault:     none went through the vehicle", file=out)
        failures.append("no fault went through the vehicle")
    for i, f in enumerate(ordered):
        t_next = ordered[i + 1]["t_s"] if i + 1 < len(ordered) else math.inf
        hits = [d for d in detections if f["t_s"] - ONSET_TOLERANCE_S <= d["t_s"] < t_next and d["kind"] != "normal"]
        on_imu = f.get("imu") is not None
        right = [d for d in hits if d["kind"] == f["kind"] and (not on_imu or (d.get("sensor") == f["sensor"] and d.get("imu") in (f["imu"], None)))]
        print(f"fault:     {FaultSpec.from_json(f).text()} ({f['source']})", file=out)
        if not hits:
            print("  NOT DETECTED", file=out)
            failures.append(f"{f['kind']} at {f['t_s']:g} s not detected")
            continue
        d = (right or hits)[0]
        size = "" if d.get("size_est") is None else f", size {d['size_est']:.4g}" + (f" (refined {d['size_final']:.4g})" if d.get("size_final") is not None else "")
        print(f"  decision {d['kind']} at {d['t_s']:.3f} s, {1e3 * (d['t_s'] - f['t_s']):.0f} ms after the onset{size}", file=out)
        if on_imu:
            print(f"  of imu{d.get('imu') if d.get('imu') is not None else '?'} {d.get('sensor')}", file=out)
        if not right:
            print(f"  WRONG {'CHANNEL OR CLASS' if on_imu else 'CLASS'}: expected {f['kind']}" + (f" of imu{f['imu']} {f['sensor']}" if on_imu else ""), file=out)
            failures.append(f"{f['kind']} at {f['t_s']:g} s read as {d['kind']}" + (f" of imu{d.get('imu')} {d.get('sensor')}" if on_imu else ""))
        elif on_imu and failover and d.get("imu") is not None:
            failures += _judge_failover(d["imu"], ds, vehicle, out)
    first_onset = ordered[0]["t_s"] if ordered else math.inf
    early = [d for d in detections if d["t_s"] < first_onset - ONSET_TOLERANCE_S]
    for d in early:
        print(f"  early (false) detection: {d['kind']} at {d['t_s']:.3f} s", file=out)
    if early:
        failures.append(f"{len(early)} false detection{'s' if len(early) > 1 else ''} before the fault")
    flown = vs["steps_on_correction"] / steps if steps else 0.0
    if flown < MIN_FLOWN_SHARE:
        failures.append(f"flew {100 * flown:.1f} % of the steps on the companion (at least {100 * MIN_FLOWN_SHARE:.0f} %)")
    m = vehicle.get("metrics")
    if m is None:
        print("metrics:   n/a (the vehicle recorded no trace)", file=out)
        failures.append("compensation not judged: the vehicle recorded no trace")
    else:
        print(f"metrics:   fault effect settled {_fmt(m['fault_effect_settling_s'], ' s')} after the onset (true pitch against the same flight without the fault, 2 % band); "
              f"strict fault settling {_fmt(m['fault_settling_time_s'], ' s')} (set by the 0.08 deg noise jitter, docs/simulate.md)", file=out)
        lost = "no" if m["lost_control_t_s"] is None else f"at {m['lost_control_t_s']:.3f} s"
        print(f"           max error {m['max_abs_error_deg']:.3f} deg, steady-state error {m['steady_state_error_deg']:.3f} deg, lost control {lost}", file=out)
        sse = m["steady_state_error_deg"]
        if sse is None or not sse < COMPENSATED_SSE_DEG:
            failures.append(f"not compensated: steady-state error {_fmt(sse, ' deg')} (below {COMPENSATED_SSE_DEG:g} deg)")
        if m["lost_control_t_s"] is not None:
            failures.append(f"control lost at {m['lost_control_t_s']:.3f} s")
    return Verdict(tuple(failures))
