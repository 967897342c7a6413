"""Benchmarks behind ``aftc bench``: each prints what it measured, nothing is asserted.

``daemon``: the simulated vehicle in real time (1 kHz HIGHRES_IMU, ATTITUDE,
ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET on the onboard link) and the
companion daemon as separate processes over UDP loopback, for ``--duration``
seconds: sample messages sent by the vehicle (4 per step, exact by the
vehicle's contract of rates in simulated time) against those the daemon
received, samples processed, decisions made against the schedule, corrections
sent and used by the vehicle's firmware, latency, and the CPU of each process
(``os.wait4`` resource usage over the process's life, and each one's own
figure over the flight).

``sim``: the scenario runner. The goals it reports against (issue 2): one 3 s
scenario at least 30 x faster than real time; a batch of 256 at least 2000 x
faster than real time in aggregate. Wall time includes everything a caller
pays to get the traces (seeding, noise generation, the compiled loop); the
metrics, computed on first access, are timed on a line of their own, and the
one-off JIT compilation is timed and printed separately.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

__all__ = ["run_bench", "bench_sim", "bench_daemon"]

SINGLE_GOAL_X = 30.0
BATCH_GOAL_X = 2000.0


def bench_sim(batch: int = 256, repeat: int = 20) -> dict:
    """Measure scenario-runner speed; returns the numbers it printed."""
    from aftc_companion.core.faults import parse_fault
    from sitl_shim.scenario import GustStep, ScenarioConfig, run_batch, run_scenario

    base = ScenarioConfig(faults=(parse_fault("hard_over:2@1.5"),), gusts=(GustStep(t_s=1.5, moment_nm=0.01),))
    t0 = time.perf_counter()
    run_scenario(base)
    run_batch([base.model_copy(update={"seed": 1}), base.model_copy(update={"seed": 2})])
    warm_s = time.perf_counter() - t0

    single = []
    for i in range(repeat):
        cfg = base.model_copy(update={"seed": 100 + i})
        t = time.perf_counter()
        run_scenario(cfg)
        single.append(time.perf_counter() - t)
    single_med = statistics.median(single)
    single_x = base.duration_s / single_med

    configs = [base.model_copy(update={"seed": 1000 + i}) for i in range(batch)]
    runs, with_metrics = [], []
    for _ in range(5):
        t = time.perf_counter()
        results = run_batch(configs)
        t1 = time.perf_counter()
        for r in results:
            r.metrics  # noqa: B018 - computed on first access
        runs.append(t1 - t)
        with_metrics.append(time.perf_counter() - t)
    batch_s = min(runs)
    batch_x = batch * base.duration_s / batch_s
    batch_med_x = batch * base.duration_s / statistics.median(runs)
    metrics_x = batch * base.duration_s / min(with_metrics)

    print(f"machine: {os.cpu_count()} cores; JIT compile + first runs: {warm_s:.2f} s (cached after the first call per install)")
    print(f"single 3 s scenario: median {single_med * 1e3:.2f} ms over {repeat} runs -> {single_x:,.0f} x real time (goal >= {SINGLE_GOAL_X:g} x): {'PASS' if single_x >= SINGLE_GOAL_X else 'FAIL'}")
    print(
        f"batch of {batch} x 3 s: best of 5 {batch_s * 1e3:.1f} ms -> {batch_x:,.0f} x real time in aggregate "
        f"(median of 5: {batch_med_x:,.0f} x; goal >= {BATCH_GOAL_X:g} x): {'PASS' if batch_x >= BATCH_GOAL_X else 'FAIL'}"
    )
    print(f"  the same batch and every scenario's metrics: best of 5 {min(with_metrics) * 1e3:.1f} ms -> {metrics_x:,.0f} x real time")
    return {"single_median_s": single_med, "single_x": single_x, "batch_s": batch_s, "batch_x": batch_x, "warmup_s": warm_s}


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def bench_daemon(duration_s: float = 60.0) -> dict:
    """Vehicle and daemon processes over UDP in real time; returns the numbers it printed.

    Both processes' figures come from their summary JSON files (``docs/mavlink.md``,
    ``docs/daemon.md``), the CPU over each process's life from ``os.wait4``.
    """
    import signal
    import tempfile
    from pathlib import Path

    from aftc_companion.io.processes import read_summary, sitl_summary_line, start_pair

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="aftc-bench-") as tmp:
        pair = start_pair(
            Path(tmp), vehicle_args=["--duration", f"{duration_s:g}", "--log-level", "warning"], daemon_args=["--log-level", "info"],  # "companion ready" is an info line
            onboard_port=_free_udp_port(), onboard_local_port=0, gcs_port=_free_udp_port(), gcs_local_port=0, trace=False,
        )
        try:
            t0 = time.monotonic()
            pair.vehicle.wait(duration_s * 2 + 30.0)
            vehicle_life_s = time.monotonic() - t0
            pair.daemon.stop(signal.SIGTERM)
            vehicle = read_summary(pair.vehicle_summary_path, "vehicle")["stats"]
            st = read_summary(pair.daemon_summary_path, "companion")["stats"]
        finally:
            pair.close()
    load_after = os.getloadavg()
    steps, used, flown, overruns = vehicle["steps"], vehicle["corrections_used"], vehicle["steps_on_correction"], vehicle["overruns"]
    vcpu = vehicle["cpu_fraction"]
    received = st["sample_messages"]
    print(f"machine: {os.cpu_count()} cores, load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    print(f"vehicle: {sitl_summary_line(vehicle)}")
    print(f"sample messages: sent {4 * steps} (4 x {steps} steps), received by the daemon {sum(received.values())} "
          + ", ".join(f"{k} {v}" for k, v in sorted(received.items()))
          + f"; datagrams {st['datagrams']}, dropped in the daemon's queue {st['link_dropped_in']}, bad frames {st['bad_frames']}")
    print(f"samples processed: {st['samples']} (late {st['late_samples']}, joined without: {st['unjoined']}, invalid {st['invalid_samples']})")
    print(f"decisions: {st['decisions']} made, {st['decisions_expected']} on the schedule ({100 * st['decisions'] / max(1, st['decisions_expected']):.1f} %; "
          f"the difference is the hold-off after a detection)")
    print(f"corrections: sent {st['corrections_sent']} (quality -1: {st['corrections_failed']}); used by the vehicle {used}, "
          f"steps flown on a fresh correction {flown} of {steps} ({100 * flown / max(1, steps):.1f} %); vehicle overruns {overruns}")
    print(f"daemon latency per sample (datagram in -> correction queued): max {st['max_latency_ms']:.2f} ms, mean {st['mean_latency_ms']:.3f} ms, "
          f"over 1 ms {st['samples_over_1ms']} ({100 * st['samples_over_1ms'] / max(1, st['samples']):.1f} %)")
    d_life = pair.daemon.cpu_s
    print(f"cpu: vehicle {pair.vehicle.cpu_s:.1f} s over its life ({100 * pair.vehicle.cpu_s / vehicle_life_s:.0f} % of a core; "
          f"{'?' if vcpu is None else f'{100 * vcpu:.0f}'} % while flying); daemon {d_life:.1f} s over its life "
          f"({100 * st['cpu_time_s'] / max(1e-9, st['wall_time_s']):.0f} % of a core while serving, {st['cpu_time_s']:.1f} s in {st['wall_time_s']:.1f} s)")
    return {
        "steps": steps, "messages_sent": 4 * steps, "messages_received": sum(received.values()), "samples": st["samples"],
        "decisions": st["decisions"], "decisions_expected": st["decisions_expected"], "corrections_sent": st["corrections_sent"],
        "corrections_used": used, "steps_flown": flown, "overruns": overruns, "vehicle_cpu_s": pair.vehicle.cpu_s,
        "vehicle_cpu_fraction_flying": vcpu, "daemon_cpu_s": d_life,
        "daemon_cpu_fraction": st["cpu_time_s"] / max(1e-9, st["wall_time_s"]), "max_latency_ms": st["max_latency_ms"],
    }


def run_bench(args: argparse.Namespace) -> int:
    if args.suite == "sim":
        bench_sim(batch=args.batch, repeat=args.repeat)
    elif args.suite == "daemon":
        bench_daemon(duration_s=getattr(args, "duration", 60.0))
    return 0
