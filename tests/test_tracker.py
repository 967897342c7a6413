"""Residual tracker (Eq. 15) and gyro witness on simulated runs."""

from __future__ import annotations

import numpy as np
import pytest

from aftc_companion.core.history import History
from aftc_companion.core.tracker import ResidualTracker, TrackerConfig, TrackerOutput, track_arrays
from aftc_companion.research.training import track_trace
from aftc_companion.core.witness import HISTORY_SAMPLES, WITNESS_FEATURE_NAMES, witness_features, witness_features_one, witness_glr
from sitl_shim import kernel as K
from aftc_companion.core.faults import parse_fault
from sitl_shim.scenario import ScenarioConfig, run_scenario

from tests.conftest import DEG, NOISE_FREE_IMU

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


@pytest.mark.parametrize("where", [-1, -2, -7, -19])
def test_one_lone_repeat_is_not_a_stuck_signature(where):
    """Two float32 samples of a noisy pitch can be equal by chance (~1e-6 per sample, once in
    a flight of a few minutes at 1 kHz); only a run of repeats counts."""
    rng = np.random.default_rng(1)
    y = 0.15 + 0.0045 * rng.standard_normal(HISTORY_SAMPLES)
    nu = 0.0045 * rng.standard_normal(HISTORY_SAMPLES)
    y[where] = y[where - 1]
    names = list(WITNESS_FEATURE_NAMES)
    lone = witness_features(y, nu)
    assert lone[names.index("w_run20")] == 0.0 and lone[names.index("w_run5")] == 0.0
    y[where - 2] = y[where - 1]  # a second repeat next to it: a run
    run = witness_features(y, nu)
    assert run[names.index("w_run20")] == pytest.approx(2 / 20)
    one = np.empty(run.size)
    witness_features_one(y, nu, one)
    np.testing.assert_allclose(one, run, rtol=1e-9, atol=1e-15)


def test_per_sample_glr_equals_the_feature():
    rng = np.random.default_rng(2)
    nu = 0.0045 * rng.standard_normal(HISTORY_SAMPLES)
    nu[-17:] += 0.004  # a small step 17 samples ago
    y = 0.17 + nu
    feats = witness_features(y, nu)
    z = witness_glr(nu)
    assert z == pytest.approx(feats[list(WITNESS_FEATURE_NAMES).index("w_glr40")], rel=1e-12)
    assert z > 3.0
    assert witness_glr(np.zeros(HISTORY_SAMPLES)) == 0.0  # the noise floor keeps it finite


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
    np.testing.assert_array_equal(History(4, fill=2.0).view_last(2), [2.0, 2.0])


def test_history_view_is_contiguous_and_follows_every_write():
    h = History(5, fill=0.0)
    for v in range(13):  # wraps twice
        h.push(float(v))
        np.testing.assert_array_equal(h.view_last(5), h.range(h.count - 5, h.count))
    h.assign(10, [-1.0, -2.0])
    view = h.view_last(5)
    np.testing.assert_array_equal(view, [8, 9, -1, -2, 12])
    assert view.flags.c_contiguous and not view.flags.writeable
    with pytest.raises(IndexError):
        h.view_last(6)
