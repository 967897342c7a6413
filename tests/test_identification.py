"""Identification (ours) and compensation (Eq. 26) as pure functions and small objects."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aftc_companion.core.diagnosis.compensation import CompensationChain, Correction
from aftc_companion.core.diagnosis.identification import (
    change_onset,
    consistent_kind,
    estimate,
    gyro_rollback,
    is_noise,
    spike_onset,
    stuck_onset,
)
from aftc_companion.core.fault_kind import FaultKind

DEG = math.pi / 180.0
NOISE_RAD = 0.0045  # the paper's pitch noise (1 sigma)
RANGES = {"gain_low_range": (0.89, 0.975), "gain_high_range": (1.035, 1.11), "min_bias_deg": 1.2}


def test_stuck_onset_is_where_the_run_of_repeats_starts():
    y = np.array([0.1, 0.2, 0.3, 0.4, 0.4, 0.4, 0.4])
    assert stuck_onset(y) == 3
    assert stuck_onset(np.array([0.1, 0.2, 0.2, 0.2])) is None  # two repeats: a float32 coincidence
    assert stuck_onset(np.array([0.1, 0.2, 0.2, 0.2]), min_repeats=2) == 1


def test_spike_onset_finds_the_outlier_against_the_median():
    nu = np.full(41, 0.001)
    nu[17] = 0.7
    assert spike_onset(nu) == 17


@pytest.mark.parametrize("true_onset", [5, 20, 35])
def test_change_onset_finds_a_mean_shift_of_a_few_sigma(true_onset):
    rng = np.random.default_rng(true_onset)
    nu = rng.normal(0.0, NOISE_RAD, 41)
    nu[true_onset:] += 4 * NOISE_RAD
    assert abs(change_onset(nu, 0.0) - true_onset) <= 2


def test_gyro_rollback_integrates_the_rate_trapezoidally_minus_the_bias():
    dt = 1e-3
    rates = np.array([0.0, 0.1, 0.2, 0.3])
    w = gyro_rollback(1.0, rates, dt, 0.01)
    expected = 1.0 + np.cumsum(dt * (0.5 * (rates[:-1] + rates[1:]) - 0.01))
    np.testing.assert_allclose(w, expected, rtol=0, atol=1e-15)


def test_estimate_reads_a_bias_and_a_gain():
    witness = np.full(300, 10 * DEG)
    assert estimate(FaultKind.HARD_OVER, witness + 2 * DEG, witness, 0.0) == pytest.approx(2 * DEG)
    assert estimate(FaultKind.SLOW_VARYING, 0.94 * witness, witness, 0.0) == pytest.approx(0.94)
    assert estimate(FaultKind.SLOW_VARYING, np.zeros(10), np.zeros(10), 0.0) == 1.0  # level: not observable


def test_consistent_kind_picks_the_only_class_whose_range_fits():
    witness = np.full(300, 10 * DEG)
    # 0.5 deg at 10 deg: a 1.05 gain, too small for a bias (>= 1.2 deg)
    assert consistent_kind(FaultKind.HARD_OVER, witness + 0.5 * DEG, witness, 0.0, **RANGES) is FaultKind.SLOW_VARYING
    # 3 deg at 10 deg: a 1.3 gain, outside both gain ranges
    assert consistent_kind(FaultKind.SLOW_VARYING, witness + 3 * DEG, witness, 0.0, **RANGES) is FaultKind.HARD_OVER
    # 1.275 deg at 10 deg: a 1.1275 gain, above the high range: hard_over
    assert consistent_kind(FaultKind.SLOW_VARYING, witness + 1.275 * DEG, witness, 0.0, **RANGES) is FaultKind.HARD_OVER
    # both fit (1.3 deg at 20 deg = 1.065 gain): the confirmed class stays
    w20 = np.full(300, 20 * DEG)
    for kind in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING):
        assert consistent_kind(kind, w20 + 1.3 * DEG, w20, 0.0, **RANGES) is kind
    assert consistent_kind(FaultKind.STUCK, witness, witness, 0.0, **RANGES) is FaultKind.STUCK


def test_is_noise_compares_the_step_with_its_standard_error():
    n = 300
    se = NOISE_RAD / math.sqrt(n)
    assert is_noise(3.9 * se, NOISE_RAD, n, 4.0)
    assert not is_noise(4.1 * se, NOISE_RAD, n, 4.0)
    assert not is_noise(1e-9, NOISE_RAD, n, 0.0)  # z = 0: never withdraw


def test_the_chain_applies_eq_26_in_confirmation_order():
    chain = CompensationChain()
    assert chain.active is None and len(chain) == 0
    i = chain.append(Correction(FaultKind.SLOW_VARYING, 0.9))
    j = chain.append(Correction(FaultKind.HARD_OVER, 2 * DEG))
    y = 0.9 * 10 * DEG + 2 * DEG  # a gain, then a bias on top
    assert chain.apply(y) == pytest.approx(y / 0.9 - 2 * DEG)
    assert chain.apply_before(j, y) == pytest.approx(y / 0.9)
    assert chain.apply_before(i, y) == y
    assert chain.active.kind is FaultKind.HARD_OVER and chain.active.display() == pytest.approx(2.0)
    chain.replace(j, Correction(FaultKind.HARD_OVER, 1 * DEG))
    assert chain[j].display() == pytest.approx(1.0)
    chain.remove(j)
    assert chain.active.kind is FaultKind.SLOW_VARYING and chain.active.display() == 0.9
    chain.clear()
    assert chain.apply(y) == y
