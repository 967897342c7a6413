"""The model-free, rate-independent diagnosis on synthetic PX4-like streams, 50 Hz to 1 kHz.

The stream is what a PX4 sends: an attitude estimate propagated with the gyro's delta angles
(each gyro sample the mean rate over the period ending at it), with a slow correction wander,
jittery periods, no applied control. The real logs are in ``test_replay.py``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aftc_companion.core.diagnosis import Detection, Diagnoser, DiagnoserConfig
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.samples import ImuSample

DEG = math.pi / 180.0
RATES_HZ = (50.0, 100.0, 250.0, 1000.0)
FAULT_T_S = 4.0
DURATION_S = 5.0
DELAY_LIMIT_S = 0.05
WANDER_RAD = 2e-6  # estimator correction per sample (measured on RflyMAD: ~0.0001 deg)
GYRO_NOISE_RAD_S = 0.002


def stream(rate_hz: float, seed: int = 0, duration_s: float = DURATION_S, pitch0_deg: float = 5.0, motion=None):
    """(time, pitch, gyro_y, accel_z) of a PX4-like hover with a gentle pitch oscillation."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    dt = (1.0 / rate_hz) * (1.0 + 0.1 * rng.uniform(-1, 1, n))  # 10 % period jitter
    t = np.cumsum(dt)
    theta = pitch0_deg * DEG + 0.5 * DEG * np.sin(2 * math.pi * 0.3 * t)
    if motion is not None:
        theta = theta + motion(t)
    # the gyro sample is the mean rate over the period ending at it (a delta angle / dt)
    gyro = np.empty(n)
    gyro[0] = 0.0
    gyro[1:] = np.diff(theta) / np.diff(t)
    gyro += GYRO_NOISE_RAD_S * rng.standard_normal(n)
    # the estimate: the gyro propagated, plus the slow correction of an accelerometer fusion
    est = np.empty(n)
    est[0] = theta[0]
    for k in range(1, n):
        est[k] = est[k - 1] + gyro[k] * (t[k] - t[k - 1]) + 0.01 * (theta[k] - est[k - 1]) + WANDER_RAD * rng.standard_normal()
    acc = np.full(n, -9.81) + 0.05 * rng.standard_normal(n)
    return t, est, gyro, acc


def samples(t, pitch, gyro, acc):
    for k in range(t.size):
        yield ImuSample(float(t[k]), float(np.float32(pitch[k])), 0.0, 0.0, 0.0, float(np.float32(gyro[k])), 0.0, 0.0, 0.0, float(acc[k]), math.nan, math.nan)


def run(t, pitch, gyro, acc, config=None, phase=None):
    d = Diagnoser(None, DiagnoserConfig(model="free") if config is None else config)
    if phase is not None:
        d.set_flight_phase(*phase, 0.0)
    outs = [d.update(s) for s in samples(t, pitch, gyro, acc)]
    return d, outs


def inject(t, pitch, kind: str, size: float | None):
    y = pitch.copy()
    on = t >= FAULT_T_S
    k0 = int(np.argmax(on))
    if kind == "hard_over":
        y[on] += size * DEG
    elif kind == "slow_varying":
        y[on] *= size
    elif kind == "stuck":
        y[on] = y[k0]
    elif kind == "outlier":
        y[k0] += size * DEG
    return y, t[k0]


@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_a_healthy_stream_raises_nothing_at_any_rate(rate_hz):
    d, outs = run(*stream(rate_hz, seed=1, duration_s=8.0))
    assert d.mode == "model-free" and d.detections == ()
    assert all(o.theta_aftc_rad is not None for o in outs)
    assert d.rate_hz == pytest.approx(rate_hz, rel=0.05)


@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize(("kind", "size"), [("hard_over", 2.0), ("slow_varying", 0.92), ("stuck", None), ("outlier", 30.0)])
def test_each_fault_is_detected_classified_and_sized_at_any_rate(rate_hz, kind, size):
    t, pitch, gyro, acc = stream(rate_hz, seed=2)
    y, t_on = inject(t, pitch, kind, size)
    d, outs = run(t, y, gyro, acc)
    first, *_ = d.detections
    assert first.kind is FaultKind(FaultKind.from_label(kind))
    assert 0.0 <= first.t_s - t_on <= DELAY_LIMIT_S
    if size is not None:
        assert first.size_est == pytest.approx(size, rel=0.05)
        assert first.size_final == pytest.approx(size, rel=0.05)
    if kind in ("hard_over", "slow_varying"):
        # compensated: the pitch flown on is back on the truth within 0.05 deg once identified
        after = [o.theta_aftc_rad for o, tk in zip(outs, t) if tk > t_on + 0.4]
        truth = pitch[t > t_on + 0.4]
        assert np.max(np.abs(np.array(after) - truth)) < 0.05 * DEG
    if kind == "stuck":
        flown = np.array([o.theta_aftc_rad for o in outs])[t > t_on + 0.1]
        assert np.max(np.abs(flown - pitch[t > t_on + 0.1])) < 0.2 * DEG  # the gyro witness stands in


def test_a_motion_the_imu_saw_first_is_unknown_not_a_sensor_fault():
    """A motor failure: the rates ramp up first, the estimate then corrects by a step."""
    rate = 250.0

    def tumble(t):
        return np.where(t > FAULT_T_S, 2.0 * (t - FAULT_T_S) ** 2, 0.0)  # 4 rad/s^2 of pitch

    t, pitch, gyro, acc = stream(rate, seed=3, motion=tumble)
    k = int(np.argmax(t > FAULT_T_S + 0.03))
    pitch[k:] += 0.2 * DEG  # the estimator's correction, a step 30 ms into the tumble
    acc[t > FAULT_T_S] -= 4.0  # thrust lost
    d, _ = run(t, pitch, gyro, acc)
    kinds = [x.kind for x in d.detections]
    assert kinds and all(k in (FaultKind.UNKNOWN,) for k in kinds), kinds


def _manoeuvre_with_a_bias(setpoint_streamed: bool):
    """A 20 deg pitch step commanded 30 ms before a 2 deg hard-over of the estimate, flown as PX4's attitude loop flies
    it (a first-order response at MC_PITCH_P = 6.5: 2.3 rad/s at once, where the hover's rates were 0.03)."""
    rate = 250.0
    t_cmd = FAULT_T_S - 0.03

    def step(t):
        return np.where(t > t_cmd, 20 * DEG * (1.0 - np.exp(-(t - t_cmd) * 6.5)), 0.0)

    t, pitch, gyro, acc = stream(rate, seed=4, motion=step)
    y, _ = inject(t, pitch, "hard_over", 2.0)
    setpoint = np.where(t > t_cmd, pitch[0] + 20 * DEG, pitch[0]) if setpoint_streamed else np.full(t.size, math.nan)
    d = Diagnoser(None, DiagnoserConfig(model="free"))
    for k, s in enumerate(samples(t, y, gyro, acc)):
        d.update(dataclasses.replace(s, reference_pitch_rad=float(setpoint[k])))
    return [x.kind for x in d.detections]


def test_a_fault_during_a_commanded_manoeuvre_is_diagnosed_not_unknown():
    """The IMU leaves its range because the setpoint stepped before the onset: the manoeuvre explains it (PX4's
    attitude loop turns a 20 deg error into about 2.3 rad/s); without the setpoint the same flight is unknown."""
    assert _manoeuvre_with_a_bias(True)[:1] == [FaultKind.HARD_OVER]
    assert _manoeuvre_with_a_bias(False)[:1] == [FaultKind.UNKNOWN]


def test_a_hole_in_the_stream_is_no_fault_and_a_fault_after_it_is_still_found():
    """A 44 ms hole at 253 Hz (11 periods; the logger lost 10 samples) after which the attitude has moved 0.024 deg more
    than the gyro says: the hold-back HIL hover that read it as a 0.04 deg hard-over (issue 23). Counted, not reported;
    a 2 deg hard-over a second later is found as before."""
    rate = 253.0
    t, pitch, gyro, acc = stream(rate, seed=5, duration_s=6.0)
    k_hole = int(np.argmax(t > 3.0))
    keep = np.ones(t.size, dtype=bool)
    keep[k_hole : k_hole + 10] = False
    pitch = pitch.copy()
    pitch[k_hole + 10 :] += 0.024 * DEG  # the estimate's correction across the hole
    t, pitch, gyro, acc = t[keep], pitch[keep], gyro[keep], acc[keep]
    d, _ = run(t, pitch, gyro, acc)
    assert d.detections == () and d.hole_steps == 1
    y = pitch.copy()
    y[t >= FAULT_T_S + 1.0] += 2.0 * DEG
    d, _ = run(t, y, gyro, acc)
    (first,) = d.detections[:1]
    assert first.kind is FaultKind.HARD_OVER and first.t_s - (FAULT_T_S + 1.0) < DELAY_LIMIT_S


def test_decisions_wait_for_armed_airborne_and_settled():
    t, pitch, gyro, acc = stream(250.0, seed=4)
    y, t_on = inject(t, pitch, "hard_over", 2.0)
    d, outs = run(t, y, gyro, acc, phase=(True, False))  # armed on the ground
    assert d.detections == () and outs[-1].status.reason == "landed" and not outs[-1].status.diagnosing
    d = Diagnoser(None, DiagnoserConfig(model="free"))
    got = []
    for s in samples(t, y, gyro, acc):
        if abs(s.time_s - (t_on - 0.3)) < 0.003:
            d.set_flight_phase(True, True, s.time_s)  # takes off 0.3 s before the fault: still settling
        got.append(d.update(s))
    assert d.detections == ()
    assert any(o.status.reason == "settling after takeoff" for o in got)


def test_bad_and_absurd_samples_are_refused_and_counted():
    t, pitch, gyro, acc = stream(250.0, seed=5, duration_s=2.0)
    d = Diagnoser(None, DiagnoserConfig(model="free"))
    ss = list(samples(t, pitch, gyro, acc))
    for s in ss[:100]:
        d.update(s)
    import dataclasses

    assert d.update(dataclasses.replace(ss[100], gyro_y_rad_s=1e30)).theta_aftc_rad is None  # beyond any gyro's range
    assert d.update(dataclasses.replace(ss[101], pitch_rad=math.inf)).theta_aftc_rad is None
    assert d.update(dataclasses.replace(ss[102], time_s=ss[99].time_s)).theta_aftc_rad is None
    assert d.refused == {"gyro_y_rad_s beyond its physical bound": 1, "not finite": 1, "time not increasing": 1}
    assert d.update(ss[103]).theta_aftc_rad is not None


def test_a_numerical_failure_inside_is_caught_counted_and_passes_the_sample(monkeypatch):
    t, pitch, gyro, acc = stream(250.0, seed=6, duration_s=2.0)
    d = Diagnoser(None, DiagnoserConfig(model="free"))
    ss = list(samples(t, pitch, gyro, acc))
    for s in ss[:50]:
        d.update(s)
    engine = d._engine

    def boom(*a, **k):
        raise FloatingPointError("overflow in the witness")

    monkeypatch.setattr(engine, "update", boom)
    out = d.update(ss[50])
    assert out.theta_aftc_rad is None and d.numerical_failures == 1
    assert "numerical failure" in out.status.reason and "overflow in the witness" in d.first_failure
    assert d.update(ss[51]).theta_aftc_rad is not None  # a fresh engine takes the next sample


def test_the_paper_method_stands_aside_without_the_control():
    t, pitch, gyro, acc = stream(250.0, seed=7, duration_s=1.0)
    from aftc_companion.io.models import load_models

    d = Diagnoser(load_models("paper"), DiagnoserConfig.for_method("paper"))
    outs = [d.update(s) for s in samples(t, pitch, gyro, acc)]
    assert d.mode == "off" and all(o.theta_aftc_rad is None for o in outs)
    assert "needs the applied control" in outs[-1].status.reason


def test_a_detection_is_reported_as_an_event():
    t, pitch, gyro, acc = stream(100.0, seed=8)
    y, _ = inject(t, pitch, "hard_over", 2.0)
    _, outs = run(t, y, gyro, acc)
    events = [e for o in outs for e in o.events]
    assert isinstance(events[0], Detection) and events[0].kind is FaultKind.HARD_OVER
    assert type(events[1]).__name__ == "Revision" and events[1].previous is events[0]


@pytest.mark.parametrize(("kind", "size"), [("hard_over", 0.04), ("outlier", 0.6)])
def test_a_change_too_small_to_matter_is_observed_not_reported(kind, size):
    """A step of 0.04 deg (the held-back HIL hover's false hard-over, without its hole) or a
    0.6 deg spike is confirmed by the step test, yet lies below the reportable minimum
    (``min_report``: 0.1 deg, 1 deg): counted as an Observation, nothing reported or
    compensated; with the minimum at 0 the same stream reports it."""
    t, pitch, gyro, acc = stream(250.0, seed=2)
    y, t_on = inject(t, pitch, kind, size)
    d, outs = run(t, y, gyro, acc)
    assert d.detections == ()
    (obs,) = d.observations
    assert obs.kind is FaultKind.from_label(kind) and 0.0 <= obs.t_s - t_on <= DELAY_LIMIT_S
    assert abs(obs.deviation) == pytest.approx(size, rel=0.1) and d.unreported == {kind: 1}
    flown = np.array([o.theta_aftc_rad for o in outs])
    assert np.array_equal(flown[t > t_on + 0.05], np.float32(y[t > t_on + 0.05]).astype(float))  # the measurement, uncompensated
    everything = DiagnoserConfig(model="free", min_report={"bias_deg": 0.0, "outlier_deg": 0.0})
    d, _ = run(t, y, gyro, acc, config=everything)
    assert [x.kind for x in d.detections] == [FaultKind.from_label(kind)] and not d.observations
