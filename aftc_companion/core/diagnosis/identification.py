"""Identification of a confirmed fault (ours): onset, size, class and withdrawal, as pure functions.

All inputs are arrays of the diagnoser's histories; nothing here keeps state.

- **Onset.** A stuck sensor starts where its run of exact repeats starts; an outlier is the
  largest innovation spike; a bias or a gain is the change point of the gyro-witness
  innovation nu: the onset j that maximises |sum_{i>=j} (nu_i - base)| / sqrt(k - j + 1), the
  GLR of a mean shift of unknown size.
- **Roll-back.** From the onset on, the witness pitch integrates the gyro alone
  (trapezoidal, minus the learnt gyro bias), so the true pitch is known sample by sample
  while the measurement is faulty.
- **Size.** A bias is the mean of (measurement - witness) minus the innovation's pre-onset
  level; a gain is mean(measurement) / mean(witness + level), undefined at a level attitude
  (below 1e-3 rad the gain reads 1: not observable).
- **Class.** At a constant pitch a bias and a gain are the same step; when the identified
  size fits only one class's range (paper Sec. 4), that class it is.
- **Deviation.** The size a reportable minimum is held against: a bias itself, a gain's
  gain - 1 (not observable where the pitch since the onset is level), with its standard error
  from the innovation noise over the samples since the onset.
- **Withdrawal.** A step below ``z`` standard errors of the pre-onset innovation noise
  (sigma / sqrt(n)) over the whole identification was noise, not a fault.
"""

from __future__ import annotations

import math

import numpy as np

from aftc_companion.core.fault_kind import FaultKind

__all__ = [
    "STUCK_MIN_REPEATS",
    "stuck_onset",
    "spike_onset",
    "change_onset",
    "gyro_rollback",
    "gyro_rollback_timed",
    "regression_kind",
    "estimate",
    "consistent_kind",
    "is_noise",
    "fault_deviation",
    "reading",
]

#: Exact repeats of the measurement that mark the start of a stuck sensor.
STUCK_MIN_REPEATS = 3
#: Below this |mean witness pitch| (rad) a gain is not observable.
_LEVEL_RAD = 1e-3


def stuck_onset(y_recent: np.ndarray, min_repeats: int = STUCK_MIN_REPEATS) -> int | None:
    """Index in ``y_recent`` where its trailing run of exact repeats starts, or None if the
    run is shorter than ``min_repeats``."""
    run = 0
    for v in np.diff(y_recent)[::-1]:
        if v != 0.0:
            break
        run += 1
    return y_recent.size - 1 - run if run >= min_repeats else None


def spike_onset(nu_recent: np.ndarray) -> int:
    """Index of the largest innovation spike in ``nu_recent`` (against its median)."""
    return int(np.argmax(np.abs(nu_recent - np.median(nu_recent))))


def change_onset(nu_recent: np.ndarray, base: float) -> int:
    """Index in ``nu_recent`` of the most likely start of a mean shift away from ``base``."""
    n = nu_recent.size - 1
    c = np.cumsum((nu_recent - base)[::-1])[::-1]  # sum from j to the newest sample
    lengths = np.arange(n + 1, 0, -1)
    return int(np.argmax(np.abs(c) / np.sqrt(lengths)))


def gyro_rollback(start_rad: float, rates_rad_s: np.ndarray, dt_s: float, gyro_bias_rad_s: float) -> np.ndarray:
    """The witness pitch integrated from the gyro alone: ``rates`` holds the Euler pitch rate
    of the sample before the onset and of every sample since; returns one pitch per sample
    since the onset."""
    w = np.empty(rates_rad_s.size - 1)
    prev = start_rad
    for i in range(w.size):
        prev = prev + dt_s * (0.5 * (rates_rad_s[i] + rates_rad_s[i + 1]) - gyro_bias_rad_s)
        w[i] = prev
    return w


def gyro_rollback_timed(start_rad: float, rates_rad_s: np.ndarray, dts_s: np.ndarray, gyro_bias_rad_s: float, *, newest: bool) -> np.ndarray:
    """:func:`gyro_rollback` at the samples' own periods: ``rates`` as there, ``dts[i]`` the
    period that ends at sample i of the onset on. ``newest``: each gyro sample is the mean rate
    over the period ending at it (PX4's delta angles), else the trapezoid of its two ends."""
    w = np.empty(rates_rad_s.size - 1)
    prev = start_rad
    for i in range(w.size):
        r = rates_rad_s[i + 1] if newest else 0.5 * (rates_rad_s[i] + rates_rad_s[i + 1])
        prev = prev + dts_s[i] * (r - gyro_bias_rad_s)
        w[i] = prev
    return w


def regression_kind(y_measured: np.ndarray, witness: np.ndarray, base: float, min_span_rad: float) -> FaultKind | None:
    """hard_over or slow_varying from how the error grows with the pitch, once the pitch has
    moved by ``min_span_rad`` since the onset (a bias is a constant error, a gain an error in
    proportion); None while it has not."""
    truth = witness + base
    if truth.size < 3 or float(np.ptp(truth)) < min_span_rad:
        return None
    err = y_measured - truth
    bias_res = float(np.sum((err - np.mean(err)) ** 2))
    gain = float(np.dot(truth, y_measured) / np.dot(truth, truth))
    gain_res = float(np.sum((y_measured - gain * truth) ** 2))
    return FaultKind.HARD_OVER if bias_res <= gain_res else FaultKind.SLOW_VARYING


def estimate(kind: FaultKind, y_measured: np.ndarray, witness: np.ndarray, base: float) -> float:
    """The fault's size from the measurement and the witness since the onset: a bias (rad)
    for hard_over, the gain for slow_varying."""
    if kind is FaultKind.HARD_OVER:
        return float(np.mean(y_measured - witness) - base)
    truth = witness + base
    den = float(np.mean(truth))
    if abs(den) < _LEVEL_RAD:  # level flight: a gain is not observable, treat as no gain
        return 1.0
    return float(np.mean(y_measured) / den)


def consistent_kind(
    kind: FaultKind,
    y_measured: np.ndarray,
    witness: np.ndarray,
    base: float,
    *,
    gain_low_range: tuple[float, float],
    gain_high_range: tuple[float, float],
    min_bias_deg: float,
) -> FaultKind:
    """hard_over or slow_varying, whichever alone fits its size range; ``kind`` when both or
    neither do (and for every other class)."""
    if kind not in (FaultKind.HARD_OVER, FaultKind.SLOW_VARYING):
        return kind
    bias_deg = abs(math.degrees(estimate(FaultKind.HARD_OVER, y_measured, witness, base)))
    gain = estimate(FaultKind.SLOW_VARYING, y_measured, witness, base)
    gain_ok = gain_low_range[0] <= gain <= gain_low_range[1] or gain_high_range[0] <= gain <= gain_high_range[1]
    bias_ok = bias_deg >= min_bias_deg
    if gain_ok and not bias_ok:
        return FaultKind.SLOW_VARYING
    if bias_ok and not gain_ok:
        return FaultKind.HARD_OVER
    return kind


def is_noise(step_rad: float, noise_rad: float, n_samples: int, z: float) -> bool:
    """True when a step is below ``z`` standard errors of the mean of ``n_samples`` samples."""
    return abs(step_rad) < z * noise_rad / math.sqrt(n_samples)


def fault_deviation(kind: FaultKind, value: float, y_measured: np.ndarray, witness: np.ndarray, base: float, noise_rad: float) -> tuple[float, float]:
    """(the size of a bias or gain of ``value`` as :class:`~.config.ReportMinimum` judges it,
    its standard error): a bias in degrees; a gain's ``gain - 1``, NaN where the attitude since
    the onset is level (not observable: :func:`reading` then reads the step as a bias). ``noise_rad`` is the innovation's noise before the
    onset; the standard error is that of its mean over the samples since the onset."""
    se_rad = noise_rad / math.sqrt(max(1, y_measured.size))
    if kind is FaultKind.HARD_OVER:
        return math.degrees(value), math.degrees(se_rad)
    level = abs(float(np.mean(witness + base)))
    if level < _LEVEL_RAD:
        return math.nan, math.inf
    return value - 1.0, se_rad / level


def reading(kind: FaultKind, y_measured: np.ndarray, witness: np.ndarray, base: float, noise_rad: float) -> tuple[FaultKind, float, float, float]:
    """(the class, its size, the size's deviation and standard error as
    :func:`fault_deviation` gives them) of a bias or gain step: a gain at a level attitude is
    no reading (it would be 1.000, correcting nothing), so such a step is read as the only thing
    it can be there, a bias."""
    value = estimate(kind, y_measured, witness, base)
    deviation, se = fault_deviation(kind, value, y_measured, witness, base, noise_rad)
    if math.isnan(deviation):
        kind = FaultKind.HARD_OVER
        value = estimate(kind, y_measured, witness, base)
        deviation, se = fault_deviation(kind, value, y_measured, witness, base, noise_rad)
    return kind, value, deviation, se
