"""Plant model and integrator (paper Eq. 1-3): accuracy at the 1 ms step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim import kernel as K
from sitl_shim.params import PlantParams, SimulationParams
from sitl_shim.vehicle import build_vehicle_arrays, pack_params

DT_S = 1e-3
NOMINAL = np.ones(10)  # no perturbation


def _integrate(x0, wcmd, p, dt_s, duration_s, gust_nm=0.0):
    x = x0.copy()
    work = np.empty((5, K.N_X))
    for _ in range(int(round(duration_s / dt_s))):
        K.rk4_step(x, wcmd, gust_nm, 0.0, p, dt_s, work)
    return x


def _hover_state(p):
    x = np.zeros(K.N_X)
    w = math.sqrt(p[K.P_MASS] * p[K.P_G] / (4.0 * p[K.P_KF]))
    x[K.X_W : K.X_W + 4] = w
    return x, np.full(4, w)


def test_hover_is_an_equilibrium():
    p = pack_params(SimulationParams(), NOMINAL)
    x0, wcmd = _hover_state(p)
    x = _integrate(x0, wcmd, p, DT_S, 2.0)
    np.testing.assert_allclose(x, x0, atol=1e-9)


def test_rotor_step_matches_the_analytic_second_order_response():
    """Eq. 3 alone: the rotor speed step response of a damped second-order system."""
    p = pack_params(SimulationParams(), NOMINAL)
    wn, zeta = p[K.P_WN], p[K.P_ZETA]
    x0, wcmd = _hover_state(p)
    w0 = x0[K.X_W]
    step = 50.0
    x = x0.copy()
    work = np.empty((5, K.N_X))
    wd = wn * math.sqrt(1.0 - zeta**2)
    worst = 0.0
    for k in range(1, 101):
        # rotors in the same pair change together: no net moment, pure climb
        K.rk4_step(x, wcmd + step, 0.0, 0.0, p, DT_S, work)
        t = k * DT_S
        exact = w0 + step * (1.0 - math.exp(-zeta * wn * t) * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * math.sin(wd * t)))
        worst = max(worst, abs(x[K.X_W] - exact))
    assert worst < 1e-5 * step  # RK4 at w_n dt ~ 0.1: error ~ (w_n dt)^5 / 120


def test_one_ms_step_agrees_with_a_ten_times_finer_step():
    """A tumbling, drifting body with unequal rotors and a gust: 1 ms vs 0.1 ms RK4."""
    p = pack_params(SimulationParams(), np.array([1.05, 0.95, 1.08, 0.92, 1.1, 0.97, 1.02, 1.0, 1.0, 1.0]))
    x0, wcmd = _hover_state(p)
    x0[K.X_RATE : K.X_RATE + 3] = (0.3, -0.2, 0.5)
    x0[K.X_VEL : K.X_VEL + 3] = (2.0, -1.0, 0.5)
    wcmd = wcmd * np.array([1.02, 0.99, 1.01, 0.98])
    coarse = _integrate(x0, wcmd, p, DT_S, 0.5, gust_nm=0.01)
    fine = _integrate(x0, wcmd, p, DT_S / 10, 0.5, gust_nm=0.01)
    angles = slice(K.X_EUL, K.X_EUL + 3)
    assert np.max(np.abs(coarse[angles] - fine[angles])) < 1e-8  # rad
    scale = np.maximum(np.abs(fine), 1.0)
    assert np.max(np.abs(coarse - fine) / scale) < 1e-7
    # and the motion is not trivial: the body has turned by a sizeable angle
    assert np.max(np.abs(fine[angles] - x0[angles])) > 0.1


def test_pitch_moment_sign_and_gust():
    """More thrust on the front rotors (1, 2) pitches the nose up; a gust adds to U3, a roll moment to U2."""
    p = pack_params(SimulationParams(), NOMINAL)
    x0, wcmd = _hover_state(p)
    dx = np.empty(K.N_X)
    x = x0.copy()
    x[K.X_W : K.X_W + 2] += 10.0
    K.plant_rhs(x, wcmd, 0.0, 0.0, p, dx)
    assert dx[K.X_RATE + 1] > 0.0
    K.plant_rhs(x0, wcmd, 0.01, 0.0, p, dx)
    assert dx[K.X_RATE + 1] == pytest.approx(0.01 / PlantParams().inertia_y_kgm2)
    assert dx[K.X_RATE] == 0.0
    K.plant_rhs(x0, wcmd, 0.0, 0.01, p, dx)  # the px4 profile's turbulence also rolls
    assert dx[K.X_RATE] == pytest.approx(0.01 / PlantParams().inertia_x_kgm2)
    assert dx[K.X_RATE + 1] == 0.0


def test_perturbation_is_drawn_from_the_seed_within_bounds():
    sim = SimulationParams()
    a = build_vehicle_arrays(sim, 3).factors
    b = build_vehicle_arrays(sim, 3).factors
    c = build_vehicle_arrays(sim, 4).factors
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a - 1.0) <= sim.uncertainty)
    nominal = build_vehicle_arrays(SimulationParams(uncertainty=0.0), 3)
    np.testing.assert_array_equal(nominal.factors, 1.0)


def test_accelerometer_reads_minus_g_in_hover():
    p = pack_params(SimulationParams(), NOMINAL)
    x0, _ = _hover_state(p)
    out = np.zeros(K.N_TRACE)
    noise = np.zeros(K.N_NOISE, dtype=np.float32)
    K.vehicle_sense(0, x0, np.zeros(K.N_FW), np.zeros(K.N_S), np.zeros((1, 3)), np.full(1, np.nan), p, np.zeros((1, 2)), 0, noise, out)
    assert out[K.T_ACC_Z] == pytest.approx(-p[K.P_G])
    assert out[K.T_ACC_X] == pytest.approx(0.0, abs=1e-12)
    assert out[K.T_GYRO_Y] == 0.0


def test_px4_imu_reads_minus_g_and_the_estimate_stays_level_in_hover_without_noise():
    """The px4 profile's IMU and estimator on a hovering body: -g on z, a level estimate, published at once."""
    sim = SimulationParams(profile="px4", px4=SimulationParams().px4.scaled(0.0), uncertainty=0.0)
    arr = build_vehicle_arrays(sim, 0)
    out = np.zeros(K.N_TRACE_PX4)
    noise = np.zeros(K.N_NOISE_PX4, dtype=np.float32)
    for k in range(3):
        K.px4_sense(k, arr.x, arr.fw, arr.sens, np.zeros((1, 3)), np.full(1, np.nan), arr.p, np.zeros((1, 2)), 0, noise, k == 0, out)
        assert out[K.T_ACC_RAW + 2] == pytest.approx(-arr.p[K.P_G])
        assert out[K.T_ACC_Z] == pytest.approx(-arr.p[K.P_G])  # the published sample of step 0, held
        assert out[K.T_PUBLISHED] == (1.0 if k == 0 else 0.0)
        assert (out[K.T_ROLL_EST], out[K.T_PITCH_EST], out[K.T_YAW_EST]) == (0.0, 0.0, 0.0)
        assert out[K.T_ATT_TIME] == pytest.approx(sim.px4.attitude_latency_s)
