"""Scenario runner: purity, batch equivalence, stepwise vehicle, fault model, hook."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.fault_kind import FaultKind
from sitl_shim import kernel as K
from aftc_companion.core.faults import FaultSpec, parse_fault
from sitl_shim.scenario import GustStep, ScenarioConfig, run_batch, run_scenario
from sitl_shim.vehicle import NOISE_BLOCK_STEPS, Vehicle

from tests.conftest import DEG, NOISE_FREE_IMU

FAULT_T_S = 1.5
FAULT_STEP = 1500


def _cfg(**kw) -> ScenarioConfig:
    return ScenarioConfig(**kw)


def test_same_seed_same_result_bit_for_bit():
    cfg = _cfg(seed=11, faults=(parse_fault("hard_over:2@1.5"),))
    a = run_scenario(cfg).trace.data
    b = run_scenario(cfg).trace.data
    np.testing.assert_array_equal(a, b)
    c = run_scenario(cfg.model_copy(update={"seed": 12})).trace.data
    assert not np.array_equal(a, c)


def test_alone_equals_inside_a_batch_bit_for_bit():
    configs = [
        _cfg(seed=1),
        _cfg(seed=2, faults=(parse_fault("stuck:hold@1.2"), parse_fault("hard_over:3@2.1"))),
        _cfg(seed=3, gusts=(GustStep(t_s=1.5, moment_nm=0.01),)),
        _cfg(seed=4, faults=(parse_fault("outlier:40@1.5"),)),
        _cfg(seed=5, faults=(parse_fault("slow_varying:0.94@0.7"),)),
    ]
    batch = run_batch(configs)
    for cfg, res in zip(configs, batch, strict=True):
        np.testing.assert_array_equal(run_scenario(cfg).trace.data, res.trace.data)
    # the order inside the batch does not matter either
    rev = run_batch(configs[::-1])[::-1]
    for a, b in zip(batch, rev, strict=True):
        np.testing.assert_array_equal(a.trace.data, b.trace.data)


def test_stepwise_vehicle_equals_the_scenario_runner():
    """The two-phase API (used by the companion and the MAVLink shim) is the same kernel."""
    faults = (parse_fault("hard_over:2@1.5"), parse_fault("outlier:40@0.5"))
    cfg = _cfg(seed=9, duration_s=2.5, faults=faults)  # not a whole number of noise blocks
    ref = run_scenario(cfg).trace.data
    veh = Vehicle(cfg.sim, seed=9, reference=[(r.t_s, r.pitch_rad) for r in cfg.reference], faults=faults)
    rows = np.array([veh.step().copy() for _ in range(cfg.n_steps)])
    np.testing.assert_array_equal(rows, ref)
    assert cfg.n_steps % NOISE_BLOCK_STEPS != 0


def test_vehicle_phases_must_alternate():
    veh = Vehicle()
    with pytest.raises(RuntimeError):
        veh.actuate()
    veh.sense()
    with pytest.raises(RuntimeError):
        veh.sense()


def _measured_minus_clean(fault: FaultSpec, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Measured pitch of a faulty run and true-plus-noise of the same samples."""
    faulty = run_scenario(_cfg(seed=seed, faults=(fault,))).trace
    clean = run_scenario(_cfg(seed=seed)).trace
    noise = clean["pitch_meas_rad"] - clean["pitch_true_rad"]  # same seed: same noise draws
    return faulty["pitch_meas_rad"], faulty["pitch_true_rad"] + noise


def test_hard_over_adds_its_bias_from_the_onset_sample():
    meas, sensor = _measured_minus_clean(parse_fault("hard_over:2@1.5"))
    np.testing.assert_array_equal(meas[:FAULT_STEP], sensor[:FAULT_STEP])
    np.testing.assert_allclose(meas[FAULT_STEP:] - sensor[FAULT_STEP:], 2.0 * DEG, atol=1e-12)


def test_slow_varying_scales_the_sensor_output():
    meas, sensor = _measured_minus_clean(parse_fault("slow_varying:0.94@1.5"))
    np.testing.assert_allclose(meas[FAULT_STEP:], 0.94 * sensor[FAULT_STEP:], rtol=1e-12)


def test_stuck_holds_the_onset_value_or_a_given_value():
    meas, sensor = _measured_minus_clean(parse_fault("stuck:hold@1.5"))
    assert np.all(meas[FAULT_STEP:] == sensor[FAULT_STEP])  # one value repeated exactly
    meas, _ = _measured_minus_clean(parse_fault("stuck:10@1.5"))
    assert np.all(meas[FAULT_STEP:] == 10.0 * DEG)


def test_outlier_is_a_one_sample_impulse():
    meas, sensor = _measured_minus_clean(parse_fault("outlier:40@1.5"))
    diff = meas - sensor
    assert diff[FAULT_STEP] == pytest.approx(40.0 * DEG)
    assert np.count_nonzero(np.abs(diff) > 1e-12) == 1  # the rest is round-off of the noise reconstruction


def test_sequential_faults_compose_in_onset_order():
    """Table 8 S1: slow-varying 0.94 at 1.5 s, then a 2 deg hard-over at 2 s on top."""
    faults = (parse_fault("hard_over:2@2"), parse_fault("slow_varying:0.94@1.5"))  # any order in
    tr = run_scenario(_cfg(seed=0, faults=faults)).trace
    clean = run_scenario(_cfg(seed=0)).trace
    sensor = tr["pitch_true_rad"] + clean["pitch_meas_rad"] - clean["pitch_true_rad"]
    k2 = 2000
    np.testing.assert_allclose(tr["pitch_meas_rad"][FAULT_STEP:k2], 0.94 * sensor[FAULT_STEP:k2], rtol=1e-12)
    np.testing.assert_allclose(tr["pitch_meas_rad"][k2:], 0.94 * sensor[k2:] + 2.0 * DEG, rtol=1e-12)


def test_external_pitch_replaces_the_measurement_while_fresh():
    """Feeding the true pitch through the hook makes a hard-over harmless."""
    fault = parse_fault("hard_over:5@0.5")
    veh = Vehicle(seed=0, reference=[(0.0, 10 * DEG)], faults=[fault])
    for _ in range(1500):
        row = veh.sense()
        veh.actuate(external_pitch_rad=row[K.T_PITCH_TRUE])
    assert row[K.T_EXT_USED] == 1.0
    assert abs(row[K.T_PITCH_TRUE] - 10 * DEG) < 0.3 * DEG
    assert abs(row[K.T_PITCH_MEAS] - row[K.T_PITCH_TRUE] - 5 * DEG) < 1.5 * DEG


def test_stale_external_pitch_falls_back_to_the_measurement():
    veh = Vehicle(seed=0, reference=[(0.0, 10 * DEG)])
    veh.sense()
    veh.actuate(external_pitch_rad=0.0)
    timeout_steps = int(round(veh.sim.firmware.external_pitch_timeout_s / veh.dt_s))
    used = []
    for _ in range(timeout_steps + 3):
        veh.sense()
        used.append(veh.actuate()[K.T_EXT_USED])
    # held for the timeout, then the firmware's own measurement again
    assert used[: timeout_steps] == [1.0] * timeout_steps
    assert used[-1] == 0.0
    # a stamp from the future is not trusted either
    veh.sense()
    row = veh.actuate(external_pitch_rad=0.0, external_stamp_s=veh.time_s + 1.0)
    assert row[K.T_EXT_USED] == 0.0
    with pytest.raises(ValueError):
        veh.sense()
        veh.actuate(external_pitch_rad=math.nan)


def test_faults_can_be_injected_and_cleared_while_running():
    veh = Vehicle(seed=0, reference=[(0.0, 0.0)])
    for _ in range(100):
        veh.step()
    veh.inject_fault(FaultSpec(kind=FaultKind.STUCK, t_s=veh.time_s, value=0.3))
    assert veh.step()[K.T_PITCH_MEAS] == 0.3
    veh.clear_faults()
    assert veh.step()[K.T_PITCH_MEAS] != 0.3


def test_noise_free_run_has_no_noise():
    tr = run_scenario(_cfg(sim=_cfg().sim.model_copy(update={"imu": NOISE_FREE_IMU}))).trace
    np.testing.assert_array_equal(tr["pitch_meas_rad"], tr["pitch_true_rad"])


@pytest.mark.parametrize(
    "text, message",
    [
        ("hard_over:2", "KIND:SIZE@T"),
        ("wobble:2@1", "unknown fault label"),
        ("normal:0@1", "not a fault"),
        ("hard_over:hold@1", "hold"),
        ("hard_over:x@1", "SIZE"),
        ("hard_over:2@nan", "finite"),
        ("slow_varying:0@1", "gain"),
        ("outlier:400@1", "180"),
        ("hard_over:2@-1", "t_s"),
    ],
)
def test_parse_fault_rejects_bad_text(text, message):
    with pytest.raises(ValueError, match=message):
        parse_fault(text)


def test_run_batch_requires_equal_lengths_and_pftc():
    with pytest.raises(ValueError, match="same number of steps"):
        run_batch([_cfg(duration_s=1.0), _cfg(duration_s=2.0)])
    with pytest.raises(ValueError, match="aftc"):
        run_scenario(_cfg(controller="aftc"))
