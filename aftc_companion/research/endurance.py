"""``aftc evaluate --suite endurance``: false alarms per flight hour, measured at fleet scale.

An edge module (it needs the simulator). A pilot switches off a monitor that cries wolf, so
the figure a user asks first is how often it alarms when nothing is wrong, in alarms per
flight hour. The suites of short runs (3-20 s) cannot tell one alarm an hour from one in a
hundred hours; this campaign flies long flights across the envelope a user flies, the
companion in the loop in process (:func:`~aftc_companion.research.closed_loop.aftc_step`),
and counts what a user would see.

Each flight (``FLIGHT_S``, five minutes) draws from its own generator (seed
``ENDURANCE_SEED_BASE + i``, below the training seeds, disjoint from every other suite's):

- a programme of segments of 4-20 s: hover, attitude steps (pitch, and roll in the px4
  profile) to +-15 deg, sines (2-10 deg, 0.1-1 Hz, as 50 Hz reference steps), doublets
  (3-12 deg, 0.3-1.5 s a side) and aggressive steps between +-20 and +-30 deg (a change of up
  to 60 deg, PX4's attitude loop at 160-200 deg/s, near MC_PITCHRATE_MAX's 220);
- gusts: a pitch moment of up to 0.02 N m for 0.5-5 s, 2-8 a flight;
- the px4 profile's turbulence and vibration scaled by 0.5-2 (their defaults are fitted to the
  real hover logs), its thrust coefficient by 0.85-1 (a battery that has sagged: constant
  over the flight, a sag within it is not modelled), and in both profiles the seed of the
  model perturbation and every sensor noise;
- in ``FAULT_SHARE`` of the flights one fault at a random time in 30 s .. the end - 30 s, of a
  random class with the held-out suite's sizes, to measure the detection power at the same
  settings.

**A false alarm a user sees** is a detection of a fault or an unknown anomaly (reported at
WARNING or above, and for a fault compensated) in a fault-free flight, or before the onset in
a faulty one; the flight hours counted are that fault-free time. Changes below the reportable
size (``min_report``) are counted apart (``unreported``): they are logged, not shown. The rate
is given with its one-sided 95 % upper bound (Poisson: ``chi2.ppf(0.95, 2 n + 2) / 2`` per
hour, 3.0 / T for none), per kind; every alarm is a JSON row with its flight, seed and time,
and the command that flies that flight alone (``aftc simulate --endurance-flight I``).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from aftc_companion.core.diagnosis import DiagnoserConfig, Method
from aftc_companion.core.faults import IMU_CHANNELS, FaultSpec
from aftc_companion.research.jobs import executor_label, run_jobs, worker_models
from sitl_shim.params import SimulationParams
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig

__all__ = ["ENDURANCE_SEED_BASE", "FLIGHT_S", "endurance_config", "fly_endurance", "poisson_upper", "run_endurance_suite"]

ENDURANCE_SEED_BASE = 600_000
MAX_FLIGHTS = 100_000  # the seed range 600000-699999 (harm 500000+, Monte Carlo 700000+, held-out 900000+)
FLIGHT_S = 300.0
FAULT_SHARE = 0.2
FAULT_KINDS = ("hard_over", "slow_varying", "stuck", "outlier")
#: A fault counts as detected when the first fault detection after its onset is its class
#: within this long (s); the held-out suites' delays are 1-60 ms.
DETECT_WITHIN_S = 1.0
DEG = math.pi / 180.0
_SINE_STEP_S = 0.02


def _programme(rng: np.random.Generator, duration_s: float, roll: bool) -> list[tuple[float, float, float]]:
    """Reference steps (t_s, pitch_rad, roll_rad) of one flight's manoeuvres."""
    steps: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
    t = float(rng.uniform(2.0, 6.0))  # a hover first
    while t < duration_s:
        seg = float(rng.uniform(4.0, 20.0))
        kind = rng.choice(("hover", "step", "sine", "doublet", "aggressive"), p=(0.2, 0.35, 0.15, 0.15, 0.15))
        axis_roll = bool(rng.random() < 0.5) and roll  # drawn in both profiles: the same programme, on pitch where roll is not flown

        def at(tk: float, angle_deg: float) -> None:
            steps.append((tk, 0.0, angle_deg * DEG) if axis_roll else (tk, angle_deg * DEG, 0.0))

        if kind == "hover":
            at(t, 0.0)
        elif kind == "step":
            at(t, float(rng.uniform(-15.0, 15.0)))
        elif kind == "aggressive":
            at(t, float(rng.choice((-1.0, 1.0)) * rng.uniform(20.0, 30.0)))
            at(t + seg / 2, float(rng.choice((-1.0, 1.0)) * rng.uniform(20.0, 30.0)))
        elif kind == "sine":
            amp, freq = float(rng.uniform(2.0, 10.0)), float(rng.uniform(0.1, 1.0))
            for tk in np.arange(t, min(t + seg, duration_s), _SINE_STEP_S):
                at(float(tk), amp * math.sin(2 * math.pi * freq * (tk - t)))
            at(min(t + seg, duration_s), 0.0)
        else:  # doublet
            amp, side = float(rng.uniform(3.0, 12.0)), float(rng.uniform(0.3, 1.5))
            at(t, amp)
            at(t + side, -amp)
            at(t + 2 * side, 0.0)
        t += seg
    return [s for s in steps if s[0] < duration_s]


def _fault(rng: np.random.Generator, duration_s: float) -> FaultSpec:
    """One fault of a random class at a random time, the held-out suite's sizes."""
    kind = str(rng.choice(FAULT_KINDS))
    t_f = float(rng.uniform(30.0, duration_s - 30.0))
    sign = float(rng.choice((-1.0, 1.0)))
    if kind == "hard_over":
        return FaultSpec.from_display(kind, sign * float(rng.uniform(1.3, 5.0)), t_f)
    if kind == "slow_varying":
        gain = rng.uniform(0.90, 0.97) if rng.random() < 0.5 else rng.uniform(1.04, 1.10)
        return FaultSpec.from_display(kind, float(gain), t_f)
    if kind == "outlier":
        return FaultSpec.from_display(kind, sign * float(rng.uniform(10.0, 50.0)), t_f)
    return FaultSpec.from_display(kind, None, t_f)


def endurance_config(i: int, profile: str = "paper", rate_hz: float | None = None, imus: int | None = None, duration_s: float = FLIGHT_S) -> ScenarioConfig:
    """The ``i``-th endurance flight (see the module docstring); deterministic. The profile
    changes the sensing and the controller: the same programme, gusts and fault in both (roll
    steps only in the px4 profile, whose firmware flies roll)."""
    if not 0 <= i < MAX_FLIGHTS:
        raise ValueError(f"an endurance flight is numbered 0..{MAX_FLIGHTS - 1}, got {i}")
    rng = np.random.default_rng([ENDURANCE_SEED_BASE, i])
    px4 = profile == "px4"
    reference = _programme(rng, duration_s, roll=px4)
    gusts: list[GustStep] = []
    for _ in range(int(rng.integers(2, 9))):
        t_g = float(rng.uniform(1.0, duration_s - 1.0))
        gusts += [GustStep(t_s=t_g, moment_nm=float(rng.uniform(-0.02, 0.02))), GustStep(t_s=min(duration_s, t_g + float(rng.uniform(0.5, 5.0))), moment_nm=0.0)]
    faulty = rng.random() < FAULT_SHARE
    fault = _fault(rng, duration_s) if faulty else None
    envelope = rng.uniform((0.5, 0.5, 0.85), (2.0, 2.0, 1.0))  # turbulence, vibration, thrust (px4)
    sim = SimulationParams(profile=profile, rate_hz=rate_hz, imus=imus)
    if px4:
        p = sim.px4
        turbulence, vibration, thrust = (float(x) for x in envelope)
        sim = sim.model_copy(update={
            "px4": p.with_vibration(vibration).model_copy(update={"turbulence_moment_nm": p.turbulence_moment_nm * turbulence}),
            "plant": sim.plant.model_copy(update={"thrust_coeff_n_s2": sim.plant.thrust_coeff_n_s2 * thrust}),
        })
    return ScenarioConfig(
        controller="aftc",
        seed=ENDURANCE_SEED_BASE + i,
        duration_s=duration_s,
        reference=tuple(ReferenceStep(t_s=t, pitch_rad=p, roll_rad=r) for t, p, r in reference),
        gusts=tuple(sorted(gusts, key=lambda g: g.t_s)),
        faults=() if fault is None else (fault,),
        sim=sim,
    )


def fly_endurance(config: ScenarioConfig, models, diagnoser_config: DiagnoserConfig | None = None):
    """Fly ``config`` with the companion in the loop, keeping no trace; the Diagnoser (its
    ``detections``, ``observations`` and counters) at the end."""
    from aftc_companion.research.closed_loop import aftc_loop, aftc_step, airborne_at

    veh, diag = aftc_loop(config, models, diagnoser_config, airborne_at_s=airborne_at(config))
    for _ in range(config.n_steps):
        aftc_step(veh, diag)
    return diag


def _flight(args) -> dict:
    i, profile, rate_hz, imus, duration_s = args
    cfg = endurance_config(i, profile, rate_hz, imus, duration_s)
    t0 = time.process_time()
    diag = fly_endurance(cfg, worker_models()[Method.OURS], DiagnoserConfig())
    fault = cfg.faults[0] if cfg.faults else None
    return {
        "flight": i,
        "seed": cfg.seed,
        "profile": profile,
        "rate_hz": cfg.sim.stream_rate_hz,
        "imus": cfg.sim.imu_count,
        "duration_s": cfg.duration_s,
        "fault": None if fault is None else fault.to_json(),
        "detections": [d.to_json() for d in diag.detections],
        "unreported": dict(diag.unreported),
        "cpu_s": time.process_time() - t0,
    }


def poisson_upper(n: int, hours: float, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound of a Poisson rate from ``n`` events in ``hours``."""
    from scipy.stats import chi2

    return float(chi2.ppf(confidence, 2 * n + 2) / 2.0 / hours) if hours > 0 else math.inf


def _alarms(flight: dict) -> tuple[list[dict], float]:
    """(the user-visible false alarms of a flight, its fault-free hours)."""
    fault = flight["fault"]
    t_end = flight["duration_s"] if fault is None else fault["t_s"]
    alarms = [d for d in flight["detections"] if d["kind"] != "normal" and d["t_s"] < t_end]
    return alarms, t_end / 3600.0


def _first_after_onset(flight: dict) -> dict | None:
    """The first fault detection at or after the flight's fault onset (None: none, or no fault)."""
    fault = flight["fault"]
    sensor = _sensor_of(fault) if fault else None
    after = [d for d in flight["detections"] if d["kind"] != "normal" and d["t_s"] >= fault["t_s"] and _sensor_of(d) == sensor] if fault else []
    return after[0] if after else None


def _sensor_of(d: dict) -> str:
    """A detection's or a fault's sensor: ``pitch``, ``imu1.gyro_y``, ``imu?.gyro_y`` (the IMU vote's "an IMU unknown")."""
    sensor, imu = d.get("sensor", "pitch"), d.get("imu")
    if sensor not in IMU_CHANNELS:
        return sensor
    return f"imu{imu}.{sensor}" if imu is not None else f"imu?.{sensor}"


def _detected(flight: dict, within_s: float = DETECT_WITHIN_S) -> bool:
    """Whether the flight's fault was first detected as its class, within ``within_s`` of its onset."""
    first = _first_after_onset(flight)
    return first is not None and first["kind"] == flight["fault"]["kind"] and first["t_s"] - flight["fault"]["t_s"] <= within_s


def reflow_command(flight: dict) -> str:
    """The command that flies one endurance flight alone."""
    rate = "" if flight["profile"] == "paper" else f" --rate-hz {flight['rate_hz']:g}"
    return f"aftc simulate --controller aftc --profile {flight['profile']}{rate} --endurance-flight {flight['flight']} --duration {flight['duration_s']:g} --json -"


def summarise(flights: list[dict]) -> dict:
    """The campaign's figures from its flights (see the module docstring)."""
    hours, rows, by_kind, by_sensor, unreported = 0.0, [], Counter(), Counter(), Counter()
    for f in flights:
        alarms, h = _alarms(f)
        hours += h
        for d in alarms:
            by_kind[d["kind"]] += 1
            by_sensor[_sensor_of(d)] += 1
            rows.append({"flight": f["flight"], "seed": f["seed"], "t_s": d["t_s"], "kind": d["kind"], "sensor": _sensor_of(d), "size_est": d["size_est"], "withdrawn_later": any(x.get("withdrawn") == d["kind"] and x["t_s"] > d["t_s"] for x in f["detections"]), "reflow": reflow_command(f)})
        unreported.update(f["unreported"])
    n = len(rows)
    faults = [f for f in flights if f["fault"] is not None]
    power: dict[str, dict] = {}
    for kind in FAULT_KINDS:
        of_kind = [f for f in faults if f["fault"]["kind"] == kind]
        if of_kind:
            hit = sum(1 for f in of_kind if _detected(f))
            ever = sum(1 for f in of_kind if _detected(f, math.inf))
            power[kind] = {"flights": len(of_kind), "detected": hit, "detected_pct": 100.0 * hit / len(of_kind), "detected_ever": ever}
    return {
        "flights": len(flights),
        "flight_hours": sum(f["duration_s"] for f in flights) / 3600.0,
        "fault_free_hours": hours,
        "false_alarms": n,
        "per_hour": n / hours if hours else math.nan,
        "per_hour_upper95": poisson_upper(n, hours),
        "by_kind": {k: {"alarms": by_kind[k], "per_hour": by_kind[k] / hours if hours else math.nan, "per_hour_upper95": poisson_upper(by_kind[k], hours)} for k in (*FAULT_KINDS, "unknown")},
        # by sensor: the attitude output's pitch, and each IMU channel the IMU vote named
        "by_sensor": {k: {"alarms": v, "per_hour": v / hours if hours else math.nan, "per_hour_upper95": poisson_upper(v, hours)} for k, v in sorted(by_sensor.items())},
        "unreported": dict(unreported),
        "detection": power,
        "alarms": rows,
        # every fault flown, with the first fault detection after its onset (a gain that starts
        # at a level attitude makes no error until the attitude moves)
        "faults": [{"flight": f["flight"], "seed": f["seed"], **f["fault"], "first_detection": _first_after_onset(f), "reflow": reflow_command(f)} for f in faults],
    }


def _flown_before(rows: Path, n: int, profile: str, rate_hz: float | None, imus: int | None, flight_s: float) -> dict[int, dict]:
    """The flights of this campaign (its first ``n``, the same profile, rate, IMUs and length)
    already in the rows file, by index; a torn last line (an interrupted write) is skipped."""
    if not rows.exists():
        return {}
    probe = endurance_config(0, profile, rate_hz, imus, flight_s)
    same = (profile, probe.sim.stream_rate_hz, probe.sim.imu_count, probe.duration_s)
    done: dict[int, dict] = {}
    for line in rows.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict) and (r.get("profile"), r.get("rate_hz"), r.get("imus"), r.get("duration_s")) == same and 0 <= r.get("flight", -1) < n:
            done[r["flight"]] = r
    return done


def run_endurance_suite(hours: float, profile: str = "paper", rate_hz: float | None = None, imus: int | None = None, workers: int | None = None, scheduler: str | None = None,
                        models_dir=None, out=sys.stdout, progress: bool | None = None, flight_s: float = FLIGHT_S, rows: Path | None = None) -> dict:
    """Fly ``hours`` of endurance flights (``ceil(hours * 3600 / flight_s)`` of them), print the
    false alarms per flight hour and the detection power; return the JSON document.

    ``rows``: a JSON-lines file that each flight's row is appended to as it lands; the flights of
    the same campaign already in it are not flown again (an interrupted campaign resumes where
    it stopped: each flight is fixed by its index, its seed and the campaign's settings)."""
    from aftc_companion.research.training import progress_bar

    n = max(1, math.ceil(hours * 3600.0 / flight_s))
    if n > MAX_FLIGHTS:
        raise ValueError(f"--hours {hours:g}: at most {MAX_FLIGHTS * flight_s / 3600:g} hours ({MAX_FLIGHTS} flights of {flight_s:g} s)")
    workers = workers or os.cpu_count() or 1
    before = _flown_before(rows, n, profile, rate_hz, imus, flight_s) if rows is not None else {}
    jobs = [(i, profile, rate_hz, imus, flight_s) for i in range(n) if i not in before]
    t0 = time.perf_counter()
    with (open(rows, "a", encoding="utf-8") if rows is not None else contextlib.nullcontext()) as sink, \
            progress_bar(len(jobs), f"endurance {profile}", progress, unit="flight") as bar:

        def landed(r: dict) -> None:
            if sink is not None:
                sink.write(json.dumps(r) + "\n")
                sink.flush()
            bar.update(1)

        flown = run_jobs(_flight, jobs, workers, models_dir, scheduler=scheduler, on_result=landed) if jobs else []
    wall = time.perf_counter() - t0
    flights = sorted([*before.values(), *flown], key=lambda f: f["flight"])
    doc = summarise(flights)
    rate = flights[0]["rate_hz"]
    flown_hours = sum(f["duration_s"] for f in flown) / 3600.0
    doc.update(suite="endurance", profile=profile, rate_hz=rate, imus=imus, flight_s=flight_s, wall_s=wall,
               flight_hours_per_wall_hour=flown_hours / (wall / 3600.0) if flown else None, resumed_flights=len(before),
               executor=executor_label(workers, scheduler), cpu_s=sum(f["cpu_s"] for f in flights), seed_base=ENDURANCE_SEED_BASE)
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"Endurance: {n} flights of {flight_s / 60:g} min, {profile} profile at {rate:g} Hz"
      f"{'' if imus is None else f', {imus} IMUs'}, ours; {sum(1 for f in flights if f['fault'])} with a fault   [{doc['flight_hours']:.2f} flight hours]")
    p(f"  user-visible false alarms: {doc['false_alarms']} in {doc['fault_free_hours']:.2f} fault-free hours = {doc['per_hour']:.4f} per flight hour, "
      f"95 % upper bound {doc['per_hour_upper95']:.4f}")
    for kind, row in doc["by_kind"].items():
        p(f"    {kind:13s} {row['alarms']:4d}   {row['per_hour']:.4f} per hour   upper {row['per_hour_upper95']:.4f}")
    sensors = ", ".join(f"{k} {row['alarms']}" for k, row in doc["by_sensor"].items())
    p(f"  by sensor: {sensors or 'none'}")
    p(f"  below the reportable size (logged, not shown): {sum(doc['unreported'].values())} {dict(sorted(doc['unreported'].items()))}")
    for kind, row in doc["detection"].items():
        p(f"  faults flown, {kind:13s} detected as such within {DETECT_WITHIN_S:g} s: {row['detected']} of {row['flights']} ({row['detected_pct']:.1f} %), at all: {row['detected_ever']}")
    for a in doc["alarms"][:20]:
        p(f"  alarm: flight {a['flight']} (seed {a['seed']}) {a['kind']} at {a['t_s']:.3f} s{' (withdrawn)' if a['withdrawn_later'] else ''}: {a['reflow']}")
    if len(doc["alarms"]) > 20:
        p(f"  ... {len(doc['alarms']) - 20} more alarms in the JSON")
    if before:
        p(f"\nresumed: {len(before)} of the {n} flights from {rows}, flown before")
    speed = f": {doc['flight_hours_per_wall_hour']:.1f} flight hours per wall hour" if flown else ""
    p(f"\nsuite: {len(flown)} flights flown on {executor_label(workers, scheduler)} in {wall:.0f} s{speed}")
    return doc


def run_dask_scaling(hours: float, profile: str = "paper", rate_hz: float | None = None, imus: int | None = None, out=sys.stdout, flight_s: float = FLIGHT_S, workers: tuple[int, ...] = (1, 2)) -> dict:
    """The same ``hours`` of flights on a ``distributed.LocalCluster`` of each size in
    ``workers`` (one thread each, on 127.0.0.1); prints the flight hours per wall hour of each
    and the speed-up over the first, and checks that every cluster gave the same flights."""
    from distributed import LocalCluster

    rows, reference = [], None
    for n in workers:
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None) as cluster:
            doc = run_endurance_suite(hours, profile, rate_hz, imus, scheduler=cluster.scheduler_address, out=io.StringIO(), progress=False, flight_s=flight_s)
        same = reference is None or all(doc[key] == reference[key] for key in ("alarms", "unreported", "faults"))
        reference = reference or doc
        rows.append({"workers": n, "wall_s": doc["wall_s"], "flight_hours_per_wall_hour": doc["flight_hours_per_wall_hour"], "same_flights": same})
        speedup = doc["flight_hours_per_wall_hour"] / rows[0]["flight_hours_per_wall_hour"]
        print(f"  LocalCluster of {n} worker{'s' if n > 1 else ''}: {doc['flights']} flights in {doc['wall_s']:.1f} s, "
              f"{doc['flight_hours_per_wall_hour']:.1f} flight hours per wall hour, {speedup:.2f} x the first{'' if same else ' (DIFFERENT flights!)'}", file=out)
    return {"suite": "endurance-scaling", "profile": profile, "hours": hours, "rows": rows}
