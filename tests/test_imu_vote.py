"""The IMU vote: which channel of which IMU failed, from the IMUs against each other, on the
px4 profile's vehicle (its IMUs' own noise, vibration, biases and scale), flown with steps,
a roll manoeuvre and a gust."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.diagnosis import Detection, Diagnoser, DiagnoserConfig, Observation
from aftc_companion.core.diagnosis.imu_vote import ImuVote
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import parse_fault
from aftc_companion.research.closed_loop import imu_samples
from sitl_shim.params import SimulationParams
from sitl_shim.scenario import GustStep, ReferenceStep, ScenarioConfig, run_scenario

REFERENCE = (
    ReferenceStep(t_s=0.0, pitch_rad=0.0),
    ReferenceStep(t_s=3.0, pitch_rad=math.radians(10)),
    ReferenceStep(t_s=6.0, pitch_rad=0.0, roll_rad=math.radians(15)),
    ReferenceStep(t_s=9.0, pitch_rad=math.radians(-12)),
    ReferenceStep(t_s=11.0, pitch_rad=0.0),
)


def _flight(n_imus: int, faults: tuple[str, ...] = (), seed: int = 5, duration_s: float = 14.0):
    """The published samples of every IMU, as a companion reads them from SCALED_IMU: (t, gyros, accels)."""
    sim = SimulationParams(profile="px4", imus=n_imus)
    cfg = ScenarioConfig(seed=seed, duration_s=duration_s, sim=sim, faults=tuple(parse_fault(f) for f in faults), reference=REFERENCE, gusts=(GustStep(t_s=4.0, moment_nm=0.05),))
    res = run_scenario(cfg)
    rows = res.trace.data[res.trace.published]
    t = res.trace["time_s"][res.trace.published] if "time_s" in res.trace.names else None
    assert t is not None
    return [(float(t[k]), *imu_samples(rows[k], n_imus)) for k in range(rows.shape[0])]


def _vote(n_imus: int, faults: tuple[str, ...] = (), seed: int = 5) -> ImuVote:
    v = ImuVote(n_imus)
    for t, g, a in _flight(n_imus, faults, seed):
        v.update(t, g, a)
    return v


@pytest.mark.parametrize(
    ("fault", "kind", "size", "tol", "late_s"),
    [
        ("imu1.gyro_y=hard_over:1@5", FaultKind.HARD_OVER, 1.0, 0.1, 0.6),
        ("imu2.gyro_x=hard_over:-0.5@5", FaultKind.HARD_OVER, -0.5, 0.08, 0.6),
        ("imu0.accel_x=hard_over:0.5@5", FaultKind.HARD_OVER, 0.5, 0.05, 0.6),
        # a gain shows only with motion: the gust's wake, then the roll step at 6 s
        ("imu1.gyro_y=slow_varying:1.2@5", FaultKind.SLOW_VARYING, 1.2, 0.02, 1.5),
        ("imu1.gyro_z=drift:2@5", FaultKind.DRIFT, 2.0, 0.4, 0.6),
        ("imu2.accel_x=drift:0.3@5", FaultKind.DRIFT, 0.3, 0.06, 0.8),
        ("imu0.gyro_y=outlier:20@5", FaultKind.OUTLIER, 20 / 4, 0.6, 0.1),  # the raw 1 kHz spike in a mean of four
    ],
)
def test_three_imus_name_the_channel_the_imu_the_kind_and_the_size(fault, kind, size, tol, late_s):
    spec = parse_fault(fault)
    v = _vote(3, (fault,))
    assert len(v.detections) == 1, v.detections
    d = v.detections[0]
    assert (d.sensor, d.imu, d.kind) == (spec.sensor, spec.imu, kind)
    assert d.size_est == pytest.approx(size, abs=tol)
    assert spec.t_s - 0.01 <= d.onset_t_s <= spec.t_s + (0.2 if kind is FaultKind.SLOW_VARYING else 0.05)
    assert spec.t_s < d.t_s < spec.t_s + late_s


def test_a_stuck_channel_is_caught_by_its_own_repeats_with_any_number_of_imus():
    """(The IMU the vehicle does not fly on, where it has another: a stuck gyro_y that the rate
    loop flies makes it depart, as PX4's, whose validator waits for every axis.)"""
    for n in (1, 2, 3):
        imu = n - 1
        v = _vote(n, (f"imu{imu}.gyro_y=stuck:hold@5",))
        d = v.detections[0]
        assert (d.kind, d.sensor, d.imu) == (FaultKind.STUCK, "gyro_y", imu)
        assert 5.0 <= d.t_s <= 5.2 and abs(d.onset_t_s - 5.0) < 0.01
        assert n == 1 or len(v.detections) == 1, v.detections


def test_with_two_imus_a_bias_names_the_channel_not_the_imu_but_an_outlier_and_noise_their_imu():
    (bias,) = _vote(2, ("imu1.gyro_y=hard_over:1@5",)).detections
    assert (bias.kind, bias.sensor, bias.imu) == (FaultKind.HARD_OVER, "gyro_y", None)
    assert bias.size_est == pytest.approx(-1.0, abs=0.12)  # IMU 0's less IMU 1's
    (spike,) = _vote(2, ("imu0.gyro_y=outlier:20@5",)).detections
    assert (spike.kind, spike.sensor, spike.imu) == (FaultKind.OUTLIER, "gyro_y", 0)
    (noisy,) = _vote(2, ("imu1.gyro_y=noise:3@5",)).detections
    assert (noisy.kind, noisy.sensor, noisy.imu) == (FaultKind.NOISE, "gyro_y", 1)


@pytest.mark.parametrize("n_imus", [2, 3])
def test_healthy_flights_raise_nothing(n_imus):
    """Steps to 10-15 deg, a roll step, a gust, six seeds: no detection, no observation."""
    for seed in range(100, 106):
        v = _vote(n_imus, seed=seed)
        assert v.detections == [] and v.observations == [], (seed, v.detections, v.observations)


def test_a_change_below_the_reportable_size_is_an_observation():
    v = _vote(3, ("imu1.accel_x=hard_over:0.12@5",))  # the least reported: 0.2 m/s^2
    assert v.detections == []
    (obs,) = v.observations
    assert (obs.kind, obs.sensor, obs.imu) == (FaultKind.HARD_OVER, "accel_x", 1)
    assert obs.size_est == pytest.approx(0.12, abs=0.02) and obs.deviation == obs.size_est and obs.deviation_se > 0


def test_bad_samples_are_refused_and_change_nothing():
    v = ImuVote(3)
    g = [[0.0, 0.0, 0.0]] * 3
    a = [[0.0, 0.0, -9.8]] * 3
    assert not v.update(1.0, g, a) and v.samples == 1
    assert not v.update(1.0, g, a) and v.refused == 1  # not later
    assert not v.update(1.1, [[math.nan, 0, 0]] + g[1:], a) and v.refused == 2
    assert not v.update(1.2, g, [[0.0, math.inf, -9.8]] + a[1:]) and v.refused == 3
    d = Diagnoser(None, DiagnoserConfig())
    assert d.update_imus(1.0, g, a) == ()
    assert d.update_imus(1.1, g[:2], a[:2]) == () and d.imu_vote.refused == 1  # another number of IMUs
    assert d.update_imus(1.2, [[0.0, 0.0]] * 3, a) == () and d.imu_vote.refused == 2  # not (n, 3)
    with pytest.raises(ValueError):
        ImuVote(4)


def test_the_diagnoser_holds_the_imu_detections_beside_the_attitudes_in_time_order():
    d = Diagnoser(None, DiagnoserConfig())
    events = []
    for t, g, a in _flight(3, ("imu2.accel_y=hard_over:-0.6@5",)):
        events += d.update_imus(t, g, a)
    (det,) = [e for e in events if isinstance(e, Detection)]
    assert (det.sensor, det.imu, det.kind) == ("accel_y", 2, FaultKind.HARD_OVER)
    assert d.detections == (det,)
    assert det.to_json()["sensor"] == "accel_y" and det.to_json()["imu"] == 2
    small = Diagnoser(None, DiagnoserConfig())
    for t, g, a in _flight(3, ("imu2.accel_y=hard_over:-0.12@5",)):
        small.update_imus(t, g, a)
    assert small.detections == () and small.unreported == {"hard_over": 1}
    assert all(isinstance(o, Observation) for o in small.observations)


def test_the_vote_state_stays_finite_over_a_flight():
    v = ImuVote(3)
    flight = _flight(3)
    for t, g, a in flight:
        v.update(t, g, a)
    assert v.samples == len(flight) and np.all(np.isfinite(v._ms))


def test_scaled_imus_are_joined_by_time_once_the_imus_are_known():
    from aftc_companion.io.mavlink_codec import ImuGroups

    g = ImuGroups(settle_s=0.1)
    acc, gyr = (0, 0, -1000), (10, -20, 30)
    assert g.add(0, 1000, acc, gyr) is None and g.add(1, 1000, acc, gyr) is None  # settling: which IMUs are there
    assert g.add(0, 1104, acc, gyr) is None and g.instances == (0, 1)
    t, gyros, accels = g.add(1, 1104, acc, (11, -20, 30))
    assert t == pytest.approx(1.104) and gyros[0] == pytest.approx([0.010, -0.020, 0.030]) and gyros[1][0] == pytest.approx(0.011)
    assert accels[0][2] == pytest.approx(-9.80665)
    assert g.add(0, 1108, acc, gyr) is None and g.add(0, 1112, acc, gyr) is None and g.incomplete == 1  # IMU 1's 1108 never came
    assert g.add(1, 1108, acc, gyr) is None  # too late
    assert g.add(1, 1112, acc, gyr) is not None and g.groups == 2
    assert g.add(2, 1116, acc, gyr) is None and g.unexpected == 1  # joined after the settling
    assert g.add(0, 5, acc, gyr) is None and g.restarts == 1 and g.instances is None  # the autopilot rebooted
    for t in (5, 109, 113):  # IMUs 0 and 1 again
        g.add(0, t, acc, gyr), g.add(1, t, acc, gyr)
    assert g.instances == (0, 1) and g.groups == 4
    for t in range(117, 1400, 4):  # IMU 1 falls silent: no whole group for a second, the IMUs are learnt again
        g.add(0, t, acc, gyr)
    assert g.relearns == 1 and g.instances == (0,) and g.groups > 4


def _with(flight, imu: int, channel: int, t0: float, t1: float, change):
    """``flight`` with IMU ``imu``'s ``channel`` (0-5: gyro x y z, accel x y z) changed by
    ``change(value, value at t0)`` from ``t0`` to ``t1`` (an IMU the vehicle does not fly on, so
    its flight is the same)."""
    out, held = [], None
    for t, g, a in flight:
        x = [list(g[i]) + list(a[i]) for i in range(len(g))]
        if t0 <= t < t1:
            held = x[imu][channel] if held is None else held
            x[imu][channel] = change(x[imu][channel], held)
        out.append((t, [r[:3] for r in x], [r[3:] for r in x]))
    return out


def _run(flight, n_imus: int) -> ImuVote:
    v = ImuVote(n_imus)
    for t, g, a in flight:
        v.update(t, g, a)
    return v


def test_a_channel_that_recovers_is_said_back_and_watched_again():
    bias = math.radians(1.0)
    flight = _with(_flight(3), 1, 1, 5.0, 7.0, lambda v, _: v + bias)
    flight = _with(flight, 2, 1, 11.5, 99.0, lambda v, _: v - bias)  # then IMU 2's same channel fails
    v = _run(flight, 3)
    (fault, back, second) = v.detections
    assert (fault.kind, fault.sensor, fault.imu) == (FaultKind.HARD_OVER, "gyro_y", 1) and 5.0 < fault.t_s < 5.6
    assert (back.kind, back.sensor, back.imu, back.size_est) == (FaultKind.NORMAL, "gyro_y", 1, None)
    assert 7.0 + 3.0 <= back.t_s < 7.0 + 4.5 and 7.0 <= back.onset_t_s < 7.6  # back since the bias ended, said recover_s later
    assert (second.kind, second.sensor, second.imu) == (FaultKind.HARD_OVER, "gyro_y", 2) and 11.5 < second.t_s < 12.1


def test_a_stuck_channel_that_moves_again_recovers_and_one_that_stays_does_not():
    flight = _flight(3)
    v = _run(_with(flight, 1, 1, 5.0, 6.0, lambda _, held: held), 3)
    (stuck, back) = v.detections
    assert (stuck.kind, stuck.imu, back.kind, back.imu) == (FaultKind.STUCK, 1, FaultKind.NORMAL, 1) and 9.0 <= back.t_s < 10.5
    (stuck,) = _run(_with(flight, 1, 1, 5.0, 99.0, lambda _, held: held), 3).detections  # stuck to the end: never back
    assert stuck.kind is FaultKind.STUCK


def test_with_two_imus_the_channel_recovers_as_it_failed_its_imu_unknown():
    bias = math.radians(1.0)
    v = _run(_with(_flight(2), 1, 1, 5.0, 7.0, lambda v, _: v + bias), 2)
    (fault, back) = v.detections
    assert (fault.kind, fault.imu, back.kind, back.sensor, back.imu) == (FaultKind.HARD_OVER, None, FaultKind.NORMAL, "gyro_y", None)


def test_in_the_loop_the_failover_stops_the_flown_imu_and_the_vehicle_flies_on_another():
    from aftc_companion.core.diagnosis import DiagnoserConfig
    from aftc_companion.research.closed_loop import run_aftc
    from sitl_shim import kernel as K

    def fly(faults, failover):
        cfg = ScenarioConfig(seed=7, duration_s=14.0, sim=SimulationParams(profile="px4", imus=3), faults=faults, reference=REFERENCE[:3], controller="aftc")
        res = run_aftc(cfg, None, DiagnoserConfig(), airborne_at_s=0.0, failover=failover)
        d = res.trace.data
        late = d[:, K.T_TIME] >= 13.0  # the estimator, off by the bias it integrated until the failover at 6 s, has converged again
        return res, math.degrees(float(np.sqrt(np.mean((d[late, K.T_PITCH_TRUE] - d[late, K.T_REF]) ** 2)))), d[-1, K.T_SEL_GYRO]

    fault = (parse_fault("imu0.gyro_y=hard_over:3@5"),)
    res, err_fo, selected = fly(fault, True)
    (req,) = res.failover.requests
    assert (req.imu, req.parameter, req.outcome) == (0, "CAL_GYRO0_PRIO", "confirmed") and 5.0 < req.t_s < 5.5
    assert selected == 1 and res.failover.live == (1, 2)
    assert [(d.kind, d.sensor, d.imu) for d in res.failover.detections] == [(FaultKind.HARD_OVER, "gyro_y", 0)]  # nothing from the stopped IMU
    _, err_fault, selected_fault = fly(fault, False)
    _, err_twin, _ = fly((), False)
    assert selected_fault == 0 and err_fault > 5.0 and err_fo < 0.5 + 2 * err_twin, (err_fault, err_fo, err_twin)  # deg
