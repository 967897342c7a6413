"""Closed-loop behaviour of the LADRC firmware on the simulated vehicle (issue 2 done-when).

Paper Fig. 5 (normal state with 10 % uncertainty and a 0.01 N m gust) and the
passive controller's degradation under each sensor fault (Sec. 2.3).
"""

from __future__ import annotations

import numpy as np
import pytest

from aftc_companion.core.faults import parse_fault
from sitl_shim.metrics import compute_metrics
from sitl_shim.params import SimulationParams
from sitl_shim.scenario import GustStep, ScenarioConfig, run_batch

from tests.conftest import DEG, NOISE_FREE_IMU

SEEDS = range(8)
GUST = (GustStep(t_s=1.5, moment_nm=0.01),)  # Fig. 5b
GUST_STEP = 1500
GUST_NM = 0.01
SETTLING_GOAL_S = 0.6  # issue 2; paper Fig. 5a: 0.49 s
J_Y = 0.0097  # nominal J_y: moment = z3 / b0


def _runs(sim: SimulationParams, seeds=SEEDS, **kw):
    return run_batch([ScenarioConfig(seed=s, sim=sim, **kw) for s in seeds])


def test_normal_state_settles_within_goal_noise_free():
    sim = SimulationParams(imu=NOISE_FREE_IMU)  # 10 % uncertainty, deterministic response
    for r in _runs(sim, gusts=GUST):
        assert r.metrics.settling_time_s is not None
        assert r.metrics.settling_time_s <= SETTLING_GOAL_S
        assert r.metrics.overshoot_pct < 2.0


def test_normal_state_ensemble_mean_settles_within_goal_with_noise():
    """With the paper's 0.0045 rad noise each run jitters ~0.08 deg RMS (see docs/firmware.md);
    the mean response over noise seeds settles as the noise-free one does."""
    runs = _runs(SimulationParams(), seeds=range(32), gusts=GUST)
    tr = runs[0].trace
    mean_pitch = np.mean([r.trace["pitch_true_rad"] for r in runs], axis=0)
    m = compute_metrics(tr["time_s"], mean_pitch, tr["reference_rad"], tr["reference_td_rad"], [(0.0, 10 * DEG), (2.0, 8 * DEG)], [], 1e-3)
    assert m.settling_time_s is not None and m.settling_time_s <= SETTLING_GOAL_S
    jitter = np.std([r.trace["pitch_true_rad"][800:1500] for r in runs]) / DEG
    assert jitter < 0.15  # deg RMS: the noise-driven motion stays well below a degree


def test_leso_estimates_the_gust_nominal_model():
    sim = SimulationParams(imu=NOISE_FREE_IMU, uncertainty=0.0)
    (r,) = _runs(sim, seeds=[0], gusts=GUST)
    z3 = r.trace["leso_z3_rad_s2"]
    estimate_nm = (z3[GUST_STEP + 100] - z3[GUST_STEP - 1]) * J_Y
    assert estimate_nm == pytest.approx(GUST_NM, rel=0.10)


def test_leso_tracks_the_true_total_disturbance_with_uncertainty():
    """With 10 % model error the total disturbance is the gust plus the b-mismatch acting on the
    counter-moment; the LESO follows that total, within 10 % of the gust, 0.1 s after onset."""
    sim = SimulationParams(imu=NOISE_FREE_IMU)
    for r in _runs(sim, gusts=GUST):
        z3 = r.trace["leso_z3_rad_s2"]
        f = r.trace["total_disturbance_true_rad_s2"]
        k = GUST_STEP + 100
        assert abs(z3[k] - f[k]) * J_Y <= 0.10 * GUST_NM


def test_leso_gust_estimate_with_noise_by_common_random_numbers():
    """The noisy z3 (std ~7 rad/s^2) hides a 1 rad/s^2 gust sample by sample; the same seed with
    and without the gust shares every noise draw, so the difference isolates the gust response."""
    sim = SimulationParams(uncertainty=0.0)
    with_gust = _runs(sim, seeds=range(4), gusts=GUST)
    without = _runs(sim, seeds=range(4))
    for a, b in zip(with_gust, without, strict=True):
        d = (a.trace["leso_z3_rad_s2"] - b.trace["leso_z3_rad_s2"]) * J_Y
        assert d[GUST_STEP + 100] == pytest.approx(GUST_NM, rel=0.10)


def _faulty(fault: str, seeds=SEEDS):
    return _runs(SimulationParams(), seeds=seeds, faults=(parse_fault(fault),))


def test_pftc_hard_over_leaves_the_bias_as_true_pitch_error():
    for r in _faulty("hard_over:2@1.5"):
        assert r.metrics.steady_state_error_deg == pytest.approx(2.0, abs=0.2)
        assert r.metrics.fault_settling_time_s is None


def test_pftc_stuck_sensor_loses_the_attitude():
    for r in _faulty("stuck:hold@1.5"):
        assert r.metrics.lost_control_t_s is not None
        assert r.metrics.max_abs_error_deg > 60.0


def test_pftc_slow_varying_leaves_six_percent_error():
    """Gain 0.94: the loop holds 0.94 theta = r, so theta = r / 0.94, 6.4 % above r."""
    for r in _faulty("slow_varying:0.94@1.5"):
        ref_end = 8.0
        assert r.metrics.steady_state_error_deg / ref_end == pytest.approx(1 / 0.94 - 1, abs=0.015)


def test_pftc_outlier_transient_dies_out():
    for r in _faulty("outlier:40@1.5"):
        assert r.metrics.max_abs_error_deg > 1.0  # a visible transient
        assert r.metrics.lost_control_t_s is None
        assert r.metrics.steady_state_error_deg < 0.2  # gone by the end
