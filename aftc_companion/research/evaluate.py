"""``aftc evaluate --suite paper``: the paper's Tables 3-8 and Fig. 10-13, ours beside theirs.

An edge module (it needs the simulator). Every row prints the paper's number
next to the one measured here, on the paper's setup: reference 10 deg then
8 deg at 2 s, 3 s runs, faults at 1.5 s, noise seeds 0..N-1 (training used
seeds >= 10**6).

Methods
    ``paper``      the paper's features (Eq. 16), auto sequential RF in the
                   paper's mode, RF identifiers (the reproduction);
    ``contrast``   the paper's features through the 0.1 s sliding-window
                   contrast decider (Tables 4-7, method B);
    ``ours``       witness features, any-fault SPRT, 10 ms decisions,
                   onset-traced identification, innovation gate.

Definitions
    accuracy       share of seeds whose first confirmed diagnosis after the
                   onset is the true class (a confirmation before the onset
                   counts as wrong: an early diagnosis);
    time delay     median of (decision time - onset) over the seeds that
                   confirmed something after the onset;
    hybrid         Eq. 28 with the Gaussian weight read as in
                   docs/paper-notes (sigma = min(s_max - mu, mu - s_min)/3);
    Table 4        one-vs-rest FPR, precision, recall, FNR over every run
                   (fault-free runs included), by first confirmed diagnosis;
    identification median |size_final - size| / |size| over correctly
                   classified runs (the gain relative to K, and also to K - 1);
    fault settling (Fig. 10-13) ``fault_settling_time_s`` of the JSON
                   contract is strict on the true pitch and is set, on one
                   noisy run, by the 0.08 deg RMS noise jitter of the paper's
                   loop (docs/firmware.md); the headline is therefore the
                   *fault-effect settling*: the time until the fault-induced
                   deviation, the true pitch of the run minus that of the
                   same seed without the fault (common random numbers), is
                   back within the 2 % band for good. The strict metric's
                   median is printed beside it.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from aftc_companion.core.faults import FaultSpec, parse_fault
from sitl_shim.kernel import T_PITCH_TRUE
from sitl_shim.metrics import fault_effect_settling
from sitl_shim.scenario import ScenarioConfig, run_batch
from sitl_shim.vehicle import onset_step

from aftc_companion.core.diagnosis import METHODS, DiagnoserConfig, Method
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.io.models import load_models
from aftc_companion.research.jobs import executor_label, run_jobs, worker_models

__all__ = ["PAPER", "first_diagnosis", "run_paper_suite", "hybrid_accuracy"]

FAULT_T_S = 1.5
DEG = math.pi / 180.0

#: The paper's numbers, by table.
PAPER = {
    "table3": {  # offline classification accuracy (%)
        "hard_over": {1.275: 100, 2.0: 100, 3.0: 100, 4.0: 100, 5.0: 100, "hybrid": 100},
        "slow_varying": {1.10: 86.20, 1.06: 100, 1.04: 89.20, 0.97: 89.60, 0.94: 100, 0.90: 53.40, "hybrid": 88.0516},
    },
    "table4": {  # FPR, precision, recall, FNR (%) per class: auto sequential RF / contrast
        "paper": {
            "normal": (4.52, 84.70, 100, 0),
            "hard_over": (0, 100, 92.52, 7.48),
            "stuck": (0, 100, 100, 0),
            "slow_varying": (1.87, 91.63, 81.93, 18.07),
            "outlier": (0, 100, 100, 0),
        },
        "contrast": {
            "normal": (0.40, 98.43, 100, 0),
            "hard_over": (0, 100, 72.36, 27.64),
            "stuck": (6.75, 78.73, 100, 0),
            "slow_varying": (4.43, 83.37, 88.87, 11.13),
            "outlier": (0.36, 98.44, 91, 9),
        },
    },
    "table5": {  # hard-over: size -> (accuracy %, delay s)
        "paper": {1.275: (62.6, 0.04), 2.0: (100, 0.02), 3.0: (100, 0.02), 4.0: (100, 0.02), 5.0: (100, 0.02), "hybrid": 99.6},
        "contrast": {1.275: (0, 0.1), 2.0: (92.8, 0.1), 3.0: (86.4, 0.1), 4.0: (92.6, 0.1), 5.0: (90, 0.1), "hybrid": 91.8},
    },
    "table6": {  # slow-varying
        "paper": {1.10: (100, 0.02), 1.06: (100, 0.02), 1.04: (53.6, 0.02), 0.97: (38.0, 0.02), 0.94: (100, 0.02), 0.90: (100, 0.02), "hybrid": 86.05},
        "contrast": {1.10: (90.6, 0.1), 1.06: (91.4, 0.1), 1.04: (86.2, 0.1), 0.97: (84.6, 0.1), 0.94: (89.4, 0.1), 0.90: (91.0, 0.1), "hybrid": 81.95},
    },
    "table7": {  # stuck / outlier: (accuracy %, delay s, early diagnosis %)
        "paper": {"stuck": (100, 0.04, 0), "outlier": (100, 0.02, 0)},
        "contrast": {"stuck": (94.6, 0.1, 5.4), "outlier": (91.0, 0.1, 9.0)},
    },
    "settling": {"fig10a": 0.176, "fig11a": 0.155},
    "identification_precision_pct": 97.25,
}

HARD_OVER_SIZES = (1.275, 2.0, 3.0, 4.0, 5.0)
GAIN_SIZES = (1.10, 1.06, 1.04, 0.97, 0.94, 0.90)
#: Eq. 28: training size mu and bounds of each class
HYBRID = {"hard_over": (2.0, 1.275, 5.0), "slow_varying": (0.94, 0.90, 1.10)}

#: Fig. 10-13 and Table 8 scenarios (fault lists in the CLI syntax)
AFTC_SCENARIOS = {
    "fig10a": ("hard_over:2@1.5",),
    "fig10b": ("hard_over:2@2",),
    "fig11a_0.90": ("slow_varying:0.90@1.5",),
    "fig11a_1.10": ("slow_varying:1.10@1.5",),
    "fig11b_0.90": ("slow_varying:0.90@2",),
    "fig12a": ("stuck:hold@1.5",),
    "fig12b": ("outlier:40@1.5",),
    "S1": ("slow_varying:0.94@1.5", "hard_over:2@2"),
    "S2": ("slow_varying:1.06@1.5", "hard_over:4@2"),
    "S3": ("hard_over:2@1.5", "hard_over:4@2"),
    "S4": ("slow_varying:0.94@1.5", "slow_varying:0.90@2"),
    "S5": ("hard_over:4@1.5", "stuck:hold@2"),
    "S6": ("slow_varying:0.94@1.5", "stuck:hold@2"),
    "S7": ("outlier:40@1.5", "stuck:hold@2"),
}


def hybrid_accuracy(acc_by_size: dict[float, float], kind: str) -> float:
    """Eq. 28 with sigma = min(s_max - mu, mu - s_min) / 3 (paper-notes reading)."""
    mu, lo, hi = HYBRID[kind]
    sigma = min(hi - mu, mu - lo) / 3.0
    w = {s: math.exp(-((s - mu) ** 2) / (2 * sigma**2)) for s in acc_by_size}
    tot = sum(w.values())
    return sum(acc_by_size[s] * w[s] / tot for s in acc_by_size)


# --- running cases in worker processes -------------------------------------------


@dataclass
class Outcome:
    method: str
    case: str
    seed: int
    first_kind: str  # first confirmed diagnosis after the onset (or "normal"), once identified
    first_kind_at_decision: str  # the same, as confirmed at the decision
    early: bool  # something was confirmed before the onset
    delay_s: float | None
    size_est: float | None
    size_final: float | None
    fault_settling_s: float | None
    effect_settling_s: float | None
    steady_state_error_deg: float
    detections: list = field(default_factory=list)


def first_diagnosis(detections: list[dict], t_f: float) -> tuple[str, str, bool, dict | None]:
    """A run's diagnosis by the rule of the module docstring: ``(kind, kind at the decision,
    early, the first confirmation after the onset or None)``; an early confirmation (before
    ``t_f``) is the run's diagnosis, and no confirmation is ``normal``."""
    early = any(d["t_s"] < t_f for d in detections)
    after = [d for d in detections if d["t_s"] >= t_f]
    first = after[0] if (after and not early) else None
    if early:
        return detections[0]["kind"], detections[0]["kind_at_decision"], True, None
    if first is None:
        return "normal", "normal", False, None
    return first["kind"], first["kind_at_decision"], False, first


def _run_case(args) -> Outcome:
    from aftc_companion.research.closed_loop import run_aftc

    from aftc_companion.research.closed_loop import airborne_at
    from aftc_companion.research.simulate import simulation_params

    method, case, seed, fault_texts, profile, rate_hz = args
    faults = tuple(parse_fault(f) for f in fault_texts)
    cfg = ScenarioConfig(controller="aftc", seed=seed, faults=faults)
    if profile != "paper":
        cfg = cfg.model_copy(update={"sim": simulation_params(profile=profile, rate_hz=rate_hz)})
    res = run_aftc(cfg, worker_models()[Method(method)], DiagnoserConfig.for_method(method), airborne_at_s=airborne_at(cfg))
    t_f = min((f.t_s for f in faults), default=math.inf)
    dets = res.detections
    first_kind, first_kind_at_decision, early, first = first_diagnosis(dets, t_f)
    effect = None
    if faults:
        (twin,) = run_batch([cfg.model_copy(update={"controller": "pftc", "faults": ()})])
        tr = res.trace
        effect = fault_effect_settling(tr.data[:, T_PITCH_TRUE], twin.trace.data[:, T_PITCH_TRUE], tr["reference_rad"], t_f, cfg.sim.firmware.dt_s, max(abs(r.pitch_rad) for r in cfg.reference))
    return Outcome(
        method=method,
        case=case,
        seed=seed,
        first_kind=first_kind,
        first_kind_at_decision=first_kind_at_decision,
        early=early,
        delay_s=(first["t_s"] - t_f) if first else None,
        size_est=first["size_est"] if first else None,
        size_final=first.get("size_final") if first else None,
        fault_settling_s=res.metrics.fault_settling_time_s,
        effect_settling_s=effect,
        steady_state_error_deg=res.metrics.steady_state_error_deg,
        detections=dets,
    )


def _run_all(jobs, workers: int, models_dir, scheduler: str | None = None) -> list[Outcome]:
    return run_jobs(_run_case, jobs, workers, models_dir, scheduler=scheduler)


# --- offline classification (Table 3) ---------------------------------------------


def _offline_accuracy(fs, models, runs: int) -> dict:
    from aftc_companion.research.training import WINDOW, features_at, track_trace, window_ends

    out = {}
    for kind, sizes in (("hard_over", HARD_OVER_SIZES), ("slow_varying", GAIN_SIZES)):
        out[kind] = {}
        for size in sizes:
            cfgs = [ScenarioConfig(seed=s, faults=(FaultSpec.from_display(kind, size, FAULT_T_S),)) for s in range(runs)]
            correct = total = 0
            for res in run_batch(cfgs):
                d = res.trace.data
                tracked = track_trace(d)
                k_f = onset_step(FAULT_T_S, 1e-3)
                ends = window_ends(d.shape[0])
                ends = ends[(ends >= k_f) & (ends < k_f + WINDOW)]
                X = features_at(fs, d, tracked, ends)
                pred = models.classifier.classes[np.argmax(models.classifier.predict_proba(X), axis=1)]
                correct += int(np.sum(pred == int(FaultKind.from_label(kind))))
                total += pred.size
            out[kind][size] = 100.0 * correct / total
        out[kind]["hybrid"] = hybrid_accuracy({s: out[kind][s] for s in sizes}, kind)
    return out


# --- the suite ---------------------------------------------------------------------


def _cases(runs: int, settle_runs: int):
    cases = [("normal", s, ()) for s in range(runs)]
    for size in HARD_OVER_SIZES:
        cases += [(f"hard_over:{size:g}", s, (f"hard_over:{size:g}@{FAULT_T_S}",)) for s in range(runs)]
    for size in GAIN_SIZES:
        cases += [(f"slow_varying:{size:g}", s, (f"slow_varying:{size:g}@{FAULT_T_S}",)) for s in range(runs)]
    cases += [("stuck", s, (f"stuck:hold@{FAULT_T_S}",)) for s in range(runs)]
    cases += [("outlier", s, (f"outlier:40@{FAULT_T_S}",)) for s in range(runs)]
    settle = [(f"aftc:{name}", s, faults) for name, faults in AFTC_SCENARIOS.items() for s in range(settle_runs)]
    return cases, settle


def _true_kind(case: str) -> str:
    return case.split(":")[0]


def _pct(x: float | None) -> str:
    return "   -  " if x is None else f"{x:6.2f}"


def _sec(x: float | None) -> str:
    return "  -   " if x is None else f"{x:6.3f}"


def run_paper_suite(runs: int = 100, settle_runs: int = 20, workers: int | None = None, models_dir=None, methods: Sequence[str] = METHODS, out=sys.stdout, profile: str = "paper", rate_hz: float | None = None, scheduler: str | None = None) -> dict:
    """Run the whole suite; print the tables; return the JSON document.

    ``scheduler`` a Dask scheduler's address runs the cases there (:func:`run_jobs`).
    ``profile`` px4 flies the same cases with the PX4-like sensing (Table 3, offline on the
    paper's 1 kHz windows, is then left out)."""
    t_start = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    cases, settle = _cases(runs, settle_runs)
    jobs = [(m, c, s, f, profile, rate_hz) for m in methods for (c, s, f) in cases]
    jobs += [(m, c, s, f, profile, rate_hz) for m in methods if m != "contrast" for (c, s, f) in settle]
    outcomes = _run_all(jobs, workers, models_dir, scheduler)
    by = {}
    for o in outcomes:
        by.setdefault((o.method, o.case), []).append(o)

    rows = []
    p = lambda *a: print(*a, file=out)  # noqa: E731

    if profile != "paper":
        p(f"profile {profile} at {rate_hz or 250:g} Hz: Table 3 (offline, on the paper's 1 kHz windows) left out")
    else:
        # Table 3
        p("Table 3  offline classification accuracy (%), windows from the onset for 0.2 s")
        p(f"  {'fault':14s}{'size':>7s} {'paper':>8s} | " + " ".join(f"{m:>9s}" for m in ("paper-RF", "ours-RF")))
        models = {m: load_models(m, models_dir) for m in (Method.PAPER, Method.OURS)}
        off = {m.value: _offline_accuracy(m.feature_set, models[m], min(runs, 20)) for m in models}
        for kind, sizes in (("hard_over", HARD_OVER_SIZES), ("slow_varying", GAIN_SIZES)):
            for size in (*sizes, "hybrid"):
                pv = PAPER["table3"][kind][size]
                p(f"  {kind:14s}{str(size):>7s} {pv:8.2f} | {off['paper'][kind][size]:9.2f} {off['ours'][kind][size]:9.2f}")
                for m in ("paper", "ours"):
                    rows.append({"table": "3", "method": f"{m}-offline", "fault": kind, "size": size, "accuracy_pct": off[m][kind][size], "time_delay_s": None, "paper_accuracy_pct": pv, "paper_time_delay_s": None})

    def stats(method, case):
        os_ = by.get((method, case), [])
        if not os_:
            return None
        truth = _true_kind(case)
        acc = 100.0 * sum(o.first_kind == truth for o in os_) / len(os_)
        acc_d = 100.0 * sum(o.first_kind_at_decision == truth for o in os_) / len(os_)
        delays = [o.delay_s for o in os_ if o.delay_s is not None]
        dist = Counter(o.first_kind for o in os_)
        early = 100.0 * sum(o.early for o in os_) / len(os_)
        return acc, (statistics.median(delays) if delays else None), dist, early, len(os_), acc_d

    summary: dict = {"hybrid_accuracy_pct": {}, "fpr_pct": {}, "precision_pct": {}, "recall_pct": {}, "fnr_pct": {}, "identification_error_pct": {}, "normal_false_alarm_pct": {}, "aftc_settling_s": {}, "median_delay_s": {}}
    for tname, kind, sizes in (("5", "hard_over", HARD_OVER_SIZES), ("6", "slow_varying", GAIN_SIZES)):
        p(f"\nTable {tname}  real-time diagnosis, {kind}: accuracy % and median delay s (paper | measured)   [{runs} seeds per size]")
        for m in methods:
            paper_m = PAPER[f"table{tname}"].get(m if m != "ours" else "paper")
            accs = {}
            for size in sizes:
                st = stats(m, f"{kind}:{size:g}")
                if st is None:
                    continue
                acc, delay, dist, early, n, acc_d = st
                accs[size] = acc
                pa, pd = paper_m[size]
                others = ", ".join(f"{k} {100 * v / n:.0f}%" for k, v in dist.most_common() if k != kind)
                at_d = f"  (at the decision {acc_d:5.1f})" if acc_d != acc else ""
                p(f"  {m:9s} {size:6g}  acc {pa:6.1f} | {acc:6.1f}   delay {pd:5.2f} | {_sec(delay)}   {others}{at_d}")
                rows.append({"table": tname, "method": m, "fault": kind, "size": size, "accuracy_pct": acc, "accuracy_at_decision_pct": acc_d, "time_delay_s": delay, "paper_accuracy_pct": pa, "paper_time_delay_s": pd})
            if accs:
                h = hybrid_accuracy(accs, kind)
                summary["hybrid_accuracy_pct"].setdefault(m, {})[kind] = h
                p(f"  {m:9s} hybrid  {paper_m['hybrid']:6.2f} | {h:6.2f}")
                rows.append({"table": tname, "method": m, "fault": kind, "size": "hybrid", "accuracy_pct": h, "time_delay_s": None, "paper_accuracy_pct": paper_m["hybrid"], "paper_time_delay_s": None})

    p("\nTable 7  stuck and outlier: accuracy %, delay s, early diagnosis % (paper | measured)")
    for m in methods:
        paper_m = PAPER["table7"]["paper" if m == "ours" else m]
        for kind in ("stuck", "outlier"):
            st = stats(m, kind)
            if st is None:
                continue
            acc, delay, dist, early, n, _ = st
            pa, pd, pe = paper_m[kind]
            p(f"  {m:9s} {kind:8s} acc {pa:6.1f} | {acc:6.1f}   delay {pd:5.2f} | {_sec(delay)}   early {pe:4.1f} | {early:5.1f}")
            rows.append({"table": "7", "method": m, "fault": kind, "size": 40.0 if kind == "outlier" else None, "accuracy_pct": acc, "time_delay_s": delay, "paper_accuracy_pct": pa, "paper_time_delay_s": pd})

    # Table 4: one-vs-rest over every diagnosis run
    p("\nTable 4  real-time diagnosis metrics (%): FPR, precision, recall, FNR (paper | measured)")
    classes = ["normal", "hard_over", "stuck", "slow_varying", "outlier"]
    for m in methods:
        pairs = [(_true_kind(o.case), o.first_kind) for o in outcomes if o.method == m and not o.case.startswith("aftc:")]
        paper_m = PAPER["table4"]["paper" if m == "ours" else m]
        for c in classes:
            tp = sum(t == c and q == c for t, q in pairs)
            fp = sum(t != c and q == c for t, q in pairs)
            fn = sum(t == c and q != c for t, q in pairs)
            tn = sum(t != c and q != c for t, q in pairs)
            fpr = 100 * fp / (tn + fp) if tn + fp else 0.0
            prec = 100 * tp / (tp + fp) if tp + fp else 0.0
            rec = 100 * tp / (tp + fn) if tp + fn else 0.0
            fnr = 100 * fn / (tp + fn) if tp + fn else 0.0
            for key, v in (("fpr_pct", fpr), ("precision_pct", prec), ("recall_pct", rec), ("fnr_pct", fnr)):
                summary[key].setdefault(m, {})[c] = v
            pf, pp, pr, pn = paper_m[c]
            p(f"  {m:9s} {c:13s} FPR {pf:5.2f} | {fpr:5.2f}  prec {pp:6.2f} | {prec:6.2f}  recall {pr:6.2f} | {rec:6.2f}  FNR {pn:5.2f} | {fnr:5.2f}")
        normal = [o for o in outcomes if o.method == m and o.case == "normal"]
        if normal:
            summary["normal_false_alarm_pct"][m] = 100.0 * sum(o.first_kind != "normal" for o in normal) / len(normal)
        delays = {}
        for kind in ("hard_over", "slow_varying", "stuck", "outlier"):
            ds = [o.delay_s for o in outcomes if o.method == m and _true_kind(o.case) == kind and o.delay_s is not None and not o.case.startswith("aftc:")]
            delays[kind] = statistics.median(ds) if ds else None
        summary["median_delay_s"][m] = delays

    # identification
    p(f"\nIdentification  median relative error of the identified size (paper: precision > {PAPER['identification_precision_pct']} %, i.e. error < 2.75 %)")
    for m in methods:
        errs = {"hard_over": [], "slow_varying": [], "slow_varying_k_minus_1": []}
        for o in outcomes:
            if o.method != m or o.case.startswith("aftc:") or o.size_final is None:
                continue
            kind = _true_kind(o.case)
            if kind not in ("hard_over", "slow_varying") or o.first_kind != kind:
                continue
            true = float(o.case.split(":")[1])
            errs[kind].append(100 * abs(o.size_final - true) / abs(true))
            if kind == "slow_varying":
                errs["slow_varying_k_minus_1"].append(100 * abs(o.size_final - true) / abs(true - 1))
        med = {k: (statistics.median(v) if v else None) for k, v in errs.items()}
        summary["identification_error_pct"][m] = med
        p(f"  {m:9s} hard-over bias {_pct(med['hard_over'])} %   gain {_pct(med['slow_varying'])} % (of K; {_pct(med['slow_varying_k_minus_1'])} % of K-1)")

    # AFTC settling
    p(f"\nFig. 10-13, Table 8  AFTC: fault-effect settling s (median over {settle_runs} seeds), strict fault_settling_time_s median, steady-state error deg")
    for m in methods:
        if m == "contrast":
            continue
        for name in AFTC_SCENARIOS:
            os_ = by.get((m, f"aftc:{name}"), [])
            if not os_:
                continue
            eff = [o.effect_settling_s for o in os_]
            effm = statistics.median([e if e is not None else math.inf for e in eff])
            strict = statistics.median([o.fault_settling_s if o.fault_settling_s is not None else math.inf for o in os_])
            sse = statistics.median([o.steady_state_error_deg for o in os_])
            paper_v = PAPER["settling"].get(name.split("_")[0])
            pv = f"{paper_v:.3f}" if paper_v is not None else ("handled" if name.startswith("S") else "  -  ")
            summary["aftc_settling_s"].setdefault(m, {})[name] = {"effect_settling_s": None if math.isinf(effm) else effm, "strict_median_s": None if math.isinf(strict) else strict, "steady_state_error_deg": sse, "paper": paper_v}
            p(f"  {m:9s} {name:12s} paper {pv:>8s} | effect {('never' if math.isinf(effm) else f'{effm:6.3f}'):>7s}   strict {('never' if math.isinf(strict) else f'{strict:6.3f}'):>7s}   sse {sse:6.3f}")
    elapsed = time.perf_counter() - t_start
    p(f"\nsuite: {len(jobs)} closed-loop runs on {executor_label(workers, scheduler)} in {elapsed:.0f} s")
    return {"runs": runs, "settle_runs": settle_runs, "methods": list(methods), "profile": profile, "rate_hz": rate_hz, "elapsed_s": elapsed, "rows": rows, "summary": summary}
