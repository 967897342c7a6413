"""Metric definitions on synthetic traces (the ``aftc simulate`` JSON contract)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_shim.metrics import compute_metrics

DT_S = 1e-3
T = np.arange(3000) * DT_S
R1, R2 = 10.0, 8.0  # deg; the paper's reference: 10 deg, 8 deg from 2 s
STEPS = [(0.0, np.radians(R1)), (2.0, np.radians(R2))]


def _ref():
    return np.radians(np.where(T < 2.0, R1, R2))


def _first_order(tau: float) -> np.ndarray:
    """Exact first-order response to the reference steps."""
    th = np.empty_like(T)
    y = 0.0
    r = _ref()
    for k in range(T.size):
        th[k] = y
        y = r[k] + (y - r[k]) * np.exp(-DT_S / tau)
    return th


def test_settling_time_of_a_first_order_response():
    tau = 0.1  # 2 % settling = tau ln 50 = 0.391 s
    th = _first_order(tau)
    m = compute_metrics(T, th, _ref(), _ref(), STEPS, [], DT_S)
    assert m.settling_time_s == pytest.approx(tau * np.log(50), abs=2 * DT_S)
    assert m.overshoot_pct == 0.0
    assert m.fault_settling_time_s is None
    assert m.lost_control_t_s is None


def test_fault_settling_and_steady_state_error():
    th = _first_order(0.05)
    fault_k = 1500
    th_f = th.copy()
    th_f[fault_k:1600] += np.radians(2.0)  # a 0.1 s excursion after the fault
    # the commanded trajectory is the clean response: only the excursion counts as error
    m = compute_metrics(T, th_f, _ref(), th, STEPS, [1.5], DT_S)
    assert m.fault_settling_time_s == pytest.approx(0.1, abs=2 * DT_S)
    # settling window of the first step ends at the fault
    assert m.settling_time_s == pytest.approx(0.05 * np.log(50), abs=2 * DT_S)
    assert m.max_abs_error_deg == pytest.approx(2.0, abs=1e-6)
    assert m.iae_deg_s == pytest.approx(2.0 * 0.1, rel=1e-6)
    assert m.steady_state_error_deg == pytest.approx(np.degrees(np.mean(np.abs(th_f - _ref())[-300:])))


def test_never_settling_gives_null():
    th = _first_order(0.05) + np.radians(2.0)  # a standing 2 deg error
    m = compute_metrics(T, th, _ref(), _ref(), STEPS, [1.5], DT_S)
    assert m.settling_time_s is None
    assert m.fault_settling_time_s is None
    assert m.steady_state_error_deg == pytest.approx(2.0, abs=0.01)


def test_overshoot_and_lost_control():
    th = _first_order(0.05)
    th[300:400] = np.radians(R1 * 1.1)  # 10 % overshoot bump
    th[2500:] = np.radians(70.0)
    m = compute_metrics(T, th, _ref(), _ref(), STEPS, [], DT_S)
    assert m.overshoot_pct == pytest.approx(10.0, rel=1e-6)
    assert m.lost_control_t_s == pytest.approx(2.5)
