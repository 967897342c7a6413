"""``aftc evaluate --suite monte-carlo``: the paper's Monte Carlo study (Sec. 4.3, Fig. 9).

An edge module (it needs the simulator). The paper injects 295 hard-over biases and 295
slow-varying gains, five noise seeds each (2950 runs), and plots two false-positive rates
(Fig. 9): (a) the share of hard-over runs diagnosed as slow-varying, (b) the share of
slow-varying runs diagnosed as normal. It states that a hard-over is only ever mistaken for a
slow-varying fault and a slow-varying one only for normal, and that the rates stay low where
the fault is obvious. Here every run is one row of the JSON, for the paper's method and ours,
in two setups:

``paper``   Sec. 4's flight: reference 10 deg, 8 deg from 2 s, 3 s runs, the fault at 1.5 s,
            noise seeds 0..N-1 (those of the paper suite; training used seeds >= 10**6).
``random``  4 s flights with maneuvers and a gust: the reference starts at +-5..15 deg and
            steps three times (1.0..3.0 s) to another +-5..15 deg, a pitch-moment gust step
            (up to +-0.02 N m) at 0.5..4 s, and each fault starts during a maneuver, 0..0.2 s
            after one of the three steps (off the 1 ms grid); noise seeds 700000 + 100000 *
            class + 1000 * repetition + flight, apart from the paper suite (< 10000), the
            held-out suite (>= 900000) and training (>= 10**6).

The grids, as read from the text. Hard-over: "from 1.275 deg to 2 deg with a 0.005 deg
interval and from 2 deg to 5 deg with a 0.02 deg interval" gives 296 sizes with both ends
in; the 295 of the text is the half-open reading (``numpy.arange``): 1.275..1.995 and
2.00..4.98 deg. Slow-varying: "from 0.9 to 0.97 and from 1.04 to 1.1 with a 0.0005 interval"
gives 262 gains, not 295; the count (and with it the 2950 runs) is kept and the gains are
spaced evenly over both ranges, both ends in, in proportion to their widths: 159 in
[0.90, 0.97] and 136 in [1.04, 1.10] (steps of 0.000446 and 0.000444).

A run's diagnosis is that of the paper suite (:func:`~aftc_companion.research.evaluate.
first_diagnosis`): the first confirmation after the onset (ours: the class once identified),
an early one (before the onset) counts as itself, none is normal. Fig. 9's rate is the share
of runs diagnosed as its false class, early ones included; the accuracy is the share whose
diagnosis is the true class with nothing confirmed before the onset. The runs of one flight
share its prefix (below): a false alarm before the onsets counts in each of them, so the
table also says in how many flights one came early.

Fig. 9's curves are a figure whose values the text does not give; the only numbers the
paper prints at sizes on these grids are Tables 5 and 6 (100 seeds at 1.275, 2, 3, 4 deg and
0.90, 0.94, 0.97, 1.04, 1.06, 1.10), so those stand beside each size band as the paper's.

Speed: every run of a group shares its flight up to the fault's onset, so a job flies the
fault-free flight once and, at each onset, copies the vehicle and the diagnoser
(``copy.deepcopy``, the models shared, not copied) and injects the fault into the copy. A
copy continues exactly as a run flown from the start would (tests/test_campaigns.py holds
them equal, detection for detection), so the grouping changes the cost, not the results.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections import Counter
from collections.abc import Sequence

import numpy as np

from aftc_companion.core.diagnosis import Diagnoser, DiagnoserConfig, Method
from aftc_companion.core.faults import FaultSpec
from aftc_companion.research.closed_loop import aftc_step
from aftc_companion.research.evaluate import PAPER, first_diagnosis
from aftc_companion.research.jobs import executor_label, run_jobs, worker_models
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig
from sitl_shim.vehicle import Vehicle, onset_step

__all__ = ["GAINS", "HARD_OVER_SIZES_DEG", "SETUPS", "campaign_jobs", "random_flight", "run_group", "run_monte_carlo"]

#: Sec. 4.3's hard-over grid (deg), half-open: 145 + 150 = 295 sizes
HARD_OVER_SIZES_DEG = tuple(float(x) for x in np.round(np.concatenate([1.275 + 0.005 * np.arange(145), 2.0 + 0.02 * np.arange(150)]), 6))
#: Sec. 4.3's gains: 295 spaced evenly over both ranges, in proportion to their widths
GAINS = tuple(float(x) for x in np.round(np.concatenate([np.linspace(0.90, 0.97, 159), np.linspace(1.04, 1.10, 136)]), 7))
SIZES = {"hard_over": HARD_OVER_SIZES_DEG, "slow_varying": GAINS}
KINDS = ("hard_over", "slow_varying")
SETUPS = ("paper", "random")
#: the class Fig. 9 counts as the false positive of each fault
FIG9_FALSE_CLASS = {"hard_over": "slow_varying", "slow_varying": "normal"}
FAULT_T_S = 1.5
RANDOM_DURATION_S = 4.0
RANDOM_SEED_BASE = 700_000
#: sizes per job in the paper setup (one flight prefix shared by them)
PAPER_GROUP = 30
#: faults per random flight
RANDOM_GROUP = 10
MAX_RUNS = 100  # repetitions per size: the random setup's seed layout holds 100
DEG = math.pi / 180.0

#: size bands of the printed table, [lo, hi); the last of each range also holds its end
BANDS = {
    "hard_over": ((1.275, 1.5), (1.5, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 5.0)),
    "slow_varying": ((0.90, 0.92), (0.92, 0.94), (0.94, 0.97), (1.04, 1.06), (1.06, 1.08), (1.08, 1.10)),
}
_RANGE_ENDS = (5.0, 0.97, 1.10)


def _in_band(size: float, lo: float, hi: float) -> bool:
    return lo <= size < hi or (hi in _RANGE_ENDS and math.isclose(size, hi))


def _paper_anchor(kind: str, lo: float, hi: float) -> list[tuple[float, float]]:
    """Table 5/6 (auto sequential RF): the share of runs diagnosed as Fig. 9's false class,
    at each tabulated size in the band: Table 5's slow-varying column (100 - accuracy: its
    only other diagnosis), Table 6's normal column (likewise)."""
    table = PAPER["table5" if kind == "hard_over" else "table6"]["paper"]
    return [(s, round(100.0 - v[0], 2)) for s, v in table.items() if s != "hybrid" and _in_band(s, lo, hi)]


def random_flight(kind: str, rep: int, flight: int, sizes: Sequence[float]) -> tuple[ScenarioConfig, tuple[FaultSpec, ...]]:
    """The random setup's flight ``flight`` of repetition ``rep`` and the faults flown on it,
    one per size (see the module docstring); deterministic."""
    k = KINDS.index(kind)
    rng = np.random.default_rng([RANDOM_SEED_BASE, k, rep, flight])

    def level():
        return float(rng.choice((-1.0, 1.0)) * rng.uniform(5.0, 15.0)) * DEG

    steps = np.sort(rng.uniform(1.0, 3.0, size=3))
    ref = (ReferenceStep(t_s=0.0, pitch_rad=level()), *(ReferenceStep(t_s=float(t), pitch_rad=level()) for t in steps))
    gust = GustStep(t_s=float(rng.uniform(0.5, RANDOM_DURATION_S)), moment_nm=float(rng.uniform(-0.02, 0.02)))
    faults = tuple(FaultSpec.from_display(kind, s, float(rng.choice(steps) + rng.uniform(0.0, 0.2))) for s in sizes)
    seed = RANDOM_SEED_BASE + 100_000 * k + 1000 * rep + flight
    cfg = ScenarioConfig(controller="aftc", seed=seed, duration_s=RANDOM_DURATION_S, reference=ref, gusts=(gust,))
    return cfg, faults


def _group(job) -> tuple[ScenarioConfig, tuple[FaultSpec, ...]]:
    method, setup, kind, rep, flight, sizes = job
    if setup == "paper":
        return ScenarioConfig(controller="aftc", seed=rep), tuple(FaultSpec.from_display(kind, s, FAULT_T_S) for s in sizes)
    return random_flight(kind, rep, flight, sizes)


def campaign_jobs(methods: Sequence[str], setups: Sequence[str], runs: int = 5, stride: int = 1) -> list[tuple]:
    """The campaign's jobs ``(method, setup, kind, rep, flight, sizes)``: each a group of runs
    that share a flight. ``stride`` > 1 keeps every stride-th size (a smaller campaign)."""
    if not 1 <= runs <= MAX_RUNS:
        raise ValueError(f"runs per size must be 1..{MAX_RUNS}, got {runs}")
    jobs = []
    for setup in setups:
        group = PAPER_GROUP if setup == "paper" else RANDOM_GROUP
        for method in methods:
            for kind in KINDS:
                sizes = SIZES[kind][::stride]
                n_groups = max(1, math.ceil(len(sizes) / group))
                for rep in range(runs):
                    for g in range(n_groups):  # interleaved: each flight gets sizes from across the range
                        jobs.append((method, setup, kind, rep, g, tuple(sizes[g::n_groups])))
    return jobs


def run_group(job) -> list[dict]:
    """Fly one job's group (see the module docstring); one row per run, in the job's order."""
    method, setup, kind, rep, flight, sizes = job
    cfg, faults = _group(job)
    models = worker_models()[Method(method)]
    veh = Vehicle(cfg.sim, seed=cfg.seed, reference=[(r.t_s, r.pitch_rad) for r in cfg.reference], gusts=[(g.t_s, g.moment_nm) for g in cfg.gusts])
    diag = Diagnoser(models, DiagnoserConfig.for_method(method))
    keep = {id(o): o for o in (models, models.classifier, models.hard_over, models.slow_varying, models.manifests)}
    dt_s, n = cfg.sim.firmware.dt_s, cfg.n_steps
    order = sorted(range(len(faults)), key=lambda i: onset_step(faults[i].t_s, dt_s))
    rows: list[dict | None] = [None] * len(faults)
    k = 0
    for i in order:
        k_f = onset_step(faults[i].t_s, dt_s)
        while k < k_f:
            aftc_step(veh, diag)
            k += 1
        v, d = copy.deepcopy((veh, diag), dict(keep))
        v.inject_fault(faults[i])
        for _ in range(k, n):
            aftc_step(v, d)
        dets = [x.to_json() for x in d.detections]
        got, at_decision, early, first = first_diagnosis(dets, faults[i].t_s)
        rows[i] = {
            "setup": setup,
            "method": method,
            "fault": kind,
            "size": sizes[i],
            "seed": cfg.seed,
            "flight": f"{setup}/{kind}/{rep}/{flight}",
            "t_f": faults[i].t_s,
            "diagnosis": got,
            "diagnosis_at_decision": at_decision,
            "early": early,
            "delay_s": (first["t_s"] - faults[i].t_s) if first else None,
            "size_final": first.get("size_final") if first else None,
            "detections": dets,
        }
    return rows  # type: ignore[return-value]


def _rate(rows: list[dict], cls: str) -> float | None:
    """Share of runs diagnosed as ``cls`` (%), an early confirmation of it included."""
    return 100.0 * sum(r["diagnosis"] == cls for r in rows) / len(rows) if rows else None


def _accuracy(rows: list[dict], kind: str) -> float | None:
    """Share of runs whose first confirmation after the onset is the true class, with none
    before the onset (%)."""
    return 100.0 * sum(r["diagnosis"] == kind and not r["early"] for r in rows) / len(rows) if rows else None


def _summary(rows: list[dict], methods: Sequence[str], setups: Sequence[str]) -> dict:
    """Per setup, method and class: Fig. 9's rate over every size, by band and by size, the
    accuracy and the diagnoses that were wrong."""
    out: dict = {}
    for setup in setups:
        for method in methods:
            for kind in KINDS:
                sel = [r for r in rows if r["setup"] == setup and r["method"] == method and r["fault"] == kind]
                if not sel:
                    continue
                false_cls = FIG9_FALSE_CLASS[kind]
                by_size: dict = {}
                for r in sel:
                    by_size.setdefault(r["size"], []).append(r)
                bands = []
                for lo, hi in BANDS[kind]:
                    b = [r for r in sel if _in_band(r["size"], lo, hi)]
                    bands.append({"lo": lo, "hi": hi, "runs": len(b), "fpr_pct": _rate(b, false_cls), "accuracy_pct": _accuracy(b, kind), "paper": _paper_anchor(kind, lo, hi)})
                out.setdefault(setup, {}).setdefault(method, {})[kind] = {
                    "false_class": false_cls,
                    "runs": len(sel),
                    "fpr_pct": _rate(sel, false_cls),
                    "accuracy_pct": _accuracy(sel, kind),
                    "early_pct": 100.0 * sum(r["early"] for r in sel) / len(sel),
                    "flights": len({r["flight"] for r in sel}),
                    "flights_alarmed_early": len({r["flight"] for r in sel if r["early"]}),
                    "wrong": dict(Counter(("early " if r["early"] else "") + r["diagnosis"] for r in sel if r["early"] or r["diagnosis"] != kind).most_common()),
                    "bands": bands,
                    "fpr_by_size_pct": {s: _rate(v, false_cls) for s, v in sorted(by_size.items())},
                }
    return out


def _print(summary: dict, runs: int, out) -> None:
    p = lambda *a: print(*a, file=out)  # noqa: E731
    fmt = lambda x: "   -  " if x is None else f"{x:6.2f}"  # noqa: E731
    for setup, by_method in summary.items():
        what = "Sec. 4's flight, faults at 1.5 s" if setup == "paper" else "maneuvers and a gust, faults at random times during maneuvers"
        p(f"\nMonte Carlo ({setup}: {what})   [{runs} noise seeds per size]")
        for kind in KINDS:
            false_cls = FIG9_FALSE_CLASS[kind]
            fig = "9a" if kind == "hard_over" else "9b"
            p(f"  Fig. {fig}  {kind} faults diagnosed as {false_cls} (FPR %); the paper's figures are Tables 5-6's at the sizes they tabulate")
            methods = [m for m in by_method if kind in by_method[m]]
            p(f"    {'size band':15s} {'the paper (Tab. 5-6)':>21s} |" + "".join(f" {m + ' FPR':>13s} {'acc':>7s} |" for m in methods) + f" {'runs':>5s}")
            for j, band in enumerate(by_method[methods[0]][kind]["bands"]):
                anchor = ", ".join(f"{v:g} @{s:g}" for s, v in band["paper"]) or "-"
                close = "]" if band["hi"] in _RANGE_ENDS else ")"
                cells = "".join(f" {fmt(by_method[m][kind]['bands'][j]['fpr_pct']):>13s} {fmt(by_method[m][kind]['bands'][j]['accuracy_pct']):>7s} |" for m in methods)
                label = "[{:g}, {:g}{}".format(band["lo"], band["hi"], close)
                p(f"    {label:15s} {anchor:>21s} |{cells} {band['runs']:5d}")
            for m in methods:
                s = by_method[m][kind]
                wrong = ", ".join(f"{c} {n}" for c, n in s["wrong"].items()) or "none"
                claim = f"paper: only {false_cls}"
                early = f"early {s['early_pct']:5.2f} % (in {s['flights_alarmed_early']} of {s['flights']} flights)"
                p(f"    {m:6s} all {s['runs']} runs: FPR {fmt(s['fpr_pct'])} %  accuracy {fmt(s['accuracy_pct'])} %  {early}   wrong diagnoses: {wrong}   ({claim})")


def run_monte_carlo(runs: int = 5, workers: int | None = None, models_dir=None, methods: Sequence[str] = ("paper", "ours"), setups: Sequence[str] = SETUPS, out=sys.stdout, scheduler: str | None = None, stride: int = 1, progress: bool = True) -> dict:
    """Run the campaign; print Fig. 9's rates beside the paper's; return the JSON document
    (``rows``: one per run). ``stride`` > 1 flies every stride-th size only (a quick look)."""
    import os

    from tqdm import tqdm

    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    jobs = campaign_jobs(methods, setups, runs, stride)
    total = sum(len(j[-1]) for j in jobs)
    with tqdm(total=total, unit="run", desc="monte-carlo", file=sys.stderr, disable=not progress, mininterval=0.5, smoothing=0.05) as bar:
        groups = run_jobs(run_group, jobs, workers, models_dir, scheduler=scheduler, on_result=lambda rows: bar.update(len(rows)))
    rows = [r for g in groups for r in g]
    elapsed = time.perf_counter() - t0
    summary = _summary(rows, methods, setups)
    _print(summary, runs, out)
    print(f"\nsuite: {len(rows)} closed-loop runs ({len(jobs)} shared flights) on {executor_label(workers, scheduler)} in {elapsed:.0f} s", file=out)
    return {"suite": "monte-carlo", "runs": runs, "stride": stride, "methods": list(methods), "setups": list(setups), "elapsed_s": elapsed, "summary": summary, "rows": rows}
