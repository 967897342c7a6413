"""LADRC primitives: gains, LESO, TD (paper Eq. 8, 9, 11)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.control import Leso3, ladrc_control, leso3_update, leso_gains, pd_gains, td_update

DT_S = 1e-3
OMEGA_O = 100.0
OMEGA_C = 20.0


def test_bandwidth_gains_place_the_poles():
    b1, b2, b3 = leso_gains(OMEGA_O)
    # characteristic polynomial s^3 + b1 s^2 + b2 s + b3 = (s + w_o)^3
    np.testing.assert_allclose(np.roots([1.0, b1, b2, b3]), [-OMEGA_O] * 3, rtol=1e-3)
    kp, kd = pd_gains(OMEGA_C)
    np.testing.assert_allclose(np.roots([1.0, kd, kp]), [-OMEGA_C] * 2, rtol=1e-6)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_gains_reject_bad_bandwidth(bad):
    with pytest.raises(ValueError, match="omega"):
        leso_gains(bad)
    with pytest.raises(ValueError, match="omega"):
        pd_gains(bad)


def test_leso_estimates_a_constant_disturbance():
    """Plant y'' = f + b0 u with constant f: z3 -> f, z1 -> y."""
    b0, f = 1.0 / 0.0097, 3.0
    leso = Leso3(OMEGA_O, b0, DT_S)
    y, ydot, u = 0.0, 0.0, 0.0
    for _ in range(300):  # 0.3 s, many observer time constants
        leso.update(y, u)
        u = 0.01 * math.sin(0.01)  # small known input
        ydot += DT_S * (f + b0 * u)
        y += DT_S * ydot
    assert leso.z[2] == pytest.approx(f, rel=0.02)
    assert leso.z[0] == pytest.approx(y, abs=1e-3)


def test_streaming_leso_is_the_compiled_kernel():
    rng = np.random.default_rng(7)
    leso = Leso3(OMEGA_O, 2.0, DT_S)
    z = np.zeros(3)
    b1, b2, b3 = leso_gains(OMEGA_O)
    for y, u in rng.normal(size=(200, 2)):
        e_stream = leso.update(y, u)
        e_kernel = leso3_update(z, y, u, DT_S, b1, b2, b3, 2.0)
        assert e_stream == e_kernel
    np.testing.assert_array_equal(leso.z, z)


def test_td_tracks_a_step_critically_damped():
    v = np.zeros(2)
    speed = 12.0
    trace = []
    for _ in range(2000):
        td_update(v, 1.0, DT_S, speed)
        trace.append(v[0])
    trace = np.asarray(trace)
    assert trace.max() <= 1.0 + 1e-9  # critically damped: no overshoot
    # 2 % settling of a critically damped pair is 5.83 / r'
    settle = np.flatnonzero(np.abs(trace - 1.0) > 0.02)[-1] * DT_S
    assert settle == pytest.approx(5.83 / speed, rel=0.03)


def test_ladrc_law_cancels_the_disturbance_estimate():
    z = np.array([0.1, 0.0, 5.0])
    kp, kd = pd_gains(OMEGA_C)
    u = ladrc_control(0.2, 0.0, z, kp, kd, 10.0)
    assert u == pytest.approx((kp * 0.1 - 5.0) / 10.0)
