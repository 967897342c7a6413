"""Residual tracker (Eq. 15) and gyro witness on simulated runs."""

from __future__ import annotations

import numpy as np
import pytest

from aftc_companion.history import History
from aftc_companion.tracker import ResidualTracker, TrackerConfig, TrackerOutput, track_arrays
from aftc_companion.training import track_trace
from aftc_companion.witness import HISTORY_SAMPLES, witness_features, witness_features_one
from sitl_shim import kernel as K
from sitl_shim.faults import parse_fault
from sitl_shim.scenario import ScenarioConfig, run_scenario

from .conftest import DEG, NOISE_FREE_IMU

FAULT_STEP = 1500


def _tracked(**kw):
    res = run_scenario(ScenarioConfig(**kw))
    return res.trace.data, track_trace(res.trace.data)


def test_maneuvers_leave_the_residual_far_below_the_noise():
    """Noise-free, 10 % model error, both reference steps: with the TD-smoothed reference the
    LESO lag is tiny, and e_l = e_s - e_n stays four orders below the 0.26 deg sensor noise."""
    sim = ScenarioConfig().sim.model_copy(update={"imu": NOISE_FREE_IMU})
    _, out = _tracked(sim=sim)
    assert np.max(np.abs(out[:, TrackerOutput.EL])) < 1e-4  # rad
    assert np.max(np.abs(out[:, TrackerOutput.EN])) < 1e-4


def test_witness_innovation_keeps_a_bias_that_the_leso_absorbs():
    _, out = _tracked(seed=3, faults=(parse_fault("hard_over:2@1.5"),))
    nu = out[:, TrackerOutput.NU] / DEG
    es = out[:, TrackerOutput.ES] / DEG
    pre = nu[FAULT_STEP - 500 : FAULT_STEP].mean()
    late = slice(FAULT_STEP + 200, FAULT_STEP + 400)  # 0.2-0.4 s after the onset
    k = TrackerConfig().cf_gain_rad_s  # the witness forgets at this rate: 2 exp(-k 0.3 s) ~ 1.72
    assert nu[late].mean() - pre == pytest.approx(2.0 * np.exp(-k * 0.3), abs=0.15)
    assert abs(es[late].mean()) < 0.05  # the LESO residual has forgotten it


def test_streaming_tracker_equals_the_offline_arrays():
    data, out = _tracked(seed=1, duration_s=0.5)
    tr = ResidualTracker()
    for k, row in enumerate(data):
        o = tr.update(row[K.T_PITCH_MEAS], row[K.T_U_APPLIED], row[K.T_REF], row[K.T_ROLL_MEAS], row[K.T_GYRO_Y], row[K.T_GYRO_Z])
        np.testing.assert_array_equal(o, out[k])


def test_innovation_gate_replaces_implausible_samples_for_a_bounded_run():
    cfg = TrackerConfig(innovation_gate_rad=0.025, innovation_gate_max_samples=10)
    data, _ = _tracked(seed=2, faults=(parse_fault("hard_over:5@1.5"),))
    out = track_arrays(cfg, data[:, K.T_PITCH_MEAS], data[:, K.T_U_APPLIED], data[:, K.T_REF], data[:, K.T_ROLL_MEAS], data[:, K.T_GYRO_Y], data[:, K.T_GYRO_Z])
    gated = out[:, TrackerOutput.GATED]
    assert gated[:FAULT_STEP].sum() == 0  # never in normal flight
    assert np.all(gated[FAULT_STEP : FAULT_STEP + 10] == 1.0)
    assert gated[FAULT_STEP + 10] == 0.0  # the run is bounded
    used = out[FAULT_STEP : FAULT_STEP + 10, TrackerOutput.USED]
    true = data[FAULT_STEP : FAULT_STEP + 10, K.T_PITCH_TRUE]
    assert np.max(np.abs(used - true)) < 0.5 * DEG  # the witness, not the 5 deg bias


def test_frozen_witness_follows_the_gyro_alone():
    data, _ = _tracked(seed=4, duration_s=2.0)
    tr = ResidualTracker()
    for row in data[:1000]:
        tr.update(row[K.T_PITCH_MEAS], row[K.T_U_APPLIED], row[K.T_REF], row[K.T_ROLL_MEAS], row[K.T_GYRO_Y], row[K.T_GYRO_Z])
    tr.freeze()
    tr.substitute(True)
    for row in data[1000:]:
        o = tr.update(123.0, row[K.T_U_APPLIED], row[K.T_REF], row[K.T_ROLL_MEAS], row[K.T_GYRO_Y], row[K.T_GYRO_Z])  # garbage measurement
    assert abs(o[TrackerOutput.USED] - data[-1, K.T_PITCH_TRUE]) < 0.3 * DEG


def test_compiled_witness_features_equal_the_batch_path():
    rng = np.random.default_rng(0)
    y = 0.17 + 0.0045 * rng.standard_normal((6, HISTORY_SAMPLES))
    nu = 0.0045 * rng.standard_normal((6, HISTORY_SAMPLES))
    y[1, -15:] = y[1, -16]  # stuck tail
    nu[2, -1] += 0.7  # spike
    y[3] = 0.0  # flat
    batch = witness_features(y, nu)
    one = np.empty(batch.shape[1])
    for i in range(6):
        witness_features_one(y[i], nu[i], one)
        np.testing.assert_allclose(one, batch[i], rtol=1e-9, atol=1e-15)
    assert batch[1, 6] == pytest.approx(15 / 20)  # 16 equal samples: 15 repeated differences
    with pytest.raises(ValueError):
        witness_features(np.full(HISTORY_SAMPLES, np.nan), nu[0])


def test_history_reads_and_rewrites_by_absolute_index():
    h = History(8, fill=-1.0)
    for v in range(12):
        h.push(float(v))
    np.testing.assert_array_equal(h.last(4), [8, 9, 10, 11])
    h.assign(9, [0.5, 0.25])
    np.testing.assert_array_equal(h.range(8, 12), [8, 0.5, 0.25, 11])
    with pytest.raises(IndexError):
        h.range(2, 5)  # overwritten already
    fresh = History(4, fill=7.0)
    fresh.push(1.0)
    np.testing.assert_array_equal(fresh.last(3), [7.0, 7.0, 1.0])
