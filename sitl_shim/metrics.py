"""Closed-loop performance metrics of one pitch trace (paper Sec. 4, Fig. 5, 10-13).

All metrics are taken on the TRUE pitch, never on the (possibly faulty)
measurement. Definitions, the contract of ``aftc simulate --json``:

``settling_time_s``
    After the first reference step: the time from the step until the true
    pitch enters and stays inside a band of 2 % of the step size around the new
    reference. The window ends at the next reference change or the first
    fault onset (whichever comes first) or the end of the run; ``None`` when
    the pitch is outside the band at the window's end.
``fault_settling_time_s``
    After the first fault onset: the time until the true pitch is back inside
    the band of 2 % of the reference in force and stays there until the next
    reference change or the end of the run; 0 when it never leaves, ``None``
    when it is outside at the window's end. A zero reference uses the band of
    the largest reference magnitude of the run.
``overshoot_pct``
    Peak overshoot of the first step, in percent of the step size (>= 0),
    over the same window as the settling time.
``steady_state_error_deg``
    Mean absolute error |theta - r| over the last 0.3 s.
``lost_control_t_s``
    First time the true pitch passes 60 deg, PX4's FailureDetector attitude
    limit (a real vehicle would terminate or crash there); ``None`` if never.
    The simulation goes on regardless, so later numbers of a lost run describe
    a tumbling model, not a flight.
``max_abs_error_deg``, ``iae_deg_s``
    Maximum and integral of the absolute error against the commanded
    trajectory, the firmware's tracking-differentiator output (Eq. 9). A
    reference step is thus not counted as error, while every fault-induced
    departure is.

:func:`fault_effect_settling` measures the fault's *effect* instead: the true pitch against
a twin flight of the same seed, reference, gusts and parameters without the fault, so that
sensor noise common to both does not count (``aftc evaluate``, ``aftc demo``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sitl_shim.vehicle import onset_step

__all__ = ["ScenarioMetrics", "compute_metrics", "fault_effect_settling", "step_responses", "PX4_SITL_STEP_RESPONSE", "MIN_STEP_DEG", "BAND_FRACTION", "STEADY_WINDOW_S", "LOST_CONTROL_RAD"]

BAND_FRACTION = 0.02  # 2 % settling band
STEADY_WINDOW_S = 0.3  # steady-state error window at the end of the run
LOST_CONTROL_RAD = math.radians(60.0)  # PX4 FailureDetector attitude limit


@dataclass(frozen=True)
class ScenarioMetrics:
    """Metrics of one run (see the module docstring for the definitions)."""

    settling_time_s: float | None
    fault_settling_time_s: float | None
    overshoot_pct: float | None
    steady_state_error_deg: float
    max_abs_error_deg: float
    iae_deg_s: float
    lost_control_t_s: float | None

    def to_json(self) -> dict:
        return asdict(self)


def _settle_time(t: np.ndarray, inside: np.ndarray, t0: float) -> float | None:
    """Time from t0 until ``inside`` holds to the end of the window; None if it ends outside."""
    if inside.size == 0:
        return None
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    return float(t[last + 1] - t0)


def compute_metrics(
    t_s: np.ndarray,
    pitch_true_rad: np.ndarray,
    reference_rad: np.ndarray,
    commanded_rad: np.ndarray,
    reference_steps: list[tuple[float, float]],
    fault_onsets_s: list[float],
    dt_s: float,
) -> ScenarioMetrics:
    """Compute :class:`ScenarioMetrics` from one trace.

    ``reference_steps`` are the schedule's (t_s, pitch_rad) pairs; the value
    before the first step is 0 rad (the vehicle starts level).
    """
    steps = sorted(reference_steps, key=lambda s: s[0])
    t_end = float(t_s[-1]) + dt_s
    err = pitch_true_rad - reference_rad
    first_fault = min(fault_onsets_s) if fault_onsets_s else math.inf
    max_ref = max((abs(v) for _, v in steps), default=0.0)

    settling = overshoot = None
    if steps:
        t0, r1 = steps[0]
        step_size = r1 - 0.0
        later = [t for t, _ in steps[1:] if t > t0]
        t1 = min([t_end, first_fault, *later])
        sel = (t_s >= t0 - 1e-12) & (t_s < t1 - 1e-12)
        if abs(step_size) > 0 and sel.any():
            band = BAND_FRACTION * abs(step_size)
            inside = np.abs(pitch_true_rad[sel] - r1) <= band
            settling = _settle_time(t_s[sel], inside, t0)
            excess = (pitch_true_rad[sel] - r1) * math.copysign(1.0, step_size)
            overshoot = float(max(0.0, excess.max()) / abs(step_size) * 100.0)

    fault_settling = None
    if fault_onsets_s:
        tf = first_fault
        later = [t for t, _ in steps if t > tf + 1e-12]
        t1 = min([t_end, *later])
        sel = (t_s >= tf - 1e-12) & (t_s < t1 - 1e-12)
        if sel.any():
            r = reference_rad[sel]
            band = BAND_FRACTION * np.where(np.abs(r) > 0, np.abs(r), max_ref)
            inside = np.abs(pitch_true_rad[sel] - r) <= band
            fault_settling = _settle_time(t_s[sel], inside, tf)

    last = t_s >= t_end - STEADY_WINDOW_S - 1e-12
    sse = float(np.degrees(np.mean(np.abs(err[last]))))
    track = np.abs(pitch_true_rad - commanded_rad)
    lost = np.flatnonzero(np.abs(pitch_true_rad) > LOST_CONTROL_RAD)
    return ScenarioMetrics(
        settling_time_s=settling,
        fault_settling_time_s=fault_settling,
        overshoot_pct=overshoot,
        steady_state_error_deg=sse,
        max_abs_error_deg=float(np.degrees(track.max())),
        iae_deg_s=float(np.degrees(track.sum() * dt_s)),
        lost_control_t_s=float(t_s[lost[0]]) if lost.size else None,
    )


def fault_effect_settling(theta: np.ndarray, twin: np.ndarray, reference: np.ndarray, t_f: float, dt: float, max_ref: float) -> float | None:
    """Time after ``t_f`` until |theta - twin| (the fault's effect) stays within the 2 % band; None if never."""
    k_f = onset_step(t_f, dt)
    dev = np.abs(theta[k_f:] - twin[k_f:])
    band = BAND_FRACTION * np.where(np.abs(reference[k_f:]) > 0, np.abs(reference[k_f:]), max_ref)
    outside = np.flatnonzero(dev > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] == dev.size - 1:
        return None
    return (outside[-1] + 1) * dt


#: A PX4 SITL quadrotor's attitude step response with PX4's default gains (MC_ROLL_P = MC_PITCH_P
#: = 6.5, MC_*RATE_P/I/D = 0.15/0.2/0.003, IMU_GYRO_CUTOFF = 40 Hz): 10-90 % rise 0.21-0.30 s
#: (about 0.23 s), overshoot 0-1.1 %, the attitude 0.16-0.18 s behind its setpoint. Fitted
#: (a second-order-plus-delay model of attitude against setpoint, roll and pitch) on the hover
#: before the fault of PX4 v1.12.3 SITL flights in RflySim with every gain at its default
#: (../shared/data/real-flight/rflysim_sitl_*.ulg, attitude logged at 20 Hz, setpoint moves of
#: about 2 deg); PX4 publishes no attitude rise time of its own (its autotune's MC_AT_RISE_TIME,
#: 0.14 s, is the rate loop's). docs/firmware.md, "PX4's attitude and rate controllers".
PX4_SITL_STEP_RESPONSE = {"rise_s": (0.21, 0.30), "overshoot_pct": (0.0, 1.1), "source": "PX4 v1.12.3 SITL (RflySim), default gains, fitted on its hover"}
#: A reference change smaller than this is no step to measure a response on (deg).
MIN_STEP_DEG = 1.0


def step_responses(t_s: np.ndarray, actual_rad: dict[str, np.ndarray], reference_rad: dict[str, np.ndarray], until_s: float = math.inf) -> list[dict]:
    """Rise time (10-90 %) and overshoot of each reference step of each axis, on the true attitude.

    ``actual_rad`` and ``reference_rad`` map an axis (``pitch``, ``roll``) to its series at
    ``t_s``. A step is a change of the axis's reference of at least :data:`MIN_STEP_DEG`
    (from level at the start); its window ends at the axis's next change, at ``until_s`` (the
    first fault) or at the end. Returns ``{axis, t_s, from_deg, to_deg, rise_s, overshoot_pct}``
    per step, ``rise_s`` None when the attitude never reached 90 % in the window.
    """
    out = []
    for axis, ref in reference_rad.items():
        y = actual_rad[axis]
        before = np.concatenate(([0.0], ref[:-1]))
        changes = np.flatnonzero(ref != before)
        bounds = [*changes.tolist(), len(ref)]
        for i, k in enumerate(changes):
            r0, r1 = float(before[k]), float(ref[k])
            if abs(math.degrees(r1 - r0)) < MIN_STEP_DEG or t_s[k] >= until_s:
                continue
            sel = slice(k, bounds[i + 1])
            tt = t_s[sel]
            keep = tt < until_s
            tt, yn = tt[keep], (y[sel][keep] - r0) / (r1 - r0)
            hit10, hit90 = np.flatnonzero(yn >= 0.1), np.flatnonzero(yn >= 0.9)
            rise = float(tt[hit90[0]] - tt[hit10[0]]) if hit90.size and hit10.size else None
            out.append({"axis": axis, "t_s": float(t_s[k]), "from_deg": math.degrees(r0), "to_deg": math.degrees(r1), "rise_s": rise, "overshoot_pct": max(0.0, 100.0 * (float(yn.max()) - 1.0))})
    return sorted(out, key=lambda e: (e["t_s"], e["axis"]))
