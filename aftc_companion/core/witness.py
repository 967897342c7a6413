"""Gyro-witness features: evidence of a sensor fault that outlasts the LESO (our addition).

The paper's 72 wavelet-packet features (Eq. 16) describe the LESO residual
e_l, which absorbs a constant measurement offset within tens of milliseconds:
a bias or a small gain fault shows mostly through its onset transient, near
the noise. The witness innovation nu = y - theta_gyro of
:mod:`aftc_companion.core.tracker` keeps the offset for seconds, and the raw
measurement y reveals a stuck sensor at once (its noise vanishes: consecutive
samples repeat exactly, the signature PX4's DataValidator calls "stale").

Each feature is computed from the last :data:`HISTORY_SAMPLES` samples of y
and nu (1 s at 1 kHz), in time order, the newest last. All values are in
radians (or pure ratios). The set is fixed and named in
:data:`WITNESS_FEATURE_NAMES`; a model records the names it was trained on.
"""

from __future__ import annotations

import math

import numpy as np

from aftc_companion.core.kernels import kernel

__all__ = ["HISTORY_SAMPLES", "NOISE_FLOOR_RAD", "WITNESS_FEATURE_NAMES", "witness_features", "witness_features_checked", "witness_features_one", "witness_glr"]

HISTORY_SAMPLES = 1000  # 1 s baseline at 1 kHz
_LONG = slice(0, HISTORY_SAMPLES - 200)  # baseline: older than the 0.2 s window
_LEVEL_FLOOR_RAD = 0.05  # ~3 deg: below it a gain fault is not observable
# Smallest innovation noise the z-scores trust (rad, ~0.006 deg): a noise-free
# simulation or an over-smoothed attitude would otherwise turn numerical dust into
# many-sigma steps. Real attitude noise is 10-50 times larger.
NOISE_FLOOR_RAD = 1e-4

WITNESS_FEATURE_NAMES: tuple[str, ...] = (
    "w_step20_long",  # mean nu, last 20 samples, minus the 0.8 s baseline
    "w_step5_long",  # same over the last 5 samples
    "w_step200_long",  # same over the last 200 samples
    "w_step20_short",  # last 20 minus the 180 before them
    "w_step1_long",  # the newest sample minus the baseline
    "w_diff_std20",  # std of the last 20 first differences of y (stuck -> 0)
    "w_run20",  # share of the last 20 differences of y that are exact repeats in a run of >= 2
    "w_run5",  # same among the last 5 (one lone repeat is a float32 coincidence, ~1e-6 per sample)
    "w_spike20",  # max |nu - median nu| over the last 20 samples
    "w_spike200",  # same over the last 200
    "w_level20",  # mean y over the last 20 samples (the pitch level)
    "w_ratio20",  # w_step20_long / max(|level|, floor): (K - 1) / K for a gain fault
    "w_ratio200",  # w_step200_long over the 200-sample level
    "w_nu_std200",  # std of nu over the last 200 samples
    "w_slope200",  # regression slope of nu on y over the last 200 samples
    "w_move200",  # y level change across the 0.2 s window (maneuver)
    "w_z20",  # w_step20_long in units of its noise: baseline std / sqrt(20)
    "w_glr40",  # largest mean-shift statistic |sum(nu - base)| / (std sqrt(n)) over onsets in the last 40 samples
)
_GLR_SPAN = 40


def witness_features(y_hist: np.ndarray, nu_hist: np.ndarray) -> np.ndarray:
    """Witness features of one history (1-D, length HISTORY_SAMPLES) or a batch (n, HISTORY_SAMPLES)."""
    y = np.asarray(y_hist, dtype=np.float64)
    nu = np.asarray(nu_hist, dtype=np.float64)
    single = y.ndim == 1
    if single:
        y = y[None, :]
        nu = nu[None, :]
    if y.shape != nu.shape or y.ndim != 2 or y.shape[1] != HISTORY_SAMPLES:
        raise ValueError(f"y and nu histories must both have shape (n, {HISTORY_SAMPLES}); got {y.shape} and {nu.shape}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(nu))):
        raise ValueError("witness history contains NaN or inf")
    base = nu[:, _LONG].mean(axis=1)
    m20 = nu[:, -20:].mean(axis=1)
    m200 = nu[:, -200:].mean(axis=1)
    step20 = m20 - base
    step200 = m200 - base
    d21 = np.diff(y[:, -22:], axis=1)
    d20 = d21[:, 1:]
    zero = d21 == 0.0
    nxt = np.concatenate([zero[:, 2:], np.zeros((zero.shape[0], 1), dtype=bool)], axis=1)
    run = zero[:, 1:] & (zero[:, :-1] | nxt)  # a repeat next to another repeat
    level20 = y[:, -20:].mean(axis=1)
    level200 = y[:, -200:].mean(axis=1)
    nu200 = nu[:, -200:]
    y200 = y[:, -200:]
    yc = y200 - level200[:, None]
    nc = nu200 - m200[:, None]
    var_y = np.mean(yc * yc, axis=1)
    slope = np.divide(np.mean(yc * nc, axis=1), var_y, out=np.zeros_like(var_y), where=var_y > 1e-12)
    sd = np.maximum(nu[:, _LONG].std(axis=1), NOISE_FLOOR_RAD)
    tail = (nu[:, -_GLR_SPAN:] - base[:, None])[:, ::-1]
    glr = np.max(np.abs(np.cumsum(tail, axis=1)) / np.sqrt(np.arange(1, _GLR_SPAN + 1)), axis=1) / sd
    out = np.stack(
        [
            step20,
            nu[:, -5:].mean(axis=1) - base,
            step200,
            m20 - nu[:, -200:-20].mean(axis=1),
            nu[:, -1] - base,
            d20.std(axis=1),
            np.mean(run, axis=1),
            np.mean(run[:, -5:], axis=1),
            np.max(np.abs(nu[:, -20:] - np.median(nu[:, -20:], axis=1, keepdims=True)), axis=1),
            np.max(np.abs(nu200 - np.median(nu200, axis=1, keepdims=True)), axis=1),
            level20,
            step20 / np.maximum(np.abs(level20), _LEVEL_FLOOR_RAD),
            step200 / np.maximum(np.abs(level200), _LEVEL_FLOOR_RAD),
            nu200.std(axis=1),
            slope,
            level20 - y[:, -200:-180].mean(axis=1),
            step20 / (sd / math.sqrt(20.0)),
            glr,
        ],
        axis=1,
    )
    return out[0] if single else out


@kernel()
def _median(a):  # pragma: no cover - compiled
    return np.median(a)


@kernel()
def _baseline(nu):  # pragma: no cover - compiled
    """Mean and floored std of nu over the baseline (all but the newest 200 samples)."""
    nb = nu.shape[0] - 200
    base = 0.0
    for i in range(nb):
        base += nu[i]
    base /= nb
    ss = 0.0
    for i in range(nb):
        ss += (nu[i] - base) * (nu[i] - base)
    return base, max(math.sqrt(ss / nb), NOISE_FLOOR_RAD)


@kernel()
def _glr(nu, base, sd):  # pragma: no cover - compiled
    n = nu.shape[0]
    glr = 0.0
    acc = 0.0
    for j in range(_GLR_SPAN):
        acc += nu[n - 1 - j] - base
        glr = max(glr, abs(acc) / math.sqrt(j + 1.0))
    return glr / sd


@kernel("(f8[::1]) -> f8")
def witness_glr(nu):  # pragma: no cover - compiled
    """The ``w_glr40`` feature alone, from a nu history of HISTORY_SAMPLES samples (the per-sample path).

    The largest |sum(nu - base)| / (sd sqrt(n)) over onsets n = 1..40 samples back:
    the generalised likelihood ratio of a mean shift of unknown size and onset, as a
    z-score (its log-likelihood ratio is z**2 / 2).
    """
    base, sd = _baseline(nu)
    return _glr(nu, base, sd)


@kernel("(f8[::1], f8[::1], f8[::1]) -> void")
def witness_features_one(y, nu, out):  # pragma: no cover - compiled
    """:func:`witness_features` of one history, compiled (the online path), into ``out``.

    Same definitions, loop for loop; a test holds it equal to the NumPy batch path.
    """
    n = y.shape[0]
    base, sd = _baseline(nu)
    glr = _glr(nu, base, sd)
    m20 = np.mean(nu[n - 20 :])
    m200 = np.mean(nu[n - 200 :])
    step20 = m20 - base
    step200 = m200 - base
    d20 = np.empty(20)
    for i in range(20):
        d20[i] = y[n - 20 + i] - y[n - 21 + i]
    zeros20 = 0
    zeros5 = 0
    for i in range(20):
        if d20[i] == 0.0:
            older = d20[i - 1] == 0.0 if i > 0 else y[n - 21] == y[n - 22]
            newer = i < 19 and d20[i + 1] == 0.0
            if older or newer:
                zeros20 += 1
                if i >= 15:
                    zeros5 += 1
    level20 = np.mean(y[n - 20 :])
    level200 = np.mean(y[n - 200 :])
    var_y = 0.0
    cov = 0.0
    var_nu = 0.0
    for i in range(n - 200, n):
        dy = y[i] - level200
        dn = nu[i] - m200
        var_y += dy * dy
        cov += dy * dn
        var_nu += dn * dn
    var_y /= 200.0
    cov /= 200.0
    var_nu /= 200.0
    med20 = _median(nu[n - 20 :])
    med200 = _median(nu[n - 200 :])
    spike20 = 0.0
    for i in range(n - 20, n):
        spike20 = max(spike20, abs(nu[i] - med20))
    spike200 = 0.0
    for i in range(n - 200, n):
        spike200 = max(spike200, abs(nu[i] - med200))
    out[0] = step20
    out[1] = np.mean(nu[n - 5 :]) - base
    out[2] = step200
    out[3] = m20 - np.mean(nu[n - 200 : n - 20])
    out[4] = nu[n - 1] - base
    out[5] = np.std(d20)
    out[6] = zeros20 / 20.0
    out[7] = zeros5 / 5.0
    out[8] = spike20
    out[9] = spike200
    out[10] = level20
    out[11] = step20 / max(abs(level20), _LEVEL_FLOOR_RAD)
    out[12] = step200 / max(abs(level200), _LEVEL_FLOOR_RAD)
    out[13] = math.sqrt(var_nu)
    out[14] = cov / var_y if var_y > 1e-12 else 0.0
    out[15] = level20 - np.mean(y[n - 200 : n - 180])
    out[16] = step20 / (sd / math.sqrt(20.0))
    out[17] = glr


@kernel("(f8[::1], f8[::1], f8[::1]) -> b1")
def witness_features_checked(y, nu, out):  # pragma: no cover - compiled
    """:func:`witness_features_one` after checking that both histories are finite, in one
    call (the online path); False, and ``out`` untouched, when one is not."""
    for i in range(y.shape[0]):  # the caller holds the shapes equal
        if not (math.isfinite(y[i]) and math.isfinite(nu[i])):
            return False
    witness_features_one(y, nu, out)
    return True
