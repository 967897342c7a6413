"""``aftc bench``: the record of speed and size, each figure beside a baseline measured in the same run.

Sections (``aftc bench [SECTION] [--quick] [--json PATH] [--profile]``; all by default):

``decision``
    One decision of ours (the feature vector of a window, Eq. 16 and the witness features,
    then the forest's probabilities), against the naive path on the same windows: pywt's
    ``WaveletPacket`` and ``scipy.stats`` per node, scikit-learn's ``predict_proba`` per row of a
    forest with the shipped model's hyperparameters. Between two decisions 1 MB of other memory
    is touched, as a daemon's other work does, so neither runs from a warm cache.
``diagnoser``
    ``Diagnoser.update`` per sample, at 1 kHz (the paper profile, nominal engine) and at 250 Hz
    (the px4 profile, model-free): mean, p99, p99.9, max, back to back (a warm cache) and paced
    in real time as the daemon meets the samples (it sleeps between them; on this VM a sleep
    of a millisecond costs the caches, and the paced figures are 2-4 times the warm ones),
    with the decision after each answer, and the share of periods that answer and decision
    overrun; and the CPU time per sample of answer and decision together, paced (mean, p99,
    and its share of one core at the stream's rate).
``daemon``
    The simulated vehicle and the daemon as processes over UDP loopback in real time, at 1 kHz
    and at 250 Hz (``--rate-hz`` for the px4 run): the daemon's share of one core while samples
    flowed, its resident memory peak over its life (the daemon's own high-water mark,
    ``VmHWM`` in its summary; not ``ru_maxrss``, which a child started by vfork and exec
    inherits from its parent: this bench's peak) beside the end figure (and its private
    part), the round trip of a sample from the vehicle through the daemon back to the vehicle
    (p50, p99, max), as the vehicle measured it (its summary JSON), and the share of the
    vehicle's steps flown on a fresh correction.

    ``--cpu-quota SHARE [--quota-period-ms MS]`` runs the daemon of both runs as a slow
    computer instead: under a CPU quota (``io.cpu_quota``: SHARE of one core, a cgroup's CPU
    bandwidth) from its start, the vehicle free; printed beside the figures: the quota, the
    throttling counters while loading and while serving (periods, throttled periods, throttled
    time), the longest stall that implies (``period - quota``: each throttled period an answer
    waits through adds up to that to its round trip) and the share of steps flown on a fresh
    correction. ``--quota-runs`` (and the full
    ``aftc bench``, not ``--quick``) add the goal table's two slow computers to the free runs:
    the px4 profile at 250 Hz under 0.10, the paper profile at 1 kHz under 0.25
    (``QUOTA_RUNS``). Where no quota can be set (not root, no cpu controller) one line says why
    and those runs are skipped.
``sim``
    The scenario runner: one 3 s run and a batch of 256, as multiples of real time.
``models``
    Each method's model load time and file sizes.
``suite``
    ``aftc evaluate --suite paper`` as a process, timed whole (the goal's figure); with
    ``--quick`` its worker pool on a sample of its jobs instead, and an upper estimate from it
    (the pool's start and the models' load weigh on a small sample).
``cli``
    ``aftc --help``, Python's start included.

Every run first times the machine (``research.calibration``: a fixed reference step of
interpreted floats, small objects and small NumPy calls, nothing of the project's own code; its
median over 9 repeats, about 1 s, or 3 with ``--quick``, about 0.3 s, and their spread). Its
median is the unit **cal**, and every time is printed also in it (``0.060 ms = 7.1 cal``) and
every share of one core as the CPU it implies per sample (``15.0 % of one core = 17.6 cal per
sample`` at 1 kHz): figures from different days and machines compare as these ratios. The
JSON has the calibration at its top (``calibration``: ``cal_us``, its spread, repeats, version)
and each ratio beside its figure (a key ending in ``_cal``, or ``cpu_cal_per_sample``).

Each figure is printed with the goal it is held to (``GOALS``: issue 20's table, and issue
10's where issue 20 sets none); nothing is asserted: ``--quick`` (shorter runs, for CI) fails
only on errors. ``--profile`` adds a pyinstrument profile of the per-sample path.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aftc_companion.research.calibration import Calibration, measure_calibration

__all__ = ["run_bench", "bench_sim", "bench_daemon", "bench_cli", "SECTIONS", "GOALS", "QUOTA_RUNS"]

SECTIONS = ("decision", "diagnoser", "daemon", "sim", "models", "suite", "cli")

#: The goals on this 2-core machine, figure -> (comparison, goal): issue 20's table, and issue
#: 10's (marked) where issue 20 sets none.
GOALS = {
    "decision_p99_ms": ("<=", 0.5),  # issue 10
    "decision_speedup_median": (">=", 50.0),  # issue 10
    "update_1khz_p999_ms": ("<=", 1.0),  # issue 10
    "daemon_1khz_cpu_pct": ("<=", 15.0),
    "daemon_250hz_cpu_pct": ("<=", 5.0),
    "daemon_peak_rss_mb": ("<=", 150.0),  # the peak over its life (its VmHWM), not the end figure
    "help_s": ("<=", 0.3),
    "latency_1khz_p99_ms": ("<=", 1.0),
    "latency_250hz_p99_ms": ("<=", 2.0),
    "latency_1khz_max_ms": ("<=", 20.0),  # issue 10
    "paper_suite_s": ("<=", 600.0),
    "quota_1khz_fresh_pct": (">=", 99.9),  # steps flown on a fresh correction, under QUOTA_RUNS' share
    "quota_250hz_fresh_pct": (">=", 99.9),
    "sim_single_x": (">=", 30.0),  # issue 10
    "sim_batch_x": (">=", 2000.0),  # issue 10
}

#: The goal table's slow computers: (profile, rate of the px4 run, daemon's share of one core);
#: ``quota_<tag>_fresh_pct`` is held to its goal only under these shares.
QUOTA_RUNS = (("px4", 250.0, 0.10), ("paper", None, 0.25))
#: The simulated vehicle's correction_max_age_ms (sitl_shim.mavlink.config's default, which
#: research does not import; tests/test_bench_quota.py holds the two equal).
VEHICLE_CORRECTION_MAX_AGE_MS = 200.0
_FLUSH = np.ones(1024 * 1024 // 8)  # 1 MB of other memory


def _stats_ms(seconds: list[float] | np.ndarray, cal: Calibration) -> dict:
    """Mean, median, p99, p99.9 and max in ms, each also in cal (``*_cal``), and the count."""
    ms = np.asarray(seconds) * 1e3
    doc = {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max())}
    doc.update({k[:-3] + "_cal": cal.ratio(v * 1e-3) for k, v in list(doc.items())})
    doc["n"] = int(ms.size)
    return doc


def _calibrated(cal: Calibration | None) -> Calibration:
    """``cal``, or (a bench function called on its own) a quick calibration measured now."""
    return cal if cal is not None else measure_calibration(quick=True)


def _ms(cal: Calibration, ms: float | None, digits: int = 3) -> str:
    """``0.060 ms = 7.1 cal``."""
    return "n/a" if ms is None else f"{ms:.{digits}f} ms{cal.text(ms * 1e-3)}"


def _timed(fn: Callable[[int], object], n: int, *, flush: bool) -> list[float]:
    ts = []
    for i in range(n):
        if flush:
            _FLUSH[::8] += 1.0
        t0 = time.perf_counter()
        fn(i)
        ts.append(time.perf_counter() - t0)
    return ts


def _say(text: str = "") -> None:
    print(text, flush=True)


def _verdict(key: str, value: float | None) -> str:
    if value is None or key not in GOALS:
        return ""
    op, goal = GOALS[key]
    ok = value <= goal if op == "<=" else value >= goal
    return f"   [goal {op} {goal:g}: {'met' if ok else 'NOT met'}]"


# --- decision ---------------------------------------------------------------------------


def _windows(n: int) -> tuple[list, list, list]:
    """Real decision inputs: e_l windows and witness histories of a flight with faults."""
    from aftc_companion.core.faults import parse_fault
    from aftc_companion.core.tracker import TrackerConfig, TrackerOutput
    from aftc_companion.research.training import track_trace
    from sitl_shim.scenario import ScenarioConfig, run_scenario

    cfg = ScenarioConfig(seed=7, duration_s=4.0, faults=(parse_fault("hard_over:2@2"), parse_fault("slow_varying:0.95@3")))
    data = run_scenario(cfg).trace.data
    tracked = track_trace(data, TrackerConfig(innovation_gate_rad=0.025))
    el, nu = tracked[:, TrackerOutput.EL], tracked[:, TrackerOutput.NU]
    from sitl_shim import kernel as K

    y = data[:, K.T_PITCH_MEAS]
    ends = np.linspace(1000, data.shape[0] - 1, n).astype(int)
    return [el[k - 199 : k + 1].copy() for k in ends], [y[k - 999 : k + 1].copy() for k in ends], [nu[k - 999 : k + 1].copy() for k in ends]


def bench_decision(quick: bool = False, *, cal: Calibration | None = None) -> dict:
    """One decision of ours against the naive path (see the module docstring)."""
    cal = _calibrated(cal)
    from sklearn.ensemble import RandomForestClassifier

    from aftc_companion.core.feature_sets import FeatureSet, compute_features_one
    from aftc_companion.core.witness import WITNESS_FEATURE_NAMES, witness_features_one
    from aftc_companion.io.models import load_models
    from aftc_companion.research.baselines import reference_features

    n = 200 if quick else 1000
    el, y, nu = _windows(n)
    models = load_models("ours")
    clf_rt = models.classifier
    man = models.manifests["classifier"]

    def ours(i: int) -> None:
        x = compute_features_one(FeatureSet.WITNESS, el[i], y[i], nu[i])
        clf_rt.predict_proba(x)

    for i in range(20):
        ours(i)
    t_ours = _timed(ours, n, flush=True)
    rows = np.stack([compute_features_one(FeatureSet.WITNESS, el[i], y[i], nu[i])[0] for i in range(n)])
    # a scikit-learn forest of the shipped model's hyperparameters, on rows like the real ones
    rng = np.random.default_rng(0)
    X = np.concatenate([rows, rows[rng.integers(n, size=3000)] * rng.lognormal(0, 0.3, (3000, rows.shape[1]))])
    labels = rng.integers(0, 5, X.shape[0])
    leaf = int(man.training.get("min_samples_leaf", 1))
    sk = RandomForestClassifier(n_estimators=man.n_estimators, max_features=man.max_features, min_samples_leaf=leaf, n_jobs=1, random_state=0).fit(X, labels)
    out = np.empty(len(WITNESS_FEATURE_NAMES))

    def naive(i: int) -> None:
        f = reference_features(el[i])
        witness_features_one(y[i], nu[i], out)
        sk.predict_proba(np.concatenate([f, out])[None, :])

    m = 30 if quick else 150
    t_naive = _timed(naive, m, flush=True)
    o, b = _stats_ms(t_ours, cal), _stats_ms(t_naive, cal)
    speed = b["median_ms"] / o["median_ms"]
    _say(f"decision (features + {man.n_estimators}-tree forest), {n} windows of a flight with faults, 1 MB touched between two:")
    _say(f"  ours   median {_ms(cal, o['median_ms'])}  p99 {_ms(cal, o['p99_ms'])}  max {_ms(cal, o['max_ms'])}" + _verdict("decision_p99_ms", o["p99_ms"]))
    _say(f"  naive  median {_ms(cal, b['median_ms'])}  p99 {_ms(cal, b['p99_ms'])}  (pywt WaveletPacket + scipy.stats per node, scikit-learn predict_proba per row)")
    _say(f"  ratio  {speed:.0f} x faster at the median, {b['p99_ms'] / o['p99_ms']:.0f} x at p99" + _verdict("decision_speedup_median", speed))
    return {"ours": o, "naive": b, "speedup_median": speed, "speedup_p99": b["p99_ms"] / o["p99_ms"], "n_trees": man.n_estimators}


# --- diagnoser ----------------------------------------------------------------------------


def _flight_samples(profile: str, n_s: float) -> list:
    from aftc_companion.core.faults import parse_fault
    from aftc_companion.core.samples import quantize_sample
    from sitl_shim.params import SimulationParams
    from sitl_shim.vehicle import Vehicle

    veh = Vehicle(SimulationParams(profile=profile), seed=3, reference=[(0.0, 0.17), (2.0, 0.14)], faults=[parse_fault(f"hard_over:2@{n_s * 0.6:g}")])
    out = []
    for _ in range(round(n_s * 1000)):
        veh.sense()
        if veh.published:
            out.append(quantize_sample(veh.sample()))
        veh.actuate()
    return out


def _paced(d, samples: list, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Feed ``samples`` one per period in real time, as a daemon meets them (the process sleeps
    between samples, and its caches go cold): the cost of each ``update`` (the answer) and of
    the decision that follows it (``run_pending``, zero where none was due), in wall time, and
    the CPU time of the two together (this thread's: not another process's turn on the core)."""
    t_update, t_decide, t_cpu = np.zeros(len(samples)), np.zeros(len(samples)), np.zeros(len(samples))
    clock = time.perf_counter
    cpu = time.thread_time
    nxt = clock()
    for i, s in enumerate(samples):
        nxt += period_s
        c0 = cpu()
        t0 = clock()
        d.update(s)
        t1 = clock()
        if d.decision_pending:
            d.run_pending()
            t_decide[i] = clock() - t1
        t_update[i] = t1 - t0
        t_cpu[i] = cpu() - c0
        rest = nxt - clock()
        if rest > 0:
            time.sleep(rest)
    return t_update, t_decide, t_cpu


def bench_diagnoser(quick: bool = False, profile_run: bool = False, *, cal: Calibration | None = None) -> dict:
    """``Diagnoser.update`` per sample at 1 kHz (nominal) and 250 Hz (model-free): back to back
    (a warm cache), and paced in real time with the decision after each answer (the daemon's
    way, caches cold)."""
    cal = _calibrated(cal)
    from aftc_companion.core.diagnosis import Diagnoser, DiagnoserConfig
    from aftc_companion.io.models import load_models

    models = load_models("ours")
    doc = {}
    for profile, rate in (("paper", 1000.0), ("px4", 250.0)):
        samples = _flight_samples(profile, 4.0 if quick else 12.0)
        warm = Diagnoser(models, DiagnoserConfig())
        for s in samples[:400]:
            warm.update(s)
        d = Diagnoser(models, DiagnoserConfig())
        if profile_run and profile == "paper":
            from pyinstrument import Profiler

            prof = Profiler(interval=0.0002)
            prof.start()
        ts = _timed(lambda i: d.update(samples[i]), len(samples), flush=False)
        if profile_run and profile == "paper":
            prof.stop()
            _say(prof.output_text(unicode=False, color=False)[:6000])
        period_ms = 1e3 / rate
        skip = int(len(ts) * 0.1)
        st = _stats_ms(ts[skip:], cal)
        t_up, t_dec, t_cpu = _paced(Diagnoser(models, DiagnoserConfig()), samples, period_ms * 1e-3)
        paced = _stats_ms(t_up[skip:], cal)
        cpu_st = _stats_ms(t_cpu[skip:], cal)
        both = (t_up + t_dec)[skip:] * 1e3
        dec = t_dec[skip:][t_dec[skip:] > 0]
        dec_st = _stats_ms(dec, cal) if dec.size else None
        over = float(np.mean(both > period_ms)) * 100
        key = "update_1khz_p999_ms" if rate == 1000.0 else None
        mode = d.mode
        _say(f"Diagnoser.update at {rate:g} Hz ({mode}, {len(samples)} samples), back to back: mean {_ms(cal, st['mean_ms'])}  p99 {_ms(cal, st['p99_ms'])}  "
             f"p99.9 {_ms(cal, st['p999_ms'])}  max {_ms(cal, st['max_ms'])}")
        _say(f"  paced in real time (the daemon's way): update mean {_ms(cal, paced['mean_ms'])}  p99 {_ms(cal, paced['p99_ms'])}  p99.9 {_ms(cal, paced['p999_ms'])}  "
             f"max {_ms(cal, paced['max_ms'])}" + (_verdict(key, paced["p999_ms"]) if key else ""))
        if dec_st is not None:
            _say(f"  the decision after the answer: {dec.size} of them, median {_ms(cal, dec_st['median_ms'])}  p99 {_ms(cal, dec_st['p99_ms'])}  max {_ms(cal, dec_st['max_ms'])}; "
                 f"answer + decision over one period ({period_ms:g} ms) in {over:.2f} % of the periods")
        share = 100.0 * cpu_st["mean_ms"] / period_ms
        _say(f"  CPU per sample (answer + decision), paced: mean {cpu_st['mean_ms'] * 1e3:.1f} us{cal.text(cpu_st['mean_ms'] * 1e-3)}  p99 {cpu_st['p99_ms'] * 1e3:.1f} us: "
             f"{share:.1f} % of one core at {rate:g} Hz{cal.share_text(share / 100, rate)} (the diagnoser alone; the daemon adds the link)")
        doc[f"{rate:g}hz"] = {"back_to_back": st, "paced": paced, "cpu_paced": cpu_st, "cpu_share_pct": share, "cpu_cal_per_sample": cal.per_sample(share / 100, rate),
                              "decision": dec_st, "mode": mode, "over_period_pct": over, "period_ms": period_ms, "period_cal": cal.ratio(period_ms * 1e-3)}
    return doc


# --- daemon -------------------------------------------------------------------------------


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _daemon_tag(profile: str, rate_hz: float | None) -> str:
    """``1khz`` for the paper profile, ``250hz`` (or the rate asked) for the px4 one: the key of a run and of its goals."""
    return "1khz" if profile == "paper" else f"{rate_hz or 250:g}hz"


def _counters_text(c) -> str:
    mean_ms = 1e3 * c.throttled_s / c.nr_throttled if c.nr_throttled else 0.0
    return f"{c.nr_throttled} of {c.nr_periods} periods throttled ({100 * c.throttled_fraction:.1f} %), {c.throttled_s:.2f} s stopped in all ({mean_ms:.2f} ms a throttled period)"


def bench_daemon(
    duration_s: float = 60.0,
    profile: str = "paper",
    rate_hz: float | None = None,
    *,
    cal: Calibration | None = None,
    cpu_quota: float | None = None,
    quota_period_ms: float | None = None,
) -> dict:
    """Vehicle and daemon processes over UDP in real time; returns the numbers it printed.

    Both processes' figures come from their summary JSON files (``docs/mavlink.md``,
    ``docs/daemon.md``), the CPU and peak memory over each process's life from ``os.wait4``.
    ``cpu_quota`` (a share of one core; ``quota_period_ms`` its period, default
    ``io.cpu_quota.default_period_ms``) runs the daemon under a CPU quota from its start, the
    vehicle free; where no quota can be set it prints one line and returns ``{"skipped": why}``.
    ``cal`` (default: a quick calibration measured here) gives each figure its ratio.
    """
    import signal
    import tempfile

    from aftc_companion.io.cpu_quota import CpuQuota, QuotaUnavailable
    from aftc_companion.io.processes import read_summary, sitl_summary_line, start_pair

    cal = _calibrated(cal)
    tag = _daemon_tag(profile, rate_hz)
    quota = None if cpu_quota is None else CpuQuota(cpu_quota, quota_period_ms)
    load_before = os.getloadavg()
    vehicle_args = ["--duration", f"{duration_s:g}", "--log-level", "warning", "--profile", profile]
    if rate_hz is not None:
        vehicle_args += ["--rate-hz", f"{rate_hz:g}"]
    with tempfile.TemporaryDirectory(prefix="aftc-bench-") as tmp:
        t_start = time.monotonic()
        try:
            pair = start_pair(
                Path(tmp), vehicle_args=vehicle_args, daemon_args=["--log-level", "info", "--stream-rate-hz", "1000"],  # "companion ready" is an info line
                onboard_port=_free_udp_port(), onboard_local_port=0, gcs_port=_free_udp_port(), gcs_local_port=0, trace=False, daemon_cpu_quota=quota,
            )
        except QuotaUnavailable as exc:
            _say(f"daemon under a CPU quota of {quota.describe()}, {profile} profile: skipped, {exc}")  # type: ignore[union-attr]
            return {"profile": profile, "skipped": str(exc), "quota": quota.as_dict()}  # type: ignore[union-attr]
        ready_s = time.monotonic() - t_start  # the daemon's start and models' load (and the vehicle's spawn)
        at_ready = quota.counters() if quota is not None else None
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
    steps, flown = vehicle["steps"], vehicle["steps_on_correction"]
    fresh_pct = 100 * flown / max(1, steps)
    cpu = 100 * st["stream_cpu_s"] / st["stream_wall_s"] if st.get("stream_wall_s") else math.nan
    load_cpu_s = st.get("models_load_cpu_s") or 0.0
    peak_mb = st.get("peak_rss_mb") or math.nan  # the daemon's own high-water mark (VmHWM), its whole life
    ru_maxrss_mb = pair.daemon.rusage.ru_maxrss / 1024 if pair.daemon.rusage is not None else math.nan  # this process's high-water at the spawn included
    rss_mb = st.get("rss_mb") or math.nan
    received = st["sample_messages"]
    rate = st.get("rate_hz") or 0.0
    free = quota is None  # the goals of the daemon's CPU, memory and round trip are the free machine's
    under = f" under a CPU quota of {quota.describe()}" if quota is not None else ""
    _say(f"daemon over UDP{under}, {profile} profile ({rate:.0f} Hz, {st.get('mode')}), {duration_s:g} s real time; load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    _say(f"  vehicle: {sitl_summary_line(vehicle)}")
    _say(f"  daemon ready {ready_s:.2f} s after its start (its imports and models{', throttled' if quota is not None else ''})")
    _say(f"  received {sum(received.values())} sample messages ({', '.join(f'{k} {v}' for k, v in sorted(received.items()))}); samples {st['samples']}, "
         f"dropped in the daemon's queue {st['link_dropped_in']}, by the kernel {st.get('kernel_drops')} (receive buffer {st.get('receive_buffer_bytes')} bytes), frames lost {st.get('frames_lost')}, samples missing {st.get('samples_missing')}, bad frames {st['bad_frames']}")
    fresh_goal = _verdict(f"quota_{tag}_fresh_pct", fresh_pct) if quota is not None and (profile, quota.share) in {(p, q) for p, _, q in QUOTA_RUNS} else ""
    _say(f"  corrections sent {st['corrections_sent']} (quality -1: {st['corrections_failed']}); steps flown on a fresh correction {flown} of {steps} ({fresh_pct:.3f} %)" + fresh_goal)
    loaded = f" (of it the forests' load, once, on a worker thread: {load_cpu_s:.2f} s)" if load_cpu_s else ""
    _say(f"  daemon cpu {cpu:.1f} % of one core while samples flowed{loaded}{cal.share_text(cpu / 100, rate)} ({st['stream_cpu_s']:.2f} s in {st['stream_wall_s']:.2f} s; "
         f"{st['cpu_time_s']:.1f} s over its {st['wall_time_s']:.1f} s of serving)" + (_verdict(f"daemon_{tag}_cpu_pct", cpu) if free else ""))
    _say(f"  daemon resident memory peak over its life {peak_mb:.0f} MB (loading the forest; its VmHWM)" + (_verdict("daemon_peak_rss_mb", peak_mb) if free else "")
         + f"; at the end {rss_mb:.0f} MB (private {st.get('rss_anon_mb') or math.nan:.0f} MB, the rest shared libraries' pages)")
    quota_doc = None
    if quota is not None:
        whole = quota.counters()
        serving = whole - at_ready
        _say(f"  the quota while serving: {_counters_text(serving)}; while loading: {_counters_text(at_ready)}")
        _say(f"  a throttled daemon waits for its next period: up to {quota.worst_stall_ms:g} ms{cal.text(quota.worst_stall_ms * 1e-3)} (period - quota), "
             f"so an answer may come that much later; the vehicle takes a correction up to {VEHICLE_CORRECTION_MAX_AGE_MS:g} ms old (its correction_max_age_ms)")
        quota_doc = {**quota.as_dict(), "worst_stall_cal": cal.ratio(quota.worst_stall_ms * 1e-3), "loading": at_ready.as_dict(), "serving": serving.as_dict(), "whole": whole.as_dict()}
    p50, p99, mx = vehicle.get("latency_p50_ms"), vehicle.get("latency_p99_ms"), vehicle.get("latency_max_ms")
    if p50 is not None:
        grows = f"; under the quota each throttled period it waits through adds up to {quota.worst_stall_ms:g} ms" if quota is not None else ""
        _say(f"  round trip vehicle -> daemon -> vehicle: p50 {_ms(cal, p50)}  p99 {_ms(cal, p99)}  max {_ms(cal, mx)} over {vehicle['latency_samples']} samples{grows}"
             + (_verdict(f"latency_{tag}_p99_ms", p99) + _verdict(f"latency_{tag}_max_ms", mx) if free else ""))
    _say(f"  vehicle cpu {pair.vehicle.cpu_s:.1f} s over its life ({100 * pair.vehicle.cpu_s / vehicle_life_s:.0f} % of a core)")
    return {
        "profile": profile, "rate_hz": rate, "mode": st.get("mode"), "steps": steps, "samples": st["samples"], "messages_received": sum(received.values()),
        "corrections_sent": st["corrections_sent"], "steps_flown": flown, "fresh_pct": fresh_pct, "overruns": vehicle["overruns"],
        "cpu_pct": cpu, "cpu_cal_per_sample": cal.per_sample(cpu / 100, rate), "models_load_cpu_s": load_cpu_s, "rss_mb": rss_mb, "rss_anon_mb": st.get("rss_anon_mb"), "peak_rss_mb": peak_mb, "ru_maxrss_mb": ru_maxrss_mb,
        "latency_p50_ms": p50, "latency_p99_ms": p99, "latency_max_ms": mx,
        **{f"latency_{k}_cal": None if v is None else cal.ratio(v * 1e-3) for k, v in (("p50", p50), ("p99", p99), ("max", mx))},
        "ready_s": ready_s, "ready_cal": cal.ratio(ready_s), "vehicle_cpu_s": pair.vehicle.cpu_s, "daemon_cpu_s": pair.daemon.cpu_s, "quota": quota_doc,
    }


# --- simulator ----------------------------------------------------------------------------


def bench_sim(batch: int = 256, repeat: int = 20, *, cal: Calibration | None = None) -> dict:
    """Scenario-runner speed; returns the numbers it printed (``cal``: default a quick calibration measured here)."""
    cal = _calibrated(cal)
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
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        run_batch(configs)
        runs.append(time.perf_counter() - t)
    batch_x = batch * base.duration_s / min(runs)
    batch_med_x = batch * base.duration_s / statistics.median(runs)
    _say(f"simulator: JIT compile + first runs {warm_s:.2f} s (cached after the first call per install)")
    _say(f"  one 3 s scenario: median {_ms(cal, single_med * 1e3, 2)} over {repeat} runs -> {single_x:,.0f} x real time" + _verdict("sim_single_x", single_x))
    _say(f"  batch of {batch} x 3 s: best of 5 {_ms(cal, min(runs) * 1e3, 1)} -> {batch_x:,.0f} x real time (median of 5: {batch_med_x:,.0f} x)" + _verdict("sim_batch_x", batch_x))
    return {"single_median_s": single_med, "single_median_cal": cal.ratio(single_med), "single_x": single_x, "batch_s": min(runs), "batch_cal": cal.ratio(min(runs)),
            "batch_x": batch_x, "batch_median_x": batch_med_x, "warmup_s": warm_s}


# --- models, suite, cli -------------------------------------------------------------------


def bench_models(*, cal: Calibration | None = None) -> dict:
    """Each method's model load time and file sizes."""
    cal = _calibrated(cal)
    from aftc_companion.core.method import Method
    from aftc_companion.io.models import default_models_dir, load_models, model_names

    directory = default_models_dir()
    doc = {}
    for method in (Method.OURS, Method.PAPER):
        t = time.perf_counter()
        models = load_models(method)
        load_s = time.perf_counter() - t
        files = {}
        for name in model_names(method).values():
            gz = directory / f"{name}.onnx.gz"
            files[name] = {"stored_bytes": gz.stat().st_size if gz.exists() else (directory / f"{name}.onnx").stat().st_size, "onnx_bytes": next(m.onnx_bytes for m in models.manifests.values() if m.name == name)}
        doc[method.value] = {"load_s": load_s, "load_cal": cal.ratio(load_s), "files": files}
        _say(f"models of {method.value}: loaded in {load_s:.2f} s{cal.text(load_s)}; " + ", ".join(f"{n} {f['stored_bytes'] / 1e6:.2f} MB stored ({f['onnx_bytes'] / 1e6:.1f} MB ONNX)" for n, f in files.items()))
    return doc


def bench_suite(quick: bool = False, *, cal: Calibration | None = None) -> dict:
    """The paper suite: the whole ``aftc evaluate --suite paper`` as a process, timed (full), or
    its worker pool on a sample of its jobs (quick: an estimate, which the pool's start and the
    models' load per worker inflate)."""
    cal = _calibrated(cal)
    if not quick:
        return _bench_whole_suite(cal)
    from aftc_companion.core.diagnosis import METHODS
    from aftc_companion.research.evaluate import _cases, _run_case
    from aftc_companion.research.jobs import run_jobs

    runs, settle_runs = 100, 20
    cases, settle = _cases(runs, settle_runs)
    full = [(m, c, s, f, "paper", None) for m in METHODS for (c, s, f) in cases]
    full += [(m, c, s, f, "paper", None) for m in METHODS if m != "contrast" for (c, s, f) in settle]
    rng = np.random.default_rng(0)
    k = 24 if quick else 96
    sample = [full[i] for i in rng.choice(len(full), size=k, replace=False)]
    workers = os.cpu_count() or 1
    t = time.perf_counter()
    run_jobs(_run_case, sample, workers, None)
    wall = time.perf_counter() - t
    per = wall / k
    projected = per * len(full)
    _say(f"paper suite's pool: {k} of its {len(full)} closed-loop runs on {workers} workers in {wall:.1f} s ({per:.3f} s of wall per run{cal.text(per)}, the pool's start and models loaded per worker included); "
         f"the whole suite at most about {projected / 60:.1f} min{cal.text(projected)} (an estimate: the full bench times the suite itself)")
    return {"sample_runs": k, "suite_runs": len(full), "workers": workers, "wall_s": wall, "wall_cal": cal.ratio(wall), "per_run_s": per, "per_run_cal": cal.ratio(per),
            "projected_s": projected, "projected_cal": cal.ratio(projected)}


def _bench_whole_suite(cal: Calibration) -> dict:
    import tempfile

    with tempfile.TemporaryDirectory(prefix="aftc-bench-") as tmp:
        out = Path(tmp) / "paper.json"
        load0 = os.getloadavg()[0]
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "aftc_companion.apps.cli", "evaluate", "--suite", "paper", "--json", str(out)], capture_output=True, text=True)
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            raise RuntimeError(f"aftc evaluate --suite paper exited {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}")
        line = next((ln for ln in reversed(proc.stdout.splitlines()) if ln.startswith("suite:")), "")
    _say(f"aftc evaluate --suite paper as a process: {wall:.0f} s ({wall / 60:.1f} min){cal.text(wall)} wall, load average {load0:.2f} before; {line}" + _verdict("paper_suite_s", wall))
    return {"wall_s": wall, "wall_cal": cal.ratio(wall), "load_average_before": load0, "summary": line}


def bench_cli(*, cal: Calibration | None = None, repeat: int = 5) -> dict:
    """``aftc --help`` as a process, ``repeat`` times: its median (Python's start included) and spread, in s and in cal."""
    cal = _calibrated(cal)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "aftc_companion.apps.cli", "--help"], capture_output=True, check=True)
        ts.append(time.perf_counter() - t)
    med = statistics.median(ts)
    _say(f"aftc --help: median {med:.3f} s{cal.text(med)} over {repeat} (fastest {min(ts):.3f}, slowest {max(ts):.3f}; python start included)" + _verdict("help_s", med))
    return {"help_s": med, "help_cal": cal.ratio(med), "min_s": min(ts), "max_s": max(ts), "repeat": repeat}


def _bench_daemon_section(args: argparse.Namespace, duration_s: float, cal: Calibration, *, with_quota_runs: bool) -> dict:
    """The daemon's runs: free at 1 kHz and at the px4 rate, or both under ``--cpu-quota``; the
    goal table's quota runs (``QUOTA_RUNS``) added with ``with_quota_runs``. Where no quota can be
    set, one line says why and the quota runs are skipped (``{"skipped": why}``)."""
    from aftc_companion.io.cpu_quota import quota_unavailable_reason

    share = getattr(args, "cpu_quota", None)
    period_ms = getattr(args, "quota_period_ms", None)
    rate_hz = getattr(args, "rate_hz", None) or 250.0
    free_runs = (("paper", None), ("px4", rate_hz))
    doc: dict = {}
    if share is None:
        for i, (profile, rate) in enumerate(free_runs):
            if i:
                _say()
            doc[_daemon_tag(profile, rate)] = bench_daemon(duration_s, profile, rate, cal=cal)
        runs = [(profile, rate, q, None) for profile, rate, q in QUOTA_RUNS] if with_quota_runs else []
    else:
        runs = [(profile, rate, share, period_ms) for profile, rate in free_runs]
    if runs and (reason := quota_unavailable_reason()) is not None:
        if doc:
            _say()
        _say(f"daemon under a CPU quota: skipped, {reason}")
        return {**doc, "quota_skipped": reason}
    for profile, rate, q, period in runs:
        if doc:
            _say()
        doc[f"quota_{_daemon_tag(profile, rate)}"] = bench_daemon(duration_s, profile, rate, cal=cal, cpu_quota=q, quota_period_ms=period)
    return doc


def run_bench(args: argparse.Namespace) -> int:
    """``aftc bench`` from its parsed options; returns the exit code (0 unless a section errs)."""
    quick = bool(getattr(args, "quick", False))
    section = getattr(args, "suite", None) or "all"
    wanted = SECTIONS if section == "all" else (section,)
    duration = getattr(args, "duration", None) or (5.0 if quick else 60.0)
    _say(f"aftc bench ({'quick' if quick else 'full'}) on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    cal = measure_calibration(quick)
    _say(cal.line())
    doc: dict = {"quick": quick, "cores": os.cpu_count(), "load_average": os.getloadavg()[0], "calibration": cal.as_dict()}
    for name in wanted:
        _say()
        if name == "decision":
            doc["decision"] = bench_decision(quick, cal=cal)
        elif name == "diagnoser":
            doc["diagnoser"] = bench_diagnoser(quick, getattr(args, "profile", False), cal=cal)
        elif name == "daemon":
            quota_runs = bool(getattr(args, "quota_runs", False)) or (section == "all" and not quick)
            doc["daemon"] = _bench_daemon_section(args, duration, cal, with_quota_runs=quota_runs)
        elif name == "sim":
            doc["sim"] = bench_sim(batch=getattr(args, "batch", 256), repeat=getattr(args, "repeat", 20) if not quick else 5, cal=cal)
        elif name == "models":
            doc["models"] = bench_models(cal=cal)
        elif name == "suite":
            doc["suite"] = bench_suite(quick, cal=cal)
        elif name == "cli":
            doc["cli"] = bench_cli(cal=cal)
    if getattr(args, "json", None):
        Path(args.json).write_text(json.dumps(doc, indent=2, default=float) + "\n", encoding="utf-8")
    return 0
