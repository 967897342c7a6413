"""``aftc evaluate --suite holdout-imu``: IMU faults on every channel, with one and three IMUs.

An edge module (it needs the simulator). Every run draws, from its own seeded generator, a
12 s flight of the px4 profile's vehicle (PX4's cascade, its estimator and IMU selection, at
250 Hz, ``--imus`` one or three):

- pitch and roll steps to 5-15 deg (random signs) at 2-4 s and 7-9 s, level again 2 s later;
- a pitch-moment gust step in half the runs (1-11 s, up to 0.05 N m);
- vibration x0.5-2 of the RflyMAD-fitted figures;
- one fault of one channel (``gyro_x`` .. ``accel_z``, uniform) of one IMU (uniform over the
  vehicle's) at 3-8 s, off the 1 ms grid, sizes over ranges that PX4's own checks mostly miss:
  bias 0.5-10 deg/s or 0.3-3 m/s^2, gain 1.1-1.5 or 0.5-0.9, drift 0.5-5 deg/s per s or
  0.2-2 m/s^2 per s, an outlier (one raw 1 kHz sample) of 20-200 deg/s or 10-100 m/s^2, stuck
  at the value of the moment, noise x3-10; and fault-free runs;
- seeds 400000 + 10000 x class + 5000 for three IMUs + i: apart from every other suite's.

The companion flies in the loop (``aftc simulate --controller aftc``), its IMU vote fed every
IMU at SCALED_IMU's precision (:func:`~aftc_companion.research.closed_loop.imu_samples`). Per
IMU count and class it prints, for ours: the share of runs whose first IMU detection at or
after the onset has the fault's class (accuracy), the share that names its channel and IMU
(isolation; with three IMUs the vote names the IMU), the share detected at all within 2 s, the
median and 95th percentile delay, the median size error (not of an outlier, which PX4's mean of
the raw samples divides, nor of noise, whose reported ratio of the residual's spread is a lower
bound of the gain), and the runs with an IMU detection before the onset; for PX4 on the same flights (the shim's DataValidator, voter and EKF2
selector, :mod:`sitl_shim.imu_selection`): the share it caught (a failover, a validator's
error flag or the selector's verdict on the faulty sensor's IMU after the onset), the share it
named the IMU of, and its median delay. PX4 names no channel and no class. Fault-free runs
give the share with any IMU detection. There are no paper figures for IMU faults: the paper
diagnoses the pitch output only.

**Tolerance** (three IMUs): every fault run on IMU 0, the one the vehicle flies on, is flown
again with the daemon's opt-in IMU failover in the loop
(:class:`~aftc_companion.research.closed_loop.ImuFailoverLoop`: the IMU named failed gets its
priority 0, which the shim applies as PX4's VehicleIMU does, from the next whole second, and its
voter fails over), and once more without the fault (its twin). Per class it prints the share
failed over (to the right IMU), how long after the onset the failover was asked, and the median
tracking error from the onset on (RMS of pitch and roll to their references) of the twin, of the
run with the fault and of the run with the failover.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time

import numpy as np

from aftc_companion.core.faults import IMU_CHANNELS, FaultSpec
from aftc_companion.research.closed_loop import airborne_at
from aftc_companion.research.jobs import executor_label, run_jobs
from aftc_companion.research.simulate import simulation_params
from sitl_shim import kernel as K
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig

__all__ = ["HOLDOUT_IMU_SEED_BASE", "IMU_KINDS", "holdout_imu_config", "run_holdout_imu_suite"]

HOLDOUT_IMU_SEED_BASE = 400_000
DURATION_S = 12.0
IMU_KINDS = ("normal", "hard_over", "slow_varying", "drift", "outlier", "stuck", "noise")
DETECT_WITHIN_S = 2.0
DEG = math.pi / 180.0


def holdout_imu_config(kind: str, i: int, imus: int) -> ScenarioConfig:
    """The ``i``-th held-out IMU run of a class with ``imus`` IMUs (module docstring); deterministic."""
    k = IMU_KINDS.index(kind)
    rng = np.random.default_rng([HOLDOUT_IMU_SEED_BASE, k, imus, i])

    def signed(lo, hi):
        return float(rng.choice((-1.0, 1.0)) * rng.uniform(lo, hi))

    t1, t2 = float(rng.uniform(2.0, 4.0)), float(rng.uniform(7.0, 9.0))
    ref = (
        ReferenceStep(t_s=0.0, pitch_rad=0.0),
        ReferenceStep(t_s=t1, pitch_rad=signed(5, 15) * DEG),
        ReferenceStep(t_s=t1 + 2.0, pitch_rad=0.0),
        ReferenceStep(t_s=t2, pitch_rad=0.0, roll_rad=signed(5, 15) * DEG),
        ReferenceStep(t_s=t2 + 2.0, pitch_rad=0.0),
    )
    gusts = (GustStep(t_s=float(rng.uniform(1.0, 11.0)), moment_nm=float(rng.uniform(-0.05, 0.05))),) if rng.random() < 0.5 else ()
    vibration = float(rng.uniform(0.5, 2.0))
    imu = int(rng.integers(imus))
    channel = IMU_CHANNELS[int(rng.integers(len(IMU_CHANNELS)))]
    gyro = channel.startswith("gyro")
    t_f = float(rng.uniform(3.0, 8.0))
    if kind == "hard_over":
        size = signed(0.5, 10.0) if gyro else signed(0.3, 3.0)
    elif kind == "slow_varying":
        size = float(rng.uniform(1.1, 1.5) if rng.random() < 0.5 else rng.uniform(0.5, 0.9))
    elif kind == "drift":
        size = signed(0.5, 5.0) if gyro else signed(0.2, 2.0)
    elif kind == "outlier":
        size = signed(20.0, 200.0) if gyro else signed(10.0, 100.0)
    elif kind == "noise":
        size = float(rng.uniform(3.0, 10.0))
    else:
        size = None
    faults = () if kind == "normal" else (FaultSpec.from_display(kind, size, t_f, sensor=channel, imu=imu),)
    sim = simulation_params(profile="px4", imus=imus)
    sim = sim.model_copy(update={"px4": sim.px4.with_vibration(vibration)})
    seed = HOLDOUT_IMU_SEED_BASE + 10_000 * k + (5_000 if imus == 3 else 0) + i
    return ScenarioConfig(controller="aftc", seed=seed, duration_s=DURATION_S, reference=ref, gusts=gusts, faults=faults, sim=sim)


def _px4_caught(trace, fault: FaultSpec | None) -> dict | None:
    """PX4's first verdict on the faulty sensor (gyro or accelerometer) at or after the onset:
    a failover, a validator's error flag on an IMU, or the EKF2 selector's verdict; with the IMU
    it names (-2: the selector's "IMU unknown")."""
    if fault is None:
        return None
    gyro = fault.sensor.startswith("gyro")
    d, t = trace.data, trace["time_s"]
    after = t >= fault.t_s
    first_flag = K.T_GYRO_FLAGS if gyro else K.T_ACC_FLAGS
    flags = d[:, first_flag : first_flag + 3]
    verdict = d[:, K.T_GYRO_FAULTY if gyro else K.T_ACC_FAULTY]
    failover = d[:, K.T_GYRO_FAILOVER if gyro else K.T_ACC_FAILOVER]
    first = None
    for k in np.flatnonzero(after & ((flags != 0).any(axis=1) | (verdict != -1) | (failover >= 0))):
        if failover[k] >= 0:
            imu = int(failover[k])
        elif verdict[k] != -1:
            imu = int(verdict[k])
        else:
            imu = int(np.flatnonzero(flags[k] != 0)[0])
        first = {"t_s": float(t[k]), "imu": imu}
        break
    return first


def _tracking_rms_deg(trace, from_s: float) -> float:
    """The attitude's tracking error from ``from_s`` on: RMS of the true pitch's and roll's
    distance to their references (deg)."""
    d = trace.data
    w = d[:, K.T_TIME] >= from_s
    e2 = (d[w, K.T_PITCH_TRUE] - d[w, K.T_REF]) ** 2 + (d[w, K.T_ROLL_TRUE] - d[w, K.T_REF_ROLL]) ** 2
    return math.degrees(math.sqrt(float(np.mean(e2)))) if e2.size else math.nan


def _run(args) -> dict:
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.research.closed_loop import run_aftc

    kind, i, imus = args
    cfg = holdout_imu_config(kind, i, imus)
    res = run_aftc(cfg, None, DiagnoserConfig(), airborne_at_s=airborne_at(cfg))
    fault = cfg.faults[0] if cfg.faults else None
    imu_dets = [d for d in res.detections if d.get("sensor") in IMU_CHANNELS]
    return {
        "kind": kind, "i": i, "imus": imus, "seed": cfg.seed,
        "fault": fault.to_json() if fault else None,
        "detections": imu_dets,
        "unreported": [o for o in res.unreported if o.get("sensor") in IMU_CHANNELS],
        "px4": _px4_caught(res.trace, fault),
        "tracking_rms_deg": _tracking_rms_deg(res.trace, fault.t_s) if fault else None,
    }


def _run_tolerance(args) -> dict:
    """A run whose fault is on the IMU the vehicle flies on, flown again with the daemon's IMU
    failover in the loop, and without the fault (its twin): the tracking error of each."""
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.research.closed_loop import run_aftc

    kind, i, imus = args
    cfg = holdout_imu_config(kind, i, imus)
    fault = cfg.faults[0]
    res = run_aftc(cfg, None, DiagnoserConfig(), airborne_at_s=airborne_at(cfg), failover=True)
    twin_cfg = cfg.model_copy(update={"faults": ()})
    twin = run_aftc(twin_cfg, None, DiagnoserConfig(), airborne_at_s=airborne_at(twin_cfg))
    reqs = [r for r in res.failover.requests if r.outcome == "confirmed"]
    return {
        "kind": kind, "i": i, "imus": imus,
        "failover": reqs[0].to_json() if reqs else None,
        "failover_right_imu": bool(reqs) and reqs[0].imu == fault.imu,
        "tracking_rms_deg": _tracking_rms_deg(res.trace, fault.t_s),
        "twin_tracking_rms_deg": _tracking_rms_deg(twin.trace, fault.t_s),
    }


def _pct(n: int, of: int) -> float:
    return 100.0 * n / of if of else math.nan


def _summarise(imus: int, kind: str, runs: list[dict]) -> dict:
    row: dict = {"suite": "holdout-imu", "imus": imus, "fault": kind, "runs": len(runs)}
    if kind == "normal":
        row["false_alarm_pct"] = _pct(sum(1 for r in runs if r["detections"]), len(runs))
        row["unreported"] = sum(len(r["unreported"]) for r in runs)
        return row
    correct = isolated = detected = early = 0
    delays, errors, px4_delays = [], [], []
    px4_caught = px4_named = 0
    for r in runs:
        f = r["fault"]
        dets = r["detections"]
        if any(d["t_s"] < f["t_s"] for d in dets):
            early += 1
        after = [d for d in dets if d["t_s"] >= f["t_s"]]
        first = after[0] if after else None
        if first is not None and first["t_s"] - f["t_s"] <= DETECT_WITHIN_S:
            detected += 1
            delays.append(first["t_s"] - f["t_s"])
            if first["kind"] == kind:
                correct += 1
                if f["size"] is not None and first.get("size_est") is not None and kind not in ("outlier", "noise"):
                    errors.append(abs(first["size_est"] - f["size"]) / abs(f["size"]))
            if first["sensor"] == f["sensor"] and first.get("imu") == f["imu"]:
                isolated += 1
        p = r["px4"]
        if p is not None and p["t_s"] - f["t_s"] <= DETECT_WITHIN_S:
            px4_caught += 1
            px4_delays.append(p["t_s"] - f["t_s"])
            px4_named += p["imu"] == f["imu"]
    n = len(runs)
    row.update(
        accuracy_pct=_pct(correct, n), isolation_pct=_pct(isolated, n), detected_pct=_pct(detected, n), early_pct=_pct(early, n),
        delay_median_s=statistics.median(delays) if delays else None, delay_p95_s=float(np.percentile(delays, 95)) if delays else None,
        size_error_median_pct=100.0 * statistics.median(errors) if errors else None,
        px4_caught_pct=_pct(px4_caught, n), px4_imu_named_pct=_pct(px4_named, n), px4_delay_median_s=statistics.median(px4_delays) if px4_delays else None,
    )
    return row


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def run_holdout_imu_suite(runs: int = 40, workers: int | None = None, imus: tuple[int, ...] = (1, 3), out=sys.stdout, scheduler: str | None = None) -> dict:
    """Fly ``runs`` runs per class and IMU count; print the table; return the JSON document."""
    workers = workers or os.cpu_count() or 1
    jobs = [(kind, i, n) for n in imus for kind in IMU_KINDS for i in range(runs)]
    # tolerance: the runs of three IMUs whose fault is on IMU 0, the one the vehicle flies on
    flown = [job for job in jobs if job[2] == 3 and job[0] != "normal" and holdout_imu_config(*job).faults[0].imu == 0]
    t0 = time.perf_counter()
    results = run_jobs(_run, jobs, workers, scheduler=scheduler, models=False)
    tolerance = run_jobs(_run_tolerance, flown, workers, scheduler=scheduler, models=False) if flown else []
    wall = time.perf_counter() - t0
    rows = []
    for n in imus:
        for kind in IMU_KINDS:
            rows.append(_summarise(n, kind, [r for r in results if r["imus"] == n and r["kind"] == kind]))
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"Held-out IMU faults: {runs} runs a class of 12 s, px4 profile at 250 Hz, every channel, ours (the IMU vote) beside PX4's own checks on the same flights")
    for n in imus:
        p(f"\n{n} IMU{'s' if n > 1 else ''}: class         ours: accuracy  isolation  detected  delay med/p95 (s)  size err  early   PX4: caught  IMU named  delay med (s)")
        for row in (r for r in rows if r["imus"] == n):
            if row["fault"] == "normal":
                p(f"  {'fault-free':13s}  runs with an IMU detection {row['false_alarm_pct']:.1f} %, below the reportable size {row['unreported']}")
                continue
            p(f"  {row['fault']:13s}  {_fmt(row['accuracy_pct'], '7.1f')} %  {_fmt(row['isolation_pct'], '7.1f')} %  {_fmt(row['detected_pct'], '6.1f')} %  "
              f"{_fmt(row['delay_median_s'], '6.3f')} / {_fmt(row['delay_p95_s'], '6.3f')}  {_fmt(row['size_error_median_pct'], '6.1f')} %  {_fmt(row['early_pct'], '4.1f')} %   "
              f"{_fmt(row['px4_caught_pct'], '6.1f')} %  {_fmt(row['px4_imu_named_pct'], '6.1f')} %  {_fmt(row['px4_delay_median_s'], '6.3f')}")
    tol_rows = _tolerance_rows(results, tolerance)
    if tol_rows:
        p("\nTolerance, 3 IMUs, the faults of IMU 0 (the one the vehicle flies on), flown again with the daemon's opt-in failover (imu_failover) in the loop")
        p("and without the fault (the twin); tracking error from the onset on, RMS of pitch and roll to their references (deg), medians:")
        p(f"  {'class':13s}  runs  failed over  right IMU  asked after (s)   twin  with the fault  with failover")
        for r in tol_rows:
            p(f"  {r['fault']:13s}  {r['runs']:4d}  {_fmt(r['failover_pct'], '.1f'):>9s} %  {_fmt(r['right_imu_pct'], '.1f'):>7s} %  {_fmt(r['failover_delay_median_s'], '.3f'):>15s}  "
              f"{_fmt(r['twin_rms_deg'], '.2f'):>5s}  {_fmt(r['fault_rms_deg'], '.2f'):>14s}  {_fmt(r['failover_rms_deg'], '.2f'):>13s}")
    p(f"\nsuite: {len(jobs) + 2 * len(flown)} runs on {executor_label(workers, scheduler)} in {wall:.0f} s")
    return {"suite": "holdout-imu", "runs_per_class": runs, "imus": list(imus), "rows": rows, "tolerance": tol_rows, "runs": results, "tolerance_runs": tolerance,
            "wall_s": wall, "executor": executor_label(workers, scheduler), "seed_base": HOLDOUT_IMU_SEED_BASE}


def _tolerance_rows(results: list[dict], tolerance: list[dict]) -> list[dict]:
    """Per class: the runs of IMU 0's faults, how many failed over (to the right IMU), after
    how long, and the median tracking errors of the twin, the faulted run and the failed-over one."""
    by_key = {(r["kind"], r["i"], r["imus"]): r for r in results}
    rows = []
    for kind in IMU_KINDS[1:]:
        tol = [t for t in tolerance if t["kind"] == kind]
        if not tol:
            continue
        faulted = [by_key[(t["kind"], t["i"], t["imus"])] for t in tol]
        delays = [t["failover"]["t_s"] - f["fault"]["t_s"] for t, f in zip(tol, faulted) if t["failover"] is not None]
        med = lambda xs: statistics.median(xs) if xs else None  # noqa: E731
        rows.append({
            "imus": 3, "fault": kind, "runs": len(tol),
            "failover_pct": _pct(sum(t["failover"] is not None for t in tol), len(tol)),
            "right_imu_pct": _pct(sum(t["failover_right_imu"] for t in tol), len(tol)),
            "failover_delay_median_s": med(delays),
            "twin_rms_deg": med([t["twin_tracking_rms_deg"] for t in tol]),
            "fault_rms_deg": med([f["tracking_rms_deg"] for f in faulted]),
            "failover_rms_deg": med([t["tracking_rms_deg"] for t in tol]),
        })
    return rows
