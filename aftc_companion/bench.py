"""Benchmarks behind ``aftc bench``: each prints what it measured, nothing is asserted.

``sim``: the scenario runner. The goals it reports against (issue 2): one 3 s
scenario at least 30 x faster than real time; a batch of 256 at least 2000 x
faster than real time in aggregate. Wall time includes everything a caller
pays per run (seeding, noise generation, the compiled loop, metrics), but not
the one-off JIT compilation, which is timed and printed separately.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

__all__ = ["run_bench", "bench_sim"]

SINGLE_GOAL_X = 30.0
BATCH_GOAL_X = 2000.0


def bench_sim(batch: int = 256, repeat: int = 20) -> dict:
    """Measure scenario-runner speed; returns the numbers it printed."""
    from sitl_shim.faults import parse_fault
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
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        run_batch(configs)
        runs.append(time.perf_counter() - t)
    batch_s = min(runs)
    batch_x = batch * base.duration_s / batch_s

    print(f"machine: {os.cpu_count()} cores; JIT compile + first runs: {warm_s:.2f} s (cached after the first call per install)")
    print(f"single 3 s scenario: median {single_med * 1e3:.2f} ms over {repeat} runs -> {single_x:,.0f} x real time (goal >= {SINGLE_GOAL_X:g} x): {'PASS' if single_x >= SINGLE_GOAL_X else 'FAIL'}")
    print(
        f"batch of {batch} x 3 s: best of 3 {batch_s * 1e3:.1f} ms -> {batch_x:,.0f} x real time in aggregate "
        f"(goal >= {BATCH_GOAL_X:g} x): {'PASS' if batch_x >= BATCH_GOAL_X else 'FAIL'}"
    )
    return {"single_median_s": single_med, "single_x": single_x, "batch_s": batch_s, "batch_x": batch_x, "warmup_s": warm_s}


def run_bench(args: argparse.Namespace) -> int:
    if args.suite == "sim":
        bench_sim(batch=args.batch, repeat=args.repeat)
    return 0
