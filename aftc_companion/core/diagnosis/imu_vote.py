"""Which IMU failed: the IMUs of one vehicle against each other (analytical redundancy, ours).

A Pixhawk-class board carries two or three IMUs on one rigid body: in healthy flight their
gyros and accelerometers read the same motion, apart from each one's noise, vibration, small
calibration offsets and scale mismatch. A fault of one channel of one IMU (``imu1.gyro_y``) is
then a change of that channel's **residual** against the others, however the vehicle moves and
whatever the estimator makes of it (EKF2 propagates its attitude with the selected gyro, so a
gyro fault reaches the attitude output smoothly: the attitude-output diagnosis cannot see it).

**The residual.** With three IMUs, each IMU's channel against the median of the three (a fault
of one moves its own residual alone, so the vote isolates it); with two, the difference of the
two (a fault is seen and its channel named, the IMU only where the fault marks its own signal:
stuck, an outlier, noise; a bias, a gain or a drift on one of two IMUs is "an IMU unknown", as
PX4's EKF2 selector says of two). One IMU has no residual here; its stuck channel is still
caught (below).

**The baseline.** Each residual's healthy part is learnt, per ``block_s`` block of samples, as
an offset plus a scale mismatch times the channel's motion (the median, or the pair's mean):
exponentially weighted over ``baseline_tau_s``, ridge-regularised (``gyro_ridge`` /
``accel_ridge``: no mismatch is learnt from too little motion), frozen while the block is
beyond ``update_z`` of the baseline's own scale. Everything below is in units of that scale.

**Decisions**, all per channel and per residual:

- a **mean shift** (bias, gain, drift): a two-sided CUSUM of the blocks' standardised residual
  (``cusum_k`` allowance, ``cusum_h`` threshold; onset where the sum left zero). The shape is
  identified ``identify_s`` after the alarm, by least squares over every sample since the
  onset: a constant (``hard_over``, a bias), a ramp from the onset (``drift``) or a multiple of
  the motion (``slow_varying``, a gain) - the gain only where the motion varied enough to tell
  it from a bias (``gain_motion``), as the attitude diagnosis reads a step at a level pitch;
- an **outlier**: one sample beyond ``outlier_z`` of the sample scale whose next sample is back
  within ``outlier_back_z``, the short sample scale not risen (the sample is kept out of the
  baseline);
- **stuck**: ``stuck_repeats`` equal values of the channel in a row (its own signal: a MEMS
  channel in flight never repeats a float32 value; PX4's DataValidator waits for 100 and for
  every axis);
- **noise**: the residual's sample scale over ``noise_tau_s`` above ``noise_ratio`` times its
  baseline for ``noise_hold_s``.

Sizes are in the fault syntax's display units (:mod:`aftc_companion.core.faults`): deg/s and
m/s^2 for a bias, an outlier (as published: PX4's sample is the mean of the raw samples since
the last, so a raw spike appears divided by their number) and a stuck value, the gain, the
drift's deg/s per s or m/s^2 per s, and the noise's ratio of standard deviations. A change
below ``min_*`` is an :class:`~.status.Observation`, counted and not reported. After a fault
on a channel, that channel is watched no more for faults, on any IMU, but the fault's own
residual is watched for its recovery (``recover_*``: back near the baseline of before the fault,
its scale back, a stuck value moving again): then a Detection of kind normal, and the channel
is watched again. Not for a gain, nor with one IMU.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from aftc_companion.core.diagnosis.config import ImuVoteConfig
from aftc_companion.core.diagnosis.status import Detection, DiagnosisEvent, Observation
from aftc_companion.core.fault_kind import FaultKind
from aftc_companion.core.faults import IMU_CHANNELS, MAX_IMUS
from aftc_companion.core.kernels import kernel

__all__ = ["ImuVote", "IMU_HISTORY"]

#: Samples of residual history kept for identification (about 4 s at 1 kHz).
IMU_HISTORY = 4096
#: SCALED_IMU's range (int16 mrad/s and mG), less a count: a channel repeating it is saturated
_GYRO_LIMIT_RAD_S = 32.766
_ACCEL_LIMIT_M_S2 = 32.766 * 9.80665
N_CH = 6

# per residual and channel (ms[stream, channel, field])
(M_BSUM, M_BSIG, M_BN, M_W, M_SY, M_SS, M_SSS, M_SSY, M_MU, M_GAMMA, M_VAR, M_SP, M_SN, M_T0P, M_T0N,
 M_STATE, M_VS, M_VL, M_RPREV, M_NOISE_T, M_PEND, M_PEND_E, M_PEND_T, M_PEND_R, M_PEND_S, M_READY,
 M_REC_N, M_REC_SUM, M_REC_IMU, M_REC_BAD) = range(30)
N_M = 30  # M_REC_*: a failed channel's recovery: blocks in a row back, the sum of their z, the IMU whose value must not repeat (-1 none), a repeat seen in the block
# per IMU and channel (own[imu, channel, field])
(O_PREV, O_REP, O_T0, O_DONE, O_VS, O_VL, O_DPREV, O_HAS, O_NOISE_T, O_NOISE_DONE, O_NRING, O_B1, O_B0) = range(13)
N_O = 13  # O_B1, O_B0: the sample before this one and the one before it (an outlier's IMU with two)
# the globals (g[...])
(G_K, G_TPREV, G_T0, G_BLOCK_T0) = range(4)
N_G = 4
# the parameters (prm[...])
(P_BLOCK_S, P_TAU_S, P_UPDATE_Z, P_K, P_H, P_WARMUP_S, P_OUT_Z, P_OUT_BACK_Z, P_STUCK_N, P_NOISE_RATIO, P_NOISE_HOLD_S,
 P_NOISE_TAU_S, P_GYRO_RIDGE, P_ACCEL_RIDGE, P_GYRO_FLOOR, P_ACCEL_FLOOR, P_ONE_NOISE_RATIO, P_ONE_HOLD_S, P_ONE_OTHER_RATIO,
 P_RECOVER_Z, P_RECOVER_BLOCK_Z, P_RECOVER_S) = range(22)
N_P = 22
#: samples of each IMU channel's own second differences whose median is its short spread (the
#: ring holds them in arrival order, ring[..., :OWN_RING], and sorted, ring[..., OWN_RING:])
OWN_RING = 64
_MAD = 1.4826  # median absolute value to standard deviation, Gaussian
# the states of a residual's channel: watched, alarmed (awaiting identification), failed (not
# watched), failed and watched for its recovery (the fault's residual only)
S_WATCH, S_ALARM, S_DONE, S_RECOVER = 0.0, 1.0, 2.0, 3.0
# events (ev[i] = code, residual or IMU, channel, a, b: a shift's onset; an outlier's size and time; a stuck value and its onset; noise's ratio and onset;
# a recovery's b: the time it has been back since)
E_SHIFT, E_OUTLIER, E_STUCK, E_NOISE, E_RECOVERED = 1, 2, 3, 4, 5


@kernel()
def _weight(dt, age, tau, warmup):  # pragma: no cover - compiled
    """An exponential average's weight for a sample ``dt`` after the last: a plain running mean
    during the warm-up (``age`` since the start below ``warmup``), time constant ``tau`` after."""
    return min(1.0, dt / max(age, dt)) if age < warmup else min(1.0, dt / tau)


@kernel()
def _slide(w, lo, filled, old, new):  # pragma: no cover - compiled
    """The sorted window ``w[lo:lo + filled]``: ``old`` taken out (when the window is full,
    ``filled`` OWN_RING), ``new`` put in its place in order."""
    m = filled
    if filled >= OWN_RING:  # the oldest leaves: its place found, the rest moved down
        p = lo
        while p < lo + m - 1 and w[p] != old:
            p += 1
        for q in range(p, lo + m - 1):
            w[q] = w[q + 1]
        m -= 1
    q = lo + m  # the new one moved down into its place
    while q > lo and w[q - 1] > new:
        w[q] = w[q - 1]
        q -= 1
    w[q] = new


@kernel()
def _reopen(ms, own, n, c):  # pragma: no cover - compiled
    """Channel ``c`` recovered: every residual and IMU of it watched again, from a clean CUSUM
    (the baselines are those learnt before the fault)."""
    for j in range(ms.shape[0]):
        m = ms[j, c]
        m[M_STATE] = S_WATCH
        m[M_SP] = 0.0
        m[M_SN] = 0.0
        m[M_NOISE_T] = 0.0
        m[M_PEND] = 0.0
        m[M_REC_N] = 0.0
        m[M_REC_SUM] = 0.0
        m[M_REC_IMU] = -1.0
        m[M_REC_BAD] = 0.0
    for i in range(n):
        own[i, c, O_DONE] = 0.0
        own[i, c, O_NOISE_T] = 0.0
        own[i, c, O_NOISE_DONE] = 0.0


@kernel()
def _residuals(x, n, r, s):  # pragma: no cover - compiled
    """Each residual (the median's with 3 IMUs, the pair's with 2) and the channel's motion."""
    for c in range(N_CH):
        if n >= 3:
            a, b, d = x[0, c], x[1, c], x[2, c]
            med = max(min(a, b), min(max(a, b), d))
            for i in range(3):
                r[i, c] = x[i, c] - med
            s[c] = med
        else:
            r[0, c] = x[0, c] - x[1, c]
            s[c] = 0.5 * (x[0, c] + x[1, c])


@kernel("(f8[::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1], f8[:, ::1], f8[::1], f8[::1], i8, f8, f8[:, ::1], f8[:, ::1]) -> i8")
def vote_step(g, ms, own, ring, hr, hs, ht, prm, n, t, x, ev):  # pragma: no cover - compiled
    """One sample ``x`` (n IMUs x 6 channels, SI units) at ``t``: the residuals, their baselines,
    the decisions; events into ``ev`` (returns how many). Histories ``hr``/``hs``/``ht`` are rings
    of IMU_HISTORY samples indexed by the sample count ``g[G_K]``. -1, and nothing changed, for
    a sample that is no measurement: a value or the time not finite, the time not later."""
    if not math.isfinite(t) or (g[G_K] > 0 and not t > g[G_TPREV]):
        return -1
    for i in range(n):
        for c in range(N_CH):
            if not math.isfinite(x[i, c]):
                return -1
    cap = ht.size
    k = int(g[G_K])
    dt = t - g[G_TPREV] if k > 0 else 0.0
    if k == 0:
        g[G_T0] = t
        g[G_BLOCK_T0] = t
    g[G_TPREV] = t
    g[G_K] = k + 1
    n_ev = 0
    # own signals: stuck, and with one or two IMUs each one's own spread (one IMU's noise; the noise's IMU with two)
    for i in range(n):
        for c in range(N_CH):
            v = x[i, c]
            if own[i, c, O_HAS] != 0.0 and v == own[i, c, O_PREV]:
                own[i, c, O_REP] += 1.0
            else:
                own[i, c, O_REP] = 0.0
                own[i, c, O_T0] = t
            if own[i, c, O_HAS] != 0.0 and dt > 0.0 and n <= 2:  # (with three the residuals tell the noise and its IMU)
                d = v - own[i, c, O_PREV]
                dd = d - own[i, c, O_DPREV]  # the second difference: the motion's slope taken out
                own[i, c, O_DPREV] = d
                # the short spread: robust, the median |second difference| of the last OWN_RING
                # samples (a spike, an outlier, is no noise), as a variance of the sample; the
                # window kept sorted as it slides (np.median's (a + b) / 2 of the middle two)
                filled = int(own[i, c, O_NRING])
                j = filled % OWN_RING
                w = ring[i, c]
                _slide(w, OWN_RING, min(filled, OWN_RING), w[j], abs(dd))
                w[j] = abs(dd)
                own[i, c, O_NRING] += 1.0
                if own[i, c, O_NRING] >= OWN_RING:
                    med = (w[OWN_RING + OWN_RING // 2 - 1] + w[OWN_RING + OWN_RING // 2]) / 2
                    q = (_MAD * med) ** 2 / 6.0  # a second difference's variance is 6 times a white sample's
                    own[i, c, O_VS] = q
                    if own[i, c, O_VL] == 0.0 or q < 2.0 * own[i, c, O_VL] or t - g[G_T0] < prm[P_WARMUP_S]:
                        own[i, c, O_VL] += _weight(dt, t - g[G_T0], prm[P_TAU_S], prm[P_WARMUP_S]) * (q - own[i, c, O_VL])
            own[i, c, O_B0] = own[i, c, O_B1]
            own[i, c, O_B1] = own[i, c, O_PREV] if own[i, c, O_HAS] != 0.0 else np.nan
            own[i, c, O_PREV] = v
            own[i, c, O_HAS] = 1.0
            if own[i, c, O_REP] >= prm[P_STUCK_N] and own[i, c, O_DONE] == 0.0:
                own[i, c, O_DONE] = 1.0
                if n_ev < ev.shape[0]:
                    ev[n_ev, 0] = E_STUCK
                    ev[n_ev, 1] = i
                    ev[n_ev, 2] = c
                    ev[n_ev, 3] = v
                    ev[n_ev, 4] = own[i, c, O_T0]
                    n_ev += 1
    if n < 2:
        # one IMU: noise in a channel's own signal (its second difference: the motion's slope out),
        # far above its baseline for one_imu_noise_hold_s; the vehicle shaking moves the other sensor too
        if t - g[G_T0] >= prm[P_WARMUP_S]:
            for c in range(N_CH):
                o = own[0, c]
                ratio = o[O_VS] / o[O_VL] if o[O_VL] > 0.0 else 0.0
                if o[O_NOISE_DONE] != 0.0 or o[O_DONE] != 0.0:
                    continue
                if ratio < prm[P_ONE_NOISE_RATIO]:
                    o[O_NOISE_T] = 0.0
                    continue
                if o[O_NOISE_T] == 0.0:
                    o[O_NOISE_T] = t
                    continue
                if t - o[O_NOISE_T] < prm[P_ONE_HOLD_S]:
                    continue
                o[O_NOISE_DONE] = 1.0
                other = 0.0  # the other sensor's (gyro against accelerometer) largest ratio
                for c2 in range(3, 6) if c < 3 else range(3):
                    if own[0, c2, O_VL] > 0.0:
                        other = max(other, own[0, c2, O_VS] / own[0, c2, O_VL])
                if n_ev < ev.shape[0]:
                    ev[n_ev, 0] = E_NOISE
                    ev[n_ev, 1] = 0
                    ev[n_ev, 2] = c
                    ev[n_ev, 3] = math.sqrt(ratio) if other < prm[P_ONE_OTHER_RATIO] else -math.sqrt(ratio)  # negative: both sensors (shaking)
                    ev[n_ev, 4] = o[O_NOISE_T]
                    n_ev += 1
        return n_ev
    n_s = n if n >= 3 else 1
    r = np.empty((3, N_CH))
    s = np.empty(N_CH)
    _residuals(x, n, r, s)
    j = k % cap
    ht[j] = t
    for c in range(N_CH):
        hs[c, j] = s[c]
        for i in range(n_s):
            hr[i, c, j] = r[i, c]
    warm = t - g[G_T0] < prm[P_WARMUP_S]
    block_end = t - g[G_BLOCK_T0] >= prm[P_BLOCK_S]
    for c in range(N_CH):
        ridge = prm[P_GYRO_RIDGE] if c < 3 else prm[P_ACCEL_RIDGE]
        floor = prm[P_GYRO_FLOOR] if c < 3 else prm[P_ACCEL_FLOOR]
        for i in range(n_s):
            m = ms[i, c]
            rv = r[i, c]
            if m[M_STATE] == S_DONE:
                continue
            if m[M_STATE] == S_RECOVER and m[M_REC_IMU] >= 0.0 and own[int(m[M_REC_IMU]), c, O_REP] >= 0.25 * prm[P_STUCK_N]:
                m[M_REC_BAD] = 1.0  # the value repeats: still stuck
            pred = m[M_MU] + m[M_GAMMA] * s[c]
            e = rv - pred
            sd = max(math.sqrt(m[M_VL]), floor)
            withheld = False
            was_pending = m[M_PEND] != 0.0
            ready = not warm and m[M_READY] > 0.0
            if ready:
                # an outlier: one sample far out, the next back
                if was_pending:
                    m[M_PEND] = 0.0
                    # back, and the sample scale not risen (more noise makes such samples too)
                    if abs(e) < prm[P_OUT_BACK_Z] * sd and m[M_VS] < 2.0 * m[M_VL]:
                        if n_ev < ev.shape[0]:
                            ev[n_ev, 0] = E_OUTLIER
                            ev[n_ev, 1] = i
                            ev[n_ev, 2] = c
                            ev[n_ev, 3] = m[M_PEND_E]
                            ev[n_ev, 4] = m[M_PEND_T]
                            n_ev += 1
                    else:  # it stayed: the withheld sample goes into the block after all
                        m[M_BSUM] += m[M_PEND_R]
                        m[M_BSIG] += m[M_PEND_S]
                        m[M_BN] += 1.0
                elif abs(e) > prm[P_OUT_Z] * sd and m[M_STATE] == S_WATCH:
                    m[M_PEND] = 1.0
                    m[M_PEND_E] = e
                    m[M_PEND_T] = t
                    m[M_PEND_R] = rv
                    m[M_PEND_S] = s[c]
                    withheld = True
            # the sample scale (the residual's first difference), short and long; not across a
            # sample withheld as a possible outlier (into it, nor out of it)
            if dt > 0.0 and k > 0 and not withheld and not was_pending:
                d = rv - m[M_RPREV]
                q = 0.5 * d * d
                m[M_VS] += min(1.0, dt / prm[P_NOISE_TAU_S]) * (q - m[M_VS])
                if warm or m[M_VS] < 2.0 * m[M_VL]:
                    m[M_VL] += _weight(dt, t - g[G_T0], prm[P_TAU_S], prm[P_WARMUP_S]) * (q - m[M_VL])
            m[M_RPREV] = rv
            if ready:
                # noise: the short scale far above the long one, held
                if m[M_VS] > prm[P_NOISE_RATIO] * max(m[M_VL], floor * floor) and m[M_STATE] == S_WATCH:
                    if m[M_NOISE_T] == 0.0:
                        m[M_NOISE_T] = t
                    elif t - m[M_NOISE_T] >= prm[P_NOISE_HOLD_S]:
                        m[M_STATE] = S_DONE
                        if n_ev < ev.shape[0]:
                            ev[n_ev, 0] = E_NOISE
                            ev[n_ev, 1] = i
                            ev[n_ev, 2] = c
                            ev[n_ev, 3] = math.sqrt(m[M_VS] / max(m[M_VL], floor * floor))
                            ev[n_ev, 4] = m[M_NOISE_T]
                            n_ev += 1
                        continue
                else:
                    m[M_NOISE_T] = 0.0
            if not withheld:
                m[M_BSUM] += rv
                m[M_BSIG] += s[c]
                m[M_BN] += 1.0
            if not block_end or m[M_BN] == 0.0:
                continue
            y = m[M_BSUM] / m[M_BN]
            sg = m[M_BSIG] / m[M_BN]
            t_block = g[G_BLOCK_T0]
            m[M_BSUM] = 0.0
            m[M_BSIG] = 0.0
            m[M_BN] = 0.0
            if m[M_STATE] == S_ALARM:
                continue
            res = y - (m[M_MU] + m[M_GAMMA] * sg)
            z = 0.0
            if m[M_READY] > 0.0 and m[M_VAR] > 0.0:
                z = res / math.sqrt(m[M_VAR])
            if m[M_STATE] == S_RECOVER:
                # a failed channel back: its blocks near the baseline of before the fault (frozen
                # meanwhile), its sample scale back, its value not repeating, for recover_s
                calm = abs(z) < prm[P_RECOVER_BLOCK_Z] and m[M_VS] < 2.0 * max(m[M_VL], floor * floor) and m[M_REC_BAD] == 0.0
                m[M_REC_BAD] = 0.0
                if calm:
                    m[M_REC_N] += 1.0
                    m[M_REC_SUM] += z
                else:
                    m[M_REC_N] = 0.0
                    m[M_REC_SUM] = 0.0
                if m[M_REC_N] * prm[P_BLOCK_S] >= prm[P_RECOVER_S] - 1e-9:
                    if abs(m[M_REC_SUM] / m[M_REC_N]) >= prm[P_RECOVER_Z]:  # near, not back: a new stretch
                        m[M_REC_N] = 0.0
                        m[M_REC_SUM] = 0.0
                        continue
                    if n_ev < ev.shape[0]:
                        ev[n_ev, 0] = E_RECOVERED
                        ev[n_ev, 1] = i
                        ev[n_ev, 2] = c
                        ev[n_ev, 3] = 0.0
                        ev[n_ev, 4] = t - m[M_REC_N] * prm[P_BLOCK_S]
                        n_ev += 1
                    _reopen(ms, own, n, c)
                continue
            if not warm and m[M_READY] > 0.0:
                sp = max(0.0, m[M_SP] + z - prm[P_K])
                sn = max(0.0, m[M_SN] - z - prm[P_K])
                if m[M_SP] == 0.0 and sp > 0.0:
                    m[M_T0P] = t_block
                if m[M_SN] == 0.0 and sn > 0.0:
                    m[M_T0N] = t_block
                m[M_SP] = sp
                m[M_SN] = sn
                if sp >= prm[P_H] or sn >= prm[P_H]:
                    m[M_STATE] = S_ALARM
                    if n_ev < ev.shape[0]:
                        ev[n_ev, 0] = E_SHIFT
                        ev[n_ev, 1] = i
                        ev[n_ev, 2] = c
                        ev[n_ev, 3] = m[M_T0P] if sp >= prm[P_H] else m[M_T0N]
                        n_ev += 1
                    continue
            # the baseline: offset + mismatch x motion, exponentially weighted, frozen on a big block
            if warm or m[M_READY] == 0.0 or abs(z) < prm[P_UPDATE_Z]:
                a = min(1.0, prm[P_BLOCK_S] / prm[P_TAU_S])
                if warm:
                    a = 1.0 / (m[M_W] + 1.0)  # a plain mean over the warm-up
                    m[M_W] += 1.0
                m[M_SY] += a * (y - m[M_SY])
                m[M_SS] += a * (sg - m[M_SS])
                m[M_SSS] += a * (sg * sg - m[M_SSS])
                m[M_SSY] += a * (sg * y - m[M_SSY])
                var_s = max(0.0, m[M_SSS] - m[M_SS] * m[M_SS])
                cov = m[M_SSY] - m[M_SS] * m[M_SY]
                gamma = cov / (var_s + ridge)
                mu = m[M_SY] - gamma * m[M_SS]
                if m[M_READY] > 0.0 or warm:
                    res = y - (mu + gamma * sg)
                    m[M_VAR] += a * (res * res - m[M_VAR])
                m[M_MU] = mu
                m[M_GAMMA] = gamma
                m[M_VAR] = max(m[M_VAR], floor * floor / 16.0)
                if not warm:
                    m[M_READY] = 1.0
    if block_end:
        g[G_BLOCK_T0] = t
    return n_ev


def _params(cfg: ImuVoteConfig) -> np.ndarray:
    """The kernel's parameter array of ``cfg``."""
    p = np.zeros(N_P)
    p[P_BLOCK_S], p[P_TAU_S], p[P_UPDATE_Z], p[P_K], p[P_H], p[P_WARMUP_S] = cfg.block_s, cfg.baseline_tau_s, cfg.update_z, cfg.cusum_k, cfg.cusum_h, cfg.warmup_s
    p[P_OUT_Z], p[P_OUT_BACK_Z], p[P_STUCK_N] = cfg.outlier_z, cfg.outlier_back_z, cfg.stuck_repeats
    p[P_NOISE_RATIO], p[P_NOISE_HOLD_S], p[P_NOISE_TAU_S] = cfg.noise_ratio ** 2, cfg.noise_hold_s, cfg.noise_tau_s
    p[P_GYRO_RIDGE], p[P_ACCEL_RIDGE], p[P_GYRO_FLOOR], p[P_ACCEL_FLOOR] = cfg.gyro_ridge, cfg.accel_ridge, cfg.gyro_floor_rad_s, cfg.accel_floor_m_s2
    p[P_ONE_NOISE_RATIO] = cfg.one_imu_noise_ratio ** 2
    p[P_ONE_HOLD_S] = cfg.one_imu_noise_hold_s
    p[P_ONE_OTHER_RATIO] = cfg.one_imu_other_ratio ** 2
    p[P_RECOVER_Z], p[P_RECOVER_BLOCK_Z], p[P_RECOVER_S] = cfg.recover_z, cfg.recover_block_z, cfg.recover_s
    return p


def _display(channel: int, value: float) -> float:
    """An SI value of a channel in display units: deg/s for a gyro, m/s^2 as is."""
    return math.degrees(value) if channel < 3 else value


_NO_EVENTS: tuple = ()  # what a sample without events returns


class ImuVote:
    """The IMUs of one vehicle against each other (module docstring). Feed every sample of every
    IMU, SI units, FRD: ``update(t_s, gyro, accel)`` with ``gyro``/``accel`` of shape (n, 3);
    returns the events of the sample (:class:`~.status.Detection` with ``sensor`` and ``imu``:
    None for "an IMU unknown", or :class:`~.status.Observation` below the reportable sizes)."""

    def __init__(self, n_imus: int, config: ImuVoteConfig | None = None) -> None:
        if not 1 <= n_imus <= MAX_IMUS:
            raise ValueError(f"n_imus must be 1 to {MAX_IMUS}, got {n_imus}")
        self.n_imus = n_imus
        self.config = config if config is not None else ImuVoteConfig()
        self._prm = _params(self.config)
        self._g = np.zeros(N_G)
        self._ms = np.zeros((MAX_IMUS, N_CH, N_M))
        self._own = np.zeros((MAX_IMUS, N_CH, N_O))
        self._ring = np.zeros((MAX_IMUS, N_CH, 2 * OWN_RING))
        self._hr = np.zeros((MAX_IMUS, N_CH, IMU_HISTORY))
        self._hs = np.zeros((N_CH, IMU_HISTORY))
        self._ht = np.zeros(IMU_HISTORY)
        self._x = np.zeros((n_imus, N_CH))
        self._ev = np.zeros((16, 5))
        #: the mean shifts awaiting identification, by channel: (the first alarm's time, {residual: (its alarm time, its CUSUM onset)})
        self._pending: dict[int, tuple[float, dict[int, tuple[float, float]]]] = {}
        self._reported: dict[int, tuple[bool, int]] = {}  # closed channels: by a Detection (True) or an Observation, and the IMU (-1 unknown)
        self.detections: list[Detection] = []
        self.observations: list[Observation] = []
        self.samples = 0
        self.refused = 0
        self.saturated = 0  # channels that repeated SCALED_IMU's range limit (not reported as stuck)

    def update(self, t_s: float, gyro, accel) -> Sequence[DiagnosisEvent]:
        x = self._x
        x[:, :3] = gyro
        x[:, 3:] = accel
        return self.step(t_s, x)

    def step(self, t_s: float, x: np.ndarray) -> Sequence[DiagnosisEvent]:
        """:meth:`update` of one sample as a C-contiguous (n, 6) float array: each IMU's gyro x y z,
        then its accelerometer x y z (the daemon's IMU join hands its buffer over as it is)."""
        n_ev = vote_step(self._g, self._ms, self._own, self._ring, self._hr, self._hs, self._ht, self._prm, self.n_imus, float(t_s), x, self._ev)
        if n_ev < 0:
            self.refused += 1
            return _NO_EVENTS
        self.samples += 1
        if n_ev == 0 and not self._pending:
            return _NO_EVENTS
        events: list[DiagnosisEvent] = []
        three = self.n_imus >= 3
        for row in self._ev[:n_ev]:
            code, who, c = int(row[0]), int(row[1]), int(row[2])  # who: the IMU (stuck) or the residual
            if code == E_SHIFT:
                if self._ms[who, c, M_STATE] != S_ALARM:  # the channel closed since, in this very sample (a stuck value found first)
                    continue
                self._pending.setdefault(c, (t_s, {}))[1][who] = (t_s, float(row[3]))
            elif code == E_STUCK:
                events += self._stuck(t_s, who, c, float(row[3]), float(row[4]))
            elif code == E_OUTLIER:
                events += self._report(t_s, FaultKind.OUTLIER, who if three else self._spiked_imu(c), c, float(row[3]), float(row[4]))
            elif code == E_NOISE:
                ratio = float(row[3])
                if self.n_imus == 1 and ratio < 0:  # the gyro and the accelerometer both: the vehicle shakes, no sensor's fault
                    self._close_channel(c)
                    self._own[0, :, O_NOISE_DONE] = 1.0  # said once for the IMU
                    events += self._report(t_s, FaultKind.UNKNOWN, 0, c, -ratio, float(row[4]))
                else:
                    imu = who if self.n_imus != 2 else self._noisy_imu(c)
                    self._close_channel(c, who, imu)
                    events += self._report(t_s, FaultKind.NOISE, imu, c, ratio, float(row[4]))
            elif code == E_RECOVERED:
                events += self._recovered(t_s, c, float(row[4]))
        if self._pending:
            for c in [c for c, (first, _) in self._pending.items() if t_s >= first + self.config.identify_s]:
                _, alarms = self._pending.pop(c)
                events += self._identify(t_s, c, alarms)
        return events

    def _close_channel(self, c: int, stream: int = -1, imu: int = -1) -> None:
        """A fault found on channel ``c`` of one IMU: the channel's residuals, every IMU's (each
        against a median or a pair that the fault now moves), are watched no more for faults;
        the fault's own residual ``stream`` (with two IMUs their pair's, 0) is watched for the
        channel's recovery (``imu`` the IMU whose value must not repeat, -1 none). With one IMU
        there is no residual to recover by."""
        ms = self._ms
        ms[:, c, M_STATE] = S_DONE
        self._pending.pop(c, None)
        if stream >= 0 and self.n_imus >= 2:
            m = ms[stream if self.n_imus >= 3 else 0, c]
            m[M_STATE] = S_RECOVER
            m[M_REC_N] = m[M_REC_SUM] = m[M_REC_BAD] = 0.0
            m[M_REC_IMU] = imu

    def _recovered(self, t_s: float, c: int, since_t_s: float) -> list[DiagnosisEvent]:
        """Channel ``c`` back since ``since_t_s``: a Detection of kind normal of the fault's IMU
        (``onset_t_s`` since when), the channel watched again on every IMU."""
        said, imu = self._reported.pop(c, (False, -1))
        if not said:  # closed by a change below the reportable size: reopened unsaid
            return []
        det = Detection(t_s=t_s, kind=FaultKind.NORMAL, size_est=None, onset_t_s=since_t_s, sensor=IMU_CHANNELS[c], imu=None if imu < 0 else imu)
        self.detections.append(det)
        return [det]

    # --- the reports ---------------------------------------------------------------------
    def _report(self, t_s: float, kind: FaultKind, imu: int, c: int, size_si: float, onset_t_s: float, se_si: float = math.nan) -> list[DiagnosisEvent]:
        """A Detection (or an Observation below the reportable size) of channel ``c`` of ``imu``
        (-1: unknown); ``se_si`` the size's standard error where it was fitted."""
        cfg = self.config
        gyro = c < 3
        if kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE, FaultKind.UNKNOWN):  # a gain, or a ratio of spreads
            size = size_si
            small = abs(size - 1.0) < cfg.min_gain if kind is FaultKind.SLOW_VARYING else False
        else:
            size = _display(c, size_si)
            if kind is FaultKind.STUCK:  # a dead channel, whatever value it holds
                small = False
            elif kind is FaultKind.DRIFT:
                small = abs(size_si) < (cfg.min_gyro_drift_rad_s2 if gyro else cfg.min_accel_drift_m_s3)
            else:
                small = abs(size_si) < (cfg.min_gyro_bias_rad_s if gyro else cfg.min_accel_bias_m_s2)
        sensor = IMU_CHANNELS[c]
        imu_or_none = None if imu < 0 else imu
        if kind is not FaultKind.OUTLIER:  # the channel closes with it: its recovery is said if this was, of this IMU
            self._reported[c] = (not small, imu)
        if small:
            gain = kind in (FaultKind.SLOW_VARYING, FaultKind.NOISE)
            dev = size - 1.0 if gain else size
            se = se_si if gain else _display(c, se_si)
            obs = Observation(t_s=t_s, kind=kind, size_est=size, onset_t_s=onset_t_s, deviation=dev, deviation_se=se, sensor=sensor, imu=imu_or_none)
            self.observations.append(obs)
            return [obs]
        det = Detection(t_s=t_s, kind=kind, size_est=size, onset_t_s=onset_t_s, sensor=sensor, imu=imu_or_none)
        self.detections.append(det)
        return [det]

    def _stuck(self, t_s: float, imu: int, c: int, value: float, onset_t_s: float) -> list[DiagnosisEvent]:
        """A stuck channel, its value held (display units); a value at SCALED_IMU's int16 limit is
        the range left, not a fault (counted in ``saturated``)."""
        if abs(value) >= (_GYRO_LIMIT_RAD_S if c < 3 else _ACCEL_LIMIT_M_S2):
            self.saturated += 1
            return []
        self._close_channel(c, imu, imu)
        return self._report(t_s, FaultKind.STUCK, imu, c, value, onset_t_s)

    def _spiked_imu(self, c: int) -> int:
        """An outlier's IMU with two: the one whose own signal left the line through its
        neighbours at the spike (the sample before this one) by three times the other's, else unknown."""
        own = self._own[: self.n_imus, c]
        x0, x1, x2 = own[:, O_B0], own[:, O_B1], own[:, O_PREV]
        dev = np.abs(x1 - 0.5 * (x0 + x2))
        if not np.all(np.isfinite(dev)):
            return -1
        hi = int(np.argmax(dev))
        return hi if dev[hi] >= 3.0 * dev[1 - hi] else -1

    def _noisy_imu(self, c: int) -> int:
        """The noise's IMU with two: the one whose own signal's (second-difference) scale rose the
        more, by a factor of two at least, else unknown."""
        ratios = [self._own[i, c, O_VS] / max(self._own[i, c, O_VL], 1e-30) for i in range(2)]
        hi = int(np.argmax(ratios))
        return hi if ratios[hi] >= 2.0 * ratios[1 - hi] else -1

    def _identify(self, t_s: float, c: int, alarms: dict[int, tuple[float, float]]) -> list[DiagnosisEvent]:
        """A mean shift of channel ``c``: of the residuals that alarmed (with three IMUs a fault
        of one moves the median, so another's may alarm too), the one whose fit explains the
        most is the fault's IMU; then the channel is closed."""
        fits = [(self._fit(stream, c, *alarm), stream) for stream, alarm in alarms.items()]
        fits = [(f, stream) for f, stream in fits if f is not None]
        if not fits:
            self._close_channel(c)
            return []
        (kind, _, size, se, onset), stream = max(fits, key=lambda e: e[0][1])
        # a gain leaves no trace in steady flight to tell its recovery by: not watched for one
        self._close_channel(c, -1 if kind is FaultKind.SLOW_VARYING else stream)
        return self._report(t_s, kind, stream if self.n_imus >= 3 else -1, c, size, onset, se)

    def _fit(self, stream: int, c: int, alarm_t_s: float, cusum_onset_t_s: float) -> tuple[FaultKind, float, float, float, float] | None:
        """The shape of one residual's mean shift: over the residual (less its baseline) of the
        last ``lookback_s`` before the alarm and every sample since, the change point and the
        shape (a step: bias; a ramp from the change point: drift; the motion times a factor:
        gain) that fit it best by least squares, the change point no later than the alarm:
        (kind, the sum of squares it explains, size in SI units or the gain, its standard error,
        onset), or None without samples enough."""
        cfg = self.config
        k = int(self._g[G_K])
        n = min(k, IMU_HISTORY)
        idx = np.arange(k - n, k) % IMU_HISTORY
        tt = self._ht[idx]
        keep = tt >= min(cusum_onset_t_s, alarm_t_s - cfg.lookback_s)
        tt = tt[keep]
        if tt.size < 8:
            return None
        sig = self._hs[c, idx][keep]

        def less_baseline(j: int) -> np.ndarray:
            return self._hr[j, c, idx][keep] - (self._ms[j, c, M_MU] + self._ms[j, c, M_GAMMA] * sig)

        res = less_baseline(stream)
        if self.n_imus >= 3:  # against the mean of the other two (the median is the nearer of them): the whole size
            res = res - np.mean([less_baseline(j) for j in range(self.n_imus) if j != stream], axis=0)
        last = int(np.searchsorted(tt, alarm_t_s, side="right"))  # change points up to the alarm
        total = float(res @ res)
        best = None
        for kind in (FaultKind.HARD_OVER, FaultKind.DRIFT, FaultKind.SLOW_VARYING):
            num, den = _suffix_fit(kind, tt, res, sig)
            num, den = num[1:last], den[1:last]
            ok = den > 0
            if not np.any(ok):
                continue
            explained = np.where(ok, num * num / np.where(ok, den, 1.0), -np.inf)
            d = int(np.argmax(explained))
            rss = total - float(explained[d])
            if best is None or float(explained[d]) > best[1]:
                best = (kind, float(explained[d]), float(num[d] / den[d]), math.sqrt(max(rss, 0.0) / max(1, tt.size - 2) / float(den[d])), float(tt[d + 1]))
        if best is None:
            return None
        kind, explained, beta, se, onset = best
        if kind is FaultKind.SLOW_VARYING:
            after = sig[tt >= onset]
            sd = max(math.sqrt(self._ms[stream, c, M_VL]), self._prm[P_GYRO_FLOOR] if c < 3 else self._prm[P_ACCEL_FLOOR])
            if abs(beta) * float(np.ptp(after)) < cfg.gain_motion * sd:
                # the motion cannot tell a gain from a bias: read as the bias it makes
                kind, beta, se = FaultKind.HARD_OVER, beta * float(np.mean(after)), se * abs(float(np.mean(after)))
        return kind, explained, (1.0 + beta if kind is FaultKind.SLOW_VARYING else beta), se, onset


def _suffix_fit(kind: FaultKind, t: np.ndarray, r: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every change point d (a sample index), the least-squares fit of ``r`` by the shape
    from d on (zero before): its numerator and denominator (beta = num / den, the fit's gain in
    RSS num^2 / den); a step (1), a ramp (t - t_d) or the motion ``s``."""
    def suffix(v: np.ndarray) -> np.ndarray:
        return np.cumsum(v[::-1])[::-1]

    if kind is FaultKind.HARD_OVER:
        return suffix(r), suffix(np.ones_like(r))
    if kind is FaultKind.SLOW_VARYING:
        return suffix(r * s), suffix(s * s)
    # ramp u = t - t_d on i >= d: sum r u = S(rt) - t_d S(r); sum u^2 = S(t^2) - 2 t_d S(t) + N t_d^2
    s_r, s_rt, s_t, s_tt, n = suffix(r), suffix(r * t), suffix(t), suffix(t * t), suffix(np.ones_like(r))
    return s_rt - t * s_r, s_tt - 2 * t * s_t + n * t * t
