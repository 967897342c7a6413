"""The px4 profile's firmware: PX4's attitude and rate controllers, part by part and in flight.

The parts against independent arithmetic (scipy's Butterworth design, the closed forms of the
quaternion error); the cascade in flight against what PX4's defaults give on PX4's own SITL
quadrotor (rise and overshoot of attitude steps, no coupling into the other axes).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sitl_shim import kernel as K
from sitl_shim.params import Px4ControlParams, SimulationParams
from sitl_shim.px4_control import attitude_rate_setpoint, euler_quaternion, lowpass2p, lowpass2p_coefficients, lowpass2p_reset, rate_torque
from sitl_shim.scenario import ReferenceStep, ScenarioConfig, run_batch, run_scenario
from sitl_shim.vehicle import Vehicle, pack_params
from tests.conftest import DEG

signal = pytest.importorskip("scipy.signal")


def _params(**control) -> np.ndarray:
    sim = SimulationParams(profile="px4", px4_control=Px4ControlParams(**control))
    return pack_params(sim, np.ones(10))


# --- the gyro filters ---------------------------------------------------------------------------

@pytest.mark.parametrize("cutoff_hz", [30.0, 80.0, 250.0])
def test_the_gyro_filter_is_the_butterworth_scipy_designs(cutoff_hz):
    b, a = signal.butter(2, cutoff_hz / 500.0)
    c = np.array(lowpass2p_coefficients(1000.0, cutoff_hz))
    np.testing.assert_allclose(c[:3], b, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(c[3:], a[1:], rtol=1e-12, atol=1e-15)
    x = np.random.default_rng(1).standard_normal(500)
    state = np.zeros(2)
    y = np.array([lowpass2p(state, 0, v, c, 0) for v in x])
    np.testing.assert_allclose(y, signal.lfilter(b, a, x), rtol=1e-10, atol=1e-12)


def test_a_reset_filter_starts_in_steady_state_and_zero_cutoff_passes_through():
    c = np.array(lowpass2p_coefficients(1000.0, 30.0))
    state = np.zeros(2)
    lowpass2p_reset(state, 0, 0.7, c, 0)
    assert [lowpass2p(state, 0, 0.7, c, 0) for _ in range(3)] == pytest.approx([0.7] * 3, rel=1e-12)
    off = np.array(lowpass2p_coefficients(1000.0, 0.0))  # PX4: 0 turns the filter off
    assert [lowpass2p(np.zeros(2), 0, v, off, 0) for v in (1.0, -2.0)] == [1.0, -2.0]


# --- the attitude controller ---------------------------------------------------------------------

def _rate_sp(p, attitude, setpoint) -> np.ndarray:
    out = np.zeros(3)
    attitude_rate_setpoint(euler_quaternion(*attitude), euler_quaternion(*setpoint), p, K.P_MC_ATT_P, K.P_MC_RATE_MAX, K.P_MC_YAW_W, out)
    return out


@pytest.mark.parametrize("axis, gain", [(0, 6.5), (1, 6.5)])
def test_a_tilt_error_asks_p_times_twice_the_sine_of_half_the_error(axis, gain):
    p = _params()
    for err in (2 * DEG, 10 * DEG, 25 * DEG):
        sp = [0.0, 0.0, 0.0]
        sp[axis] = err
        want = np.zeros(3)
        want[axis] = gain * 2.0 * math.sin(err / 2.0)
        np.testing.assert_allclose(_rate_sp(p, (0.0, 0.0, 0.0), sp), want, atol=1e-12)


def test_a_yaw_error_is_weighted_by_mc_yaw_weight():
    p = _params()
    err = 20 * DEG
    got = _rate_sp(p, (0.0, 0.0, 0.0), (0.0, 0.0, err))
    np.testing.assert_allclose(got, [0.0, 0.0, 2.8 * 2.0 * math.sin(0.4 * err / 2.0)], atol=1e-12)
    heavier = _rate_sp(_params(yaw_weight=1.0), (0.0, 0.0, 0.0), (0.0, 0.0, err))
    assert heavier[2] == pytest.approx(2.8 * 2.0 * math.sin(err / 2.0), rel=1e-12)


def test_rate_setpoints_are_clipped_to_the_rate_limits():
    p = _params()
    got = _rate_sp(p, (0.0, 0.0, 0.0), (0.0, 50 * DEG, 0.0))  # 6.5 * 2 sin(25 deg) = 5.5 rad/s > 220 deg/s
    assert got[1] == pytest.approx(math.radians(220.0), rel=1e-12)
    slower = _rate_sp(_params(pitch_rate_max_deg_s=90.0), (0.0, 0.0, 0.0), (0.0, 50 * DEG, 0.0))
    assert slower[1] == pytest.approx(math.radians(90.0), rel=1e-12)


def test_the_error_is_taken_in_body_axes_whatever_the_heading():
    p = _params()
    # a pitch error seen at a 90 deg heading is still a body-y rate
    got = _rate_sp(p, (0.0, 0.0, 90 * DEG), (0.0, 5 * DEG, 90 * DEG))
    np.testing.assert_allclose(got, [0.0, 6.5 * 2.0 * math.sin(2.5 * DEG), 0.0], atol=1e-12)


# --- the rate controller ------------------------------------------------------------------------

def _torque(p, fw, rate, rate_sp, accel, dt=1e-3):
    out = np.zeros(3)
    rate_torque(np.asarray(rate, float), np.asarray(rate_sp, float), np.asarray(accel, float), fw, K.FW_MC_INT, K.FW_MC_SAT, p, K.P_MC_RATE_P, K.P_MC_RATE_I, K.P_MC_RATE_D, K.P_MC_INT_LIM, dt, out)
    return out


def test_the_rate_loop_is_p_plus_i_minus_d_on_the_measurement():
    p = _params()
    fw = np.zeros(K.N_FW)
    fw[K.FW_MC_INT : K.FW_MC_INT + 3] = (0.01, -0.02, 0.03)
    got = _torque(p, fw, rate=(0.1, 0.0, 0.0), rate_sp=(0.3, -0.2, 0.1), accel=(2.0, 1.0, -1.0))
    want = [0.15 * 0.2 + 0.01 - 0.003 * 2.0, 0.15 * -0.2 - 0.02 - 0.003 * 1.0, 0.2 * 0.1 + 0.03 - 0.0]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # the integrator moves after the output, by I e dt with PX4's gain reduction (1 - (e / 400 deg/s)^2)
    f = [1 - (e / math.radians(400)) ** 2 for e in (0.2, -0.2, 0.1)]
    np.testing.assert_allclose(fw[K.FW_MC_INT : K.FW_MC_INT + 3], [0.01 + f[0] * 0.2 * 0.2e-3, -0.02 - f[1] * 0.2 * 0.2e-3, 0.03 + f[2] * 0.1 * 0.1e-3], rtol=1e-12)
    # MC_*RATE_K scales P, I and D
    doubled = _torque(_params(roll_rate_k=2.0), np.zeros(K.N_FW), rate=(0.0, 0.0, 0.0), rate_sp=(0.3, 0.0, 0.0), accel=(1.0, 0.0, 0.0))
    assert doubled[0] == pytest.approx(2.0 * (0.15 * 0.3 - 0.003 * 1.0), rel=1e-12)


def test_the_integrator_is_held_where_the_allocator_saturates_and_clipped_at_its_limit():
    p = _params()
    fw = np.zeros(K.N_FW)
    fw[K.FW_MC_SAT : K.FW_MC_SAT + 3] = (1.0, -1.0, 0.0)
    _torque(p, fw, rate=(0.0, 0.0, 0.0), rate_sp=(1.0, -1.0, 1.0), accel=(0.0, 0.0, 0.0))
    assert fw[K.FW_MC_INT] == 0.0 and fw[K.FW_MC_INT + 1] == 0.0  # no further into the saturation
    assert fw[K.FW_MC_INT + 2] > 0.0
    _torque(p, fw, rate=(0.0, 0.0, 0.0), rate_sp=(-1.0, 1.0, 0.0), accel=(0.0, 0.0, 0.0))
    assert fw[K.FW_MC_INT] < 0.0 and fw[K.FW_MC_INT + 1] > 0.0  # out of it, freely
    fw[:] = 0.0
    for _ in range(20_000):  # 20 s of a 1 rad/s error: far past the 0.3 limit
        _torque(p, fw, rate=(0.0, 0.0, 0.0), rate_sp=(1.0, 1.0, 1.0), accel=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(fw[K.FW_MC_INT : K.FW_MC_INT + 3], 0.3)
    out = _torque(p, fw, rate=(0.0, 0.0, 0.0), rate_sp=(50.0, -50.0, 0.0), accel=(0.0, 0.0, 0.0))
    assert out[0] == 1.0 and out[1] == -1.0  # a normalised torque


# --- the cascade in flight ------------------------------------------------------------------------

#: PX4's defaults on PX4's own quadrotor, in the same terms: a first-order attitude loop of gain
#: MC_PITCH_P = 6.5 over a rate loop some five times faster rises (10-90 %) in about
#: 2.2 / 6.5 = 0.34 s minus the rate loop's lag, with little overshoot.
STEP_DEG = 10.0


def _step_responses(axis: str, seeds=range(4)):
    pitch, roll = (STEP_DEG * DEG, 0.0) if axis == "pitch" else (0.0, STEP_DEG * DEG)
    ref = (ReferenceStep(t_s=0.0, pitch_rad=0.0), ReferenceStep(t_s=1.0, pitch_rad=pitch, roll_rad=roll))
    sim = SimulationParams(profile="px4")
    return run_batch([ScenarioConfig(seed=s, duration_s=3.0, reference=ref, sim=sim) for s in seeds])


def step_figures(t, y_deg, t_step, size_deg):
    """Rise time (10-90 %), overshoot (%) and the final value of a step response."""
    m = t >= t_step
    tt, yy = t[m], y_deg[m] / size_deg
    rise = tt[np.argmax(yy >= 0.9)] - tt[np.argmax(yy >= 0.1)]
    return rise, 100.0 * (yy.max() - 1.0), float(yy[-500:].mean())


@pytest.mark.parametrize("axis, other", [("pitch", "roll"), ("roll", "pitch")])
def test_pitch_and_roll_steps_rise_as_px4s_defaults_do_without_coupling(axis, other):
    for r in _step_responses(axis):
        t = r.trace["time_s"]
        rise, overshoot, final = step_figures(t, np.degrees(r.trace[f"{axis}_true_rad"]), 1.0, STEP_DEG)
        assert 0.18 <= rise <= 0.34, rise
        assert overshoot < 5.0, overshoot
        assert final == pytest.approx(1.0, abs=0.02)  # the rate integrators take the trim
        assert np.abs(np.degrees(r.trace[f"{other}_true_rad"])).max() < 0.3
        assert np.abs(np.degrees(r.trace["yaw_true_rad"])).max() < 0.3  # heading held
        assert np.abs(r.trace["altitude_true_m"]).max() < 0.05


def test_the_trace_records_the_cascade_and_the_torque_stays_inside_its_range():
    r = _step_responses("pitch", seeds=[0])[0]
    tr = r.trace
    late = tr["time_s"] >= 2.5
    assert np.abs(tr["rate_sp_y_rad_s"]).max() == pytest.approx(6.5 * 2 * math.sin(5 * DEG), rel=0.05)  # at the step
    assert np.abs(tr["torque_sp_y"]).max() < 1.0  # a 10 deg step does not saturate
    assert np.abs(tr["rate_filtered_y_rad_s"][late]).max() < 0.05
    assert np.all(tr["reference_roll_rad"] == 0.0)
    np.testing.assert_array_equal(tr["reference_td_rad"], tr["reference_rad"])  # no TD in PX4's cascade


def test_the_firmware_flies_the_estimate_and_the_companions_pitch_when_fresh():
    sim = SimulationParams(profile="px4")
    a, b = Vehicle(sim, seed=3), Vehicle(sim, seed=3)
    for k in range(1500):
        a.step()
        row = b.sense()
        # from 0.5 s on the companion answers each step's estimate 1 deg high: the vehicle pitches down by as much
        b.actuate(row[K.T_PITCH_EST] + 1 * DEG if k >= 500 else None)
    assert math.degrees(a.sense()[K.T_PITCH_TRUE]) == pytest.approx(0.0, abs=0.1)
    assert math.degrees(b.sense()[K.T_PITCH_TRUE]) == pytest.approx(-1.0, abs=0.15)


def test_roll_steps_are_refused_in_the_paper_profile():
    with pytest.raises(ValueError, match="px4"):
        ScenarioConfig(reference=(ReferenceStep(t_s=0.0, pitch_rad=0.0, roll_rad=5 * DEG),))
    with pytest.raises(ValueError, match="px4"):
        Vehicle(SimulationParams(), reference=[(0.0, 0.0, 5 * DEG)])
    r = run_scenario(ScenarioConfig(reference=(ReferenceStep(t_s=0.0, pitch_rad=0.0, roll_rad=5 * DEG),), duration_s=0.5, sim=SimulationParams(profile="px4")))
    assert r.to_json()["reference"] == [{"t_s": 0.0, "pitch_deg": 0.0, "roll_deg": pytest.approx(5.0)}]


@pytest.mark.parametrize("imus", [1, 2, 3])
def test_simulate_prints_each_steps_response_beside_px4_sitls(imus, capsys):
    """`aftc simulate --profile px4`: rise and overshoot of every pitch and roll step, with PX4 SITL's beside them."""
    from aftc_companion.apps import cli
    from sitl_shim.metrics import PX4_SITL_STEP_RESPONSE

    assert cli.main(["simulate", "--profile", "px4", "--imus", str(imus), "--reference", "10@0.5,0@2.5", "--roll-reference", "10@4.5", "--duration", "6.5", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [(r["axis"], r["from_deg"], r["to_deg"]) for r in doc["responses"]] == [("pitch", 0.0, 10.0), ("pitch", 10.0, 0.0), ("roll", 0.0, 10.0)]
    lo, hi = PX4_SITL_STEP_RESPONSE["rise_s"]
    for r in doc["responses"]:
        assert lo <= r["rise_s"] <= hi and r["overshoot_pct"] < 3.0, r
    assert cli.main(["simulate", "--profile", "px4", "--imus", str(imus), "--duration", "1"]) == 0
    out = capsys.readouterr().out
    assert f"steps ({imus} IMU" in out and "PX4 v1.12.3 SITL" in out and "pitch 0 -> 10 deg at 0 s: rise 0.2" in out
