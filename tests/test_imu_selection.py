"""PX4's IMU selection in the px4 profile: the DataValidator, the voter, the EKF2 selector's IMU check.

The rules on their own first (the compiled functions of :mod:`sitl_shim.imu_selection` on flat
arrays), then in flight (the kernel through :func:`sitl_shim.scenario.run_scenario`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.faults import parse_fault
from sitl_shim import imu_selection as S
from sitl_shim import kernel as K
from sitl_shim.imu_events import imu_events
from sitl_shim.params import Px4SensingParams, SimulationParams
from sitl_shim.scenario import ScenarioConfig, run_scenario
from sitl_shim.vehicle import Vehicle, trace_names

RATE_HZ = 250.0
PERIOD_S = 1.0 / RATE_HZ


def _validators(n, priorities=(50, 50, 50)):
    v = np.zeros(n * S.N_V)
    for i in range(n):
        S.validator_reset(v, i * S.N_V, float(priorities[i]))
    return v


def _put_and_rate(v, i, t_s, x):
    S.validator_put(v, i * S.N_V, t_s, *x)
    return S.validator_confidence(v, i * S.N_V, t_s, 0.040, 100)


# --- the rules ------------------------------------------------------------------------


def test_a_validator_without_data_has_no_confidence_and_says_so():
    v = _validators(1)
    assert S.validator_confidence(v, 0, 0.0, 0.040, 100) == 0.0
    assert int(v[S.V_FLAGS]) == S.FLAG_NO_DATA
    assert S.flag_names(S.FLAG_NO_DATA | S.FLAG_TIMEOUT) == " OFF TIMEOUT"


def test_a_sample_frozen_on_every_axis_is_stale_after_more_than_100_equal_values():
    v = _validators(1)
    t = 0.0
    assert _put_and_rate(v, 0, t, (0.1, 0.2, 0.3)) == 1.0
    stale_at = None
    for k in range(1, 40):
        t = k * PERIOD_S
        if _put_and_rate(v, 0, t, (0.1, 0.2, 0.3)) == 0.0:
            stale_at = k
            break
    # 3 equal axis values per repeated sample: the 34th repeat makes 102 > 100
    assert stale_at == 34 and int(v[S.V_FLAGS]) == S.FLAG_STALE
    assert _put_and_rate(v, 0, t + PERIOD_S, (0.1, 0.2, 0.31)) == 1.0 and v[S.V_FLAGS] == 0.0  # one axis moves: good again


def test_one_frozen_axis_never_makes_the_sample_stale():
    v = _validators(1)
    rng = np.random.default_rng(0)
    confidences = [_put_and_rate(v, 0, k * PERIOD_S, (0.1, *rng.normal(size=2))) for k in range(500)]
    assert min(confidences) == 1.0


def test_a_validator_times_out_40_ms_after_its_newest_sample():
    v = _validators(1)
    _put_and_rate(v, 0, 1.0, (0.1, 0.2, 0.3))
    assert S.validator_confidence(v, 0, 1.040, 0.040, 100) == 1.0
    assert S.validator_confidence(v, 0, 1.044, 0.040, 100) == 0.0 and int(v[S.V_FLAGS]) == S.FLAG_TIMEOUT


def test_the_voter_keeps_the_primary_and_fails_over_from_a_bad_one_to_priority_1():
    v = _validators(3)
    for i in range(3):
        _put_and_rate(v, i, 0.0, (float(i), 0.0, 0.0))
    best, failed = S.vote(v, 0, S.N_V, 3, -1)
    assert (best, failed) == (0, -1)  # equal priorities: the first
    best, failed = S.vote(v, 0, S.N_V, 3, best)
    assert (best, failed) == (0, -1)
    S.validator_confidence(v, 0, 0.1, 0.040, 100)  # IMU 0 timed out
    for i in (1, 2):
        _put_and_rate(v, i, 0.1, (float(i), 0.1, 0.0))
    best, failed = S.vote(v, 0, S.N_V, 3, 0)
    assert (best, failed) == (1, 0) and v[S.V_PRIO] == 1.0
    _put_and_rate(v, 0, 0.104, (0.0, 0.0, 0.0))  # IMU 0 back: its priority stays 1, IMU 1 stays selected
    _put_and_rate(v, 1, 0.104, (1.0, 0.2, 0.0))
    assert S.vote(v, 0, S.N_V, 3, 1) == (1, -1)


def test_the_voter_takes_the_higher_priority():
    v = _validators(2, priorities=(50, 75))
    for i in range(2):
        _put_and_rate(v, i, 0.0, (float(i), 0.0, 0.0))
    assert S.vote(v, 0, S.N_V, 2, -1) == (1, -1)
    v = _validators(2, priorities=(0, 50))  # 0: disabled (PX4 never selects it; here it has the lowest rank)
    for i in range(2):
        _put_and_rate(v, i, 0.0, (float(i), 0.0, 0.0))
    assert S.vote(v, 0, S.N_V, 2, 0) == (1, -1)


def test_the_selector_names_the_imu_with_three_and_only_knows_a_fault_with_two():
    rate = math.radians(7.0)
    for n, expected in ((3, 2), (2, -2)):
        sample = np.zeros(3 * n)
        sample[3 * (n - 1) + 1] = math.radians(30.0)  # the last IMU's y gyro 30 deg/s off
        diff = np.zeros(3 * n)
        incons = np.zeros(n)
        errors = np.zeros(n)
        verdicts = []
        for _ in range(2000):
            S.inconsistency(sample, diff, n, incons)
            S.accumulate_errors(incons, errors, n, rate, PERIOD_S)
            verdicts.append(S.faulty_imu(errors, n, math.radians(15.0)))
        assert verdicts[0] == -1 and verdicts[-1] == expected
    # below the rate threshold nothing accumulates, however long
    sample = np.zeros(9)
    sample[7] = math.radians(9.0)  # 9 deg/s off the mean of three: 6 deg/s inconsistency
    diff, incons, errors = np.zeros(9), np.zeros(3), np.zeros(3)
    for _ in range(20_000):
        S.inconsistency(sample, diff, 3, incons)
        S.accumulate_errors(incons, errors, 3, rate, PERIOD_S)
    assert S.faulty_imu(errors, 3, math.radians(15.0)) == -1 and errors.max() == 0.0


# --- in flight --------------------------------------------------------------------------


def _fly(faults, imus, duration_s=4.0, seed=3, **sensing):
    sim = SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=imus, px4=Px4SensingParams(**sensing))
    return run_scenario(ScenarioConfig(seed=seed, duration_s=duration_s, faults=tuple(parse_fault(f) for f in faults), sim=sim))


def _column(res, col):
    return res.trace.data[:, col]


@pytest.fixture(scope="module")
def healthy_three():
    return _fly((), 3)


def test_healthy_imus_keep_imu_0_and_raise_nothing(healthy_three):
    res = healthy_three
    assert res.to_json()["imus"] == 3 and res.to_json()["imu_events"] == []
    assert set(_column(res, K.T_SEL_GYRO)) == {0.0} and set(_column(res, K.T_SEL_ACC)) == {0.0}
    assert _column(res, K.T_GYRO_ERR).max() == 0.0  # three healthy gyros stay far below 7 deg/s of inconsistency


def test_the_imus_differ_each_with_its_own_bias_and_noise(healthy_three):
    data = healthy_three.trace.data
    published = data[:, K.T_IMU_PUB] != 0.0
    gyro_y = [data[published, K.T_IMU_PUB + 6 * i + 1] for i in range(3)]
    assert len({round(float(np.mean(g)), 6) for g in gyro_y}) == 3
    assert 0.9 < np.corrcoef(gyro_y[0], gyro_y[1])[0, 1] < 1.0  # the same motion, their own noise


def test_an_all_axis_stuck_gyro_fails_over_on_the_35th_frozen_sample():
    res = _fly(["imu0.gyro_x=stuck:hold@1", "imu0.gyro_y=stuck:hold@1", "imu0.gyro_z=stuck:hold@1"], 2)
    (event,) = [e for e in imu_events(res.trace.names, res.trace.data) if e.kind == "failover"]
    assert (event.sensor, event.imu, event.reason, event.selected) == ("gyro", 0, "STALE", 1)
    assert 34 * PERIOD_S <= event.t_s - 1.0 <= 36 * PERIOD_S
    assert event.text() == "Gyro #0 fail:  STALE!\t"
    after = res.trace.data[:, K.T_TIME] > event.t_s
    assert set(_column(res, K.T_SEL_GYRO)[after]) == {1.0} and set(_column(res, K.T_SEL_ACC)) == {0.0}
    m = res.metrics.to_json()
    assert m["lost_control_t_s"] is None and m["steady_state_error_deg"] < 1.0  # it flies on IMU 1


def test_a_single_stuck_axis_is_not_seen_by_px4s_rules():
    res = _fly(["imu0.gyro_y=stuck:hold@1"], 2, duration_s=2.0)
    assert [e for e in imu_events(res.trace.names, res.trace.data) if e.kind == "failover"] == []
    assert set(_column(res, K.T_SEL_GYRO)) == {0.0}


def test_a_gyro_switched_off_times_out_after_40_ms_and_its_twin_takes_over():
    sim = SimulationParams(profile="px4", rate_hz=RATE_HZ, imus=2)
    veh = Vehicle(sim, seed=3)
    off_at = None
    rows = []
    for k in range(1500):
        if k == 1000:
            veh.set_imu_off(0, accel=False)
            off_at = veh.time_s
        veh.sense()
        rows.append(veh.actuate().copy())
    assert veh.imu_off(0) == (True, False)
    with pytest.raises(ValueError, match="has 2"):
        veh.set_imu_off(2)
    (event,) = imu_events(trace_names(sim), np.array(rows))
    assert (event.kind, event.sensor, event.imu, event.reason, event.selected) == ("failover", "gyro", 0, "TIMEOUT", 1)
    assert 0.040 < event.t_s - off_at <= 0.040 + 2 * PERIOD_S


def test_a_gyro_bias_of_20_deg_s_is_named_by_the_selector_with_three_imus_only():
    three = imu_events(*_trace(_fly(["imu1.gyro_y=hard_over:20@1"], 3)))
    two = imu_events(*_trace(_fly(["imu1.gyro_y=hard_over:20@1"], 2, duration_s=7.0)))
    ((e3,), (e2,)) = ([e for e in three if e.kind == "selector"], [e for e in two if e.kind == "selector"])
    assert (e3.sensor, e3.imu) == ("gyro", 1) and (e2.sensor, e2.imu) == ("gyro", -2)
    # PX4's numbers: ~13 deg/s (three) or 10 deg/s (two) of inconsistency, 6 or 3 above 7 deg/s, to 15 deg
    assert 2.0 < e3.t_s - 1.0 < 3.0 and 4.5 < e2.t_s - 1.0 < 6.0
    assert "IMU 1" in e3.text() and "unknown" in e2.text()
    assert not [e for e in three + two if e.kind == "failover"]  # a bias is no failover: PX4 flies on IMU 0 throughout


def test_a_bias_under_the_selectors_threshold_is_never_found():
    res = _fly(["imu1.gyro_y=hard_over:5@1"], 3, duration_s=6.0)
    assert imu_events(*_trace(res)) == []


def test_priorities_choose_the_primary():
    res = _fly((), 3, duration_s=0.5, imu_priorities=(50, 50, 75))
    assert set(_column(res, K.T_SEL_GYRO)) == {2.0}


def test_one_imu_has_nothing_to_fail_over_to():
    res = _fly(["imu0.gyro_x=stuck:hold@1", "imu0.gyro_y=stuck:hold@1", "imu0.gyro_z=stuck:hold@1"], 1)
    assert res.to_json()["imus"] == 1
    assert set(_column(res, K.T_SEL_GYRO)) == {0.0}
    assert res.metrics.lost_control_t_s is not None  # the rate loop flies on a frozen gyro


def test_a_fault_on_an_imu_the_vehicle_lacks_is_refused():
    with pytest.raises(ValueError, match="IMU"):
        _fly(["imu2.gyro_y=hard_over:20@1"], 2, duration_s=0.1)


def test_the_paper_profile_has_one_imu_and_no_selection():
    with pytest.raises(ValueError, match="one IMU"):
        SimulationParams(imus=2)
    assert "imu_events" not in run_scenario(ScenarioConfig(duration_s=0.1)).to_json()


def _trace(res):
    return res.trace.names, res.trace.data
