"""``aftc evaluate --suite holdout``: our own held-out scenarios, away from the paper's setup.

An edge module (it needs the simulator). The paper suite flies one
reference (10 deg, then 8 deg at 2 s) with every fault at exactly 1.5 s, on
the decision grid. Here every run draws, from its own seeded generator:

- a 4 s flight: reference r1 from 0 s and r2 from t2, |r1|, |r2| in
  5..15 deg with random signs (a gain needs a level), t2 in 1.0..3.5 s, so
  the reference often changes while a fault is being identified;
- a pitch-moment gust step in half the runs (0.5..4 s, up to 0.02 N m);
- the fault onset anywhere in 1.2..3.0 s (off the 1 ms grid);
- sizes over the classes' ranges: bias +-1.3..5 deg, gain 0.90..0.97 or
  1.04..1.10, stuck at the current value, outlier +-10..50 deg;
- noise seeds 900000 + 10000 * class + i: disjoint from the paper suite
  (< 10000) and from training (>= 10**6).

Per class it reports the share of runs whose first confirmed diagnosis after
the onset is the true class (the class once identification has finished),
the share with an early diagnosis, the median and 90th percentile of the
delay, the median identification error, and for fault-free runs the share
with any detection and how many of those were withdrawn.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from collections.abc import Sequence

import numpy as np

from aftc_companion.core.faults import FaultSpec
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig

from aftc_companion.core.diagnosis import DiagnoserConfig, Method
from aftc_companion.research.evaluate import HYBRID
from aftc_companion.research.jobs import executor_label, run_jobs, worker_models
from aftc_companion.research.closed_loop import airborne_at
from aftc_companion.research.simulate import simulation_params
from sitl_shim.params import SimulationParams


__all__ = ["HOLDOUT_SEED_BASE", "holdout_config", "run_holdout_suite"]

HOLDOUT_SEED_BASE = 900_000
DURATION_S = 4.0
KINDS = ("normal", "hard_over", "slow_varying", "stuck", "outlier")
DEG = math.pi / 180.0

def holdout_config(kind: str, i: int, profile: str = "paper", rate_hz: float | None = None) -> ScenarioConfig:
    """The ``i``-th held-out run of a class (see the module docstring); deterministic. The
    profile changes the sensing only: the same flights, faults and seeds in both."""
    k = KINDS.index(kind)
    rng = np.random.default_rng([HOLDOUT_SEED_BASE, k, i])

    def signed(lo, hi):
        return float(rng.choice((-1.0, 1.0)) * rng.uniform(lo, hi))

    ref = (ReferenceStep(t_s=0.0, pitch_rad=signed(5, 15) * DEG), ReferenceStep(t_s=float(rng.uniform(1.0, 3.5)), pitch_rad=signed(5, 15) * DEG))
    gusts = (GustStep(t_s=float(rng.uniform(0.5, DURATION_S)), moment_nm=float(rng.uniform(-0.02, 0.02))),) if rng.random() < 0.5 else ()
    t_f = float(rng.uniform(1.2, 3.0))
    if kind == "hard_over":
        fault = FaultSpec.from_display(kind, signed(1.3, 5.0), t_f)
    elif kind == "slow_varying":
        gain = rng.uniform(0.90, 0.97) if rng.random() < 0.5 else rng.uniform(1.04, 1.10)
        fault = FaultSpec.from_display(kind, float(gain), t_f)
    elif kind == "stuck":
        fault = FaultSpec.from_display(kind, None, t_f)
    elif kind == "outlier":
        fault = FaultSpec.from_display(kind, signed(10.0, 50.0), t_f)
    else:
        fault = None
    sim = SimulationParams() if profile == "paper" and rate_hz is None else simulation_params(profile=profile, rate_hz=rate_hz)
    return ScenarioConfig(controller="aftc", seed=HOLDOUT_SEED_BASE + 10_000 * k + i, duration_s=DURATION_S, reference=ref, gusts=gusts, faults=() if fault is None else (fault,), sim=sim)


def _run(args) -> dict:
    from aftc_companion.research.closed_loop import run_aftc

    method, kind, i, profile, rate_hz = args
    cfg = holdout_config(kind, i, profile, rate_hz)
    res = run_aftc(cfg, worker_models()[Method(method)], DiagnoserConfig.for_method(method), airborne_at_s=airborne_at(cfg))
    fault = cfg.faults[0] if cfg.faults else None
    return {"method": method, "kind": kind, "i": i, "profile": profile, "rate_hz": cfg.sim.stream_rate_hz, "t_f": fault.t_s if fault else None, "size": fault.display_size() if fault else None, "detections": res.detections}


def _hybrid_weight(kind: str, size: float) -> float:
    """Eq. 28's Gaussian weight of a size (the paper's reading, ``evaluate.hybrid_accuracy``)."""
    mu, lo, hi = HYBRID[kind]
    sigma = min(hi - mu, mu - lo) / 3.0
    return math.exp(-((abs(size) - mu) ** 2) / (2 * sigma**2))


def _summarise(method: str, kind: str, runs: list[dict]) -> dict:
    row: dict = {"suite": "holdout", "method": method, "fault": kind, "runs": len(runs), "profile": runs[0]["profile"], "rate_hz": runs[0]["rate_hz"]}
    if kind == "normal":
        alarmed = [r for r in runs if r["detections"]]
        row["false_alarm_pct"] = 100.0 * len(alarmed) / len(runs)
        row["withdrawn"] = sum(1 for r in alarmed if any(d.get("withdrawn") for d in r["detections"]))
        row["unknown"] = sum(1 for r in alarmed if any(d["kind"] == "unknown" for d in r["detections"]))
        return row
    correct, early, delays, errors, hits, weights = 0, 0, [], [], [], []
    for r in runs:
        dets = r["detections"]
        ok = False
        if dets and dets[0]["t_s"] < r["t_f"]:
            early += 1
        elif dets and dets[0]["kind"] == kind:
            ok = True
            correct += 1
            delays.append(dets[0]["t_s"] - r["t_f"])
            if kind in ("hard_over", "slow_varying") and dets[0].get("size_final") is not None:
                errors.append(abs(dets[0]["size_final"] - r["size"]) / abs(r["size"]))
        if kind in HYBRID:
            hits.append(ok)
            weights.append(_hybrid_weight(kind, r["size"]))
    row.update(
        accuracy_pct=100.0 * correct / len(runs),
        hybrid_accuracy_pct=(100.0 * float(np.dot(hits, weights)) / float(np.sum(weights))) if weights else 100.0 * correct / len(runs),
        early_pct=100.0 * early / len(runs),
        time_delay_s=statistics.median(delays) if delays else None,
        time_delay_p90_s=float(np.percentile(delays, 90)) if delays else None,
        identification_error_pct=100.0 * statistics.median(errors) if errors else None,
    )
    return row


def run_holdout_suite(runs: int = 100, workers: int | None = None, models_dir=None, methods: Sequence[str] = ("ours",), out=sys.stdout, profile: str = "paper", rate_hz: float | None = None, scheduler: str | None = None) -> dict:
    """Run the held-out suite (on the Dask cluster at ``scheduler``, if given); print one line per method and class; return the JSON document.

    With the px4 profile the same runs are also flown in the paper profile, and each class's
    figures are printed beside those (``rows`` holds both, ``profile`` and ``rate_hz`` say which).
    """
    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    profiles = [(profile, rate_hz)] + ([("paper", None)] if profile != "paper" else [])
    jobs = [(m, k, i, p, r) for p, r in profiles for m in methods for k in KINDS for i in range(runs)]
    results = run_jobs(_run, jobs, workers, models_dir, scheduler=scheduler)
    rows = [
        _summarise(m, k, [x for x in results if x["method"] == m and x["kind"] == k and x["profile"] == p])
        for p, _ in profiles for m in methods for k in KINDS
    ]
    elapsed = time.perf_counter() - t0

    def f(x, fmt):
        return "   -  " if x is None else format(x, fmt)

    print(f"Held-out scenarios: random references, gusts, onsets and sizes, {DURATION_S:g} s flights   [{runs} runs per class]", file=out)
    for row in rows:
        where = f"{row['profile']} {row['rate_hz']:g} Hz"
        if row["fault"] == "normal":
            print(f"  {row['method']:5s} {where:15s} normal        false alarms {row['false_alarm_pct']:6.2f} %   (withdrawn {row['withdrawn']}, unknown {row['unknown']})", file=out)
        else:
            print(
                f"  {row['method']:5s} {where:15s} {row['fault']:12s}  acc {row['accuracy_pct']:6.2f} %  hybrid {row['hybrid_accuracy_pct']:6.2f} %  early {row['early_pct']:5.2f} %  "
                f"delay median {f(row['time_delay_s'], '6.3f')} s  p90 {f(row['time_delay_p90_s'], '6.3f')} s  "
                f"identification {f(row['identification_error_pct'], '5.2f')} %",
                file=out,
            )
    print(f"\nsuite: {len(jobs)} closed-loop runs on {executor_label(workers, scheduler)} in {elapsed:.0f} s", file=out)
    return {"suite": "holdout", "runs": runs, "methods": list(methods), "profile": profile, "rate_hz": rate_hz, "elapsed_s": elapsed, "rows": rows, "seed_base": HOLDOUT_SEED_BASE}
